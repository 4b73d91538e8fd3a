"""Command-line programs (``xsv-stream``, ``xsv-bench``) and the helper they share.

:func:`cache_config` builds a :class:`~xsv_jax.CacheConfig` from command-line style values;
the model helpers the programs use (``ModelConfig.tiny``, ``xsv_jax.random_params``,
``xsv_jax.cache_bytes_in_use``, ``xsv_jax.format_bytes``) are part of the library's API.
"""

from __future__ import annotations

from typing import Optional

__all__ = ["cache_config"]


def cache_config(policy: str = "xstream", max_tokens: int = 2048, pool_size: int = 16,
                 quant: Optional[str] = "auto", bits: int = 4, group_size: int = 64):
    """A :class:`~xsv_jax.CacheConfig`; ``quant`` may also be ``"none"`` (no quantization)."""
    from xsv_jax.cache import CacheConfig

    if isinstance(quant, str) and quant.lower() == "none":
        quant = None
    return CacheConfig(policy=policy, max_tokens=max_tokens, pool_size=pool_size, quant=quant,
                       bits=bits, group_size=group_size, scale_dtype="float32")
