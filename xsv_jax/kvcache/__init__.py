"""XStreamVGGT's bounded KV cache and the policies that bound it.

=====================  ==============================================================
``cache``              :class:`~xsv_jax.kvcache.cache.CacheConfig`, the layout of a layer's
                       cache and its update step (the one place that defines the layout)
``policies``           the registered cache policies (unbounded, xstream, sliding, sink,
                       infinite, ovggt) and :func:`~xsv_jax.kvcache.policies.register_policy`
``attention``          the attention kernels: over all keys, and over a buffer's valid prefix
``prune``              token selection: pooled scores, protected frames, top-k, gathers
``formats``            the storage-format protocol and its registry
``quant``              packed INT4 / INT2 storage formats (per channel, per token)
``diversity``          InfiniteVGGT's key-diversity scores
``selective``          OVGGT's importance scores and anchor strategies
=====================  ==============================================================
"""

__all__ = ["attention", "cache", "diversity", "formats", "policies", "prune", "quant", "selective"]


def __getattr__(name: str):
    """A submodule of :data:`__all__`, imported on first access."""
    if name in __all__:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
