"""The StreamVGGT network: its configuration, building blocks, the aggregator and the heads.

=====================  ==============================================================
``config``             :class:`~xsv_jax.model.config.ModelConfig` and its presets
``layers``             the transformer blocks (Dense, Mlp, Attention, Block, 2-D RoPE); their
                       attention kernels are :mod:`xsv_jax.kvcache.attention`
``dino``               the DINOv2 patch encoder
``aggregator``         the alternating frame / global attention trunk
``heads``              the camera, dense (depth, points) and track heads, and their registry
``network``            parameter initialisation and the all-frames-at-once forward
``precision``          bfloat16 weights with float32 accumulation
``flops``              the FLOP count of a frame
=====================  ==============================================================

The submodules are not imported here: ``xsv_jax.model.config`` is read by the heads' registry,
and importing the network eagerly would make every such import load the whole model.
"""

__all__ = ["aggregator", "config", "dino", "flops", "heads", "layers", "network", "precision"]


def __getattr__(name: str):
    """A submodule of :data:`__all__`, imported on first access."""
    if name in __all__:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
