"""xsv_jax: StreamVGGT with XStreamVGGT's bounded KV cache, in JAX/Flax.

The public API::

    params, config = xsv_jax.load_pretrained("checkpoints.pth")
    params, config = xsv_jax.load_shipped_model()   # the small model trained here (docs/model_card.md)
    out = xsv_jax.stream_scan(params, video, config=config)          # video [S, H, W, 3] in [0, 1]
    out = xsv_jax.forward(params, video, config=config, causal=True)  # all frames at once

    state = xsv_jax.init_state(config, cache, image_hw=(H, W))
    state, out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
    state, out = xsv_jax.stream_chunk(params, state, frames, config=config)  # the next frames [c, H, W, 3]

The documented submodules are attributes of the package: ``xsv_jax.geometry`` (cameras and pose
encodings), ``xsv_jax.scene`` (the synthetic scenes), ``xsv_jax.io`` (sources, stores, exports),
``xsv_jax.evaluation`` (the benchmarks' metrics) and ``xsv_jax.train``. They are imported on first
use, so ``import xsv_jax`` does not pay for SciPy and Optax.
"""

import importlib

from xsv_jax.kvcache.cache import CacheConfig
from xsv_jax.kvcache.policies import CachePolicy, register_policy
from xsv_jax.loading import convert_checkpoint, load_pretrained
from xsv_jax.model.config import ModelConfig
from xsv_jax.model.network import abstract_params, forward, init_params, random_params
from xsv_jax.parallel.sharding import make_mesh
from xsv_jax.stream import (
    CompiledChunk,
    CompiledScan,
    CompiledStep,
    StreamState,
    cache_bytes_in_use,
    cache_nbytes,
    compile_chunk,
    compile_scan,
    compile_step,
    format_bytes,
    init_state,
    memory_summary,
    stream_chunk,
    stream_scan,
    stream_step,
)
from xsv_jax.stream.hostmem import release_host_memory

#: The subpackages ``import xsv_jax`` loads (the model, its cache, the stream, devices, checkpoints).
SUBPACKAGES = ("kvcache", "loading", "model", "parallel", "stream")
#: Functions of a lazy submodule, imported with it on first access.
LAZY_FUNCTIONS = {"load_state": "io.state_io", "save_state": "io.state_io", "load_shipped_model": "weights"}
#: The submodules imported on first access (``xsv_jax.geometry``, ...).
SUBMODULES = ("evaluation", "geometry", "io", "scene", "train")

__all__ = [
    "CacheConfig",
    "CachePolicy",
    "CompiledChunk",
    "CompiledScan",
    "CompiledStep",
    "ModelConfig",
    "StreamState",
    "abstract_params",
    "cache_bytes_in_use",
    "cache_nbytes",
    "compile_chunk",
    "compile_scan",
    "compile_step",
    "format_bytes",
    "forward",
    "init_params",
    "init_state",
    "make_mesh",
    "memory_summary",
    "random_params",
    "register_policy",
    "release_host_memory",
    "stream_chunk",
    "stream_scan",
    "stream_step",
    *SUBMODULES,
    "convert_checkpoint",
    "load_pretrained",
    "load_shipped_model",
    "load_state",
    "save_state",
    *SUBPACKAGES,
]
__version__ = "0.2.0"


def __getattr__(name: str):
    """``xsv_jax.geometry`` and the other :data:`SUBMODULES` (and :data:`LAZY_FUNCTIONS`), imported on first access."""
    if name in SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in LAZY_FUNCTIONS:
        return getattr(importlib.import_module(f"{__name__}.{LAZY_FUNCTIONS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list:
    return sorted(set(globals()) | set(SUBMODULES) | set(SUBPACKAGES) | set(LAZY_FUNCTIONS))
