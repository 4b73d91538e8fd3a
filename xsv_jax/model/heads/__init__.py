"""The model's heads: the table of heads (:mod:`~xsv_jax.model.heads.registry`), their activations
(:mod:`~xsv_jax.model.heads.activations`) and one module per kind of head (``camera``, ``dpt``, ``track``)."""

__all__ = ["activations", "camera", "dpt", "registry", "track"]
