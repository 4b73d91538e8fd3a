"""Helpers for tests: writing torch.save-format checkpoints without torch (:mod:`~xsv_jax.testing.pth_writer`)
and a grammar of pickle programs (:mod:`~xsv_jax.testing.pickle_grammar`). Import the submodules."""

__all__: list[str] = []
