"""Command-line programs (``xsv-stream``, ``xsv-bench``) and the helpers they share.

The helpers are small and public so the notebooks can use them too:

* :func:`tiny_config` -- the built-in small random architecture (the tiny reference fixture's
  shape, without the track head), used when no checkpoint is given.
* :func:`random_params` -- random weights for any architecture, drawn with NumPy from the
  abstract params tree (seconds, where jit-compiling ``xsv_jax.init_params`` takes tens of
  seconds on a small CPU); ``method="flax"`` uses ``xsv_jax.init_params`` instead.
* :func:`cache_config` -- a :class:`~xsv_jax.CacheConfig` from command-line style values.
* :func:`cache_bytes_in_use` -- bytes of the valid part of a stream's caches.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

# The tiny reference architecture (reference constructor schema, see ModelConfig.from_reference):
# a 2-block DINO and a 4-layer aggregator at width 128 (2 heads of 64), small heads, no track head.
_TINY_DPT = {"dim_in": 256, "patch_size": 14, "features": 24, "out_channels": [12, 24, 48, 48],
             "intermediate_layer_idx": [0, 1, 2, 3], "pos_embed": True, "conf_activation": "expp1"}
TINY_REFERENCE_CONFIG = {
    "aggregator": {"img_size": 518, "patch_size": 14, "embed_dim": 128, "depth": 4, "num_heads": 2,
                   "mlp_ratio": 2.0, "num_register_tokens": 4, "qk_norm": True, "rope_freq": 100},
    "patch_embed_dino": {"img_size": 518, "patch_size": 14, "embed_dim": 128, "depth": 2, "num_heads": 2,
                         "mlp_ratio": 2, "num_register_tokens": 4},
    "camera_head": {"dim_in": 256, "trunk_depth": 2, "num_heads": 2, "mlp_ratio": 1,
                    "trans_act": "linear", "quat_act": "linear", "fl_act": "relu"},
    "depth_head": dict(_TINY_DPT, output_dim=2, activation="exp"),
    "point_head": dict(_TINY_DPT, output_dim=4, activation="inv_log"),
    "runtime": {"camera_num_iterations": 4},
}


def tiny_config():
    """The built-in small random model's :class:`~xsv_jax.ModelConfig` (2.9 M params, no track head)."""
    from xsv_jax.config import ModelConfig

    return ModelConfig.from_reference(TINY_REFERENCE_CONFIG)


def _leaf_init(path: tuple, shape: tuple, rng: np.random.Generator) -> np.ndarray:
    """One random leaf: lecun-scaled (uniform) kernels, zero biases, unit LayerNorm scales, small tokens."""
    from xsv_jax.loading.params import is_stacked as _is_stacked

    name = path[-1]
    if name == "kernel":
        fan_in = int(np.prod(shape[1:-1] if _is_stacked(path) else shape[:-1]))
        return _uniform(shape, 1.0 / np.sqrt(max(fan_in, 1)), rng)
    if name in ("bias", "mask_token", "empty_pose_tokens"):
        return np.zeros(shape, np.float32)
    if name == "scale":
        return np.ones(shape, np.float32)
    if name == "gamma":  # LayerScale: 1.0 in DINO, 0.01 elsewhere (the modules' init values)
        return np.full(shape, 1.0 if "patch_embed" in path else 0.01, np.float32)
    return _uniform(shape, 0.02, rng)


def _uniform(shape: tuple, std: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean uniform draws of standard deviation ``std`` (in place: fast for 1 B params)."""
    x = rng.random(shape, dtype=np.float32)
    x -= np.float32(0.5)
    x *= np.float32(std * np.sqrt(12.0))
    return x


def random_params(config, seed: int = 0, method: str = "numpy") -> dict:
    """Random params for ``config`` (jax arrays, the checkpoint's tree and shapes).

    Args:
      config: a :class:`~xsv_jax.ModelConfig`.
      seed: the random seed.
      method: ``"numpy"`` (fast: fills ``xsv_jax.abstract_params(config)`` with NumPy draws) or
        ``"flax"`` (``xsv_jax.init_params(config, jax.random.PRNGKey(seed))``, the modules' own
        initialisers; compiles the whole init, slow on a small CPU).
    """
    import jax
    import jax.numpy as jnp

    import xsv_jax
    from xsv_jax.loading.params import flatten, unflatten

    if method == "flax":
        return xsv_jax.init_params(config, jax.random.PRNGKey(seed))
    if method != "numpy":
        raise ValueError(f"method must be 'numpy' or 'flax', got {method!r}")
    rng = np.random.default_rng(seed)
    flat = flatten(xsv_jax.abstract_params(config))
    return unflatten({p: jnp.asarray(_leaf_init(p, tuple(v.shape), rng)) for p, v in flat.items()})


def cache_config(policy: str = "xstream", max_tokens: int = 2048, pool_size: int = 16,
                 quant: Optional[str] = "auto", bits: int = 4, group_size: int = 64):
    """A :class:`~xsv_jax.CacheConfig`; ``quant`` may also be ``"none"`` (no quantization)."""
    from xsv_jax.cache import CacheConfig

    if isinstance(quant, str) and quant.lower() == "none":
        quant = None
    return CacheConfig(policy=policy, max_tokens=max_tokens, pool_size=pool_size, quant=quant,
                       bits=bits, group_size=group_size, scale_dtype="float32")


def _slots(kv) -> int:
    leaf = kv.k if hasattr(kv.k, "ndim") else kv.k.codes
    return int(leaf.shape[3])


def cache_bytes_in_use(state) -> dict[str, int]:
    """Bytes of the *valid* cache of a stream state: each family's allocation times length / slots.

    ``xsv_jax.cache_nbytes`` gives the fixed allocation (all slots); this is the memory a cache
    that grows as it fills would hold, e.g. StreamVGGT's concatenating cache.
    """
    from xsv_jax.cache import tree_nbytes

    out = {}
    for name, kv in (("global", state.global_kv), ("camera", state.camera_kv)):
        if kv is None:
            out[name] = 0
            continue
        length = int(np.asarray(kv.length))
        out[name] = int(round(tree_nbytes(kv) * min(length, _slots(kv)) / _slots(kv)))
    out["total"] = out["global"] + out["camera"]
    return out


def format_bytes(n: float) -> str:
    """``1536`` -> ``"1.5 KiB"``."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"
