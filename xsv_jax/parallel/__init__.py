"""Running on several devices and hosts.

``sharding``: a ``("data", "model")`` device mesh and the partition of parameters, caches and
batches over it. ``distributed``: starting JAX on several hosts.
"""

__all__ = ["distributed", "sharding"]


def __getattr__(name: str):
    """A submodule of :data:`__all__`, imported on first access."""
    if name in __all__:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
