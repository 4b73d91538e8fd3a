"""Mixed precision: the matmul weights in bfloat16, everything else in float32.

The compute follows the weights. Every dense layer (:class:`xsv_jax.model.layers.Dense`: the qkv,
proj and MLP layers of DINO and the aggregator, the track head's projections; the camera head
keeps float32, see :data:`FLOAT32_MODULES`) multiplies in its kernel's dtype and accumulates in
float32, so casting those kernels to bfloat16 is all it takes::

    params = xsv_jax.model.precision.cast_matmul_weights(params, "bfloat16")
    params, config = xsv_jax.load_pretrained("checkpoints.pth", matmul_dtype="bfloat16")

What changes: the inputs and weights of those layers are rounded to bfloat16 (8 significant
bits) for the product only; the products accumulate in float32, and every activation, norm,
softmax, convolution (the DPT heads, the patch embedding), the KV cache and its quantizer stay
float32. The cast weights take half the memory, and the GEMMs run on the bf16 units of CPUs
that have them (AMX / AVX512-BF16) or a GPU's tensor cores. This is the setting of the reference's
``torch.autocast(dtype=torch.bfloat16)`` inference, except that autocast also rounds each
product's *output* to bfloat16.

What it costs: outputs differ from the float32 model by a few bf16 roundings carried through
the blocks (``tests/test_precision.py`` holds them to 5e-2 of each output's range, against the
float32 run), and pruning's scores, computed on keys that carry those differences, can rank
near-tied tokens differently. Float32 weights (the default) keep the bit-for-bit float32
parity with the reference.
"""

from __future__ import annotations

from typing import Any, Optional

import jax.numpy as jnp
import numpy as np

from xsv_jax.model.heads import registry

#: Dtypes the dense layers' weights may be stored in (``None`` / ``"float32"``: unchanged).
MATMUL_DTYPES = ("float32", "bfloat16")

#: Top-level modules whose dense layers keep float32 weights: the heads marked ``float32`` in
#: :data:`xsv_jax.model.heads.registry.HEADS`. The camera head's trunk and modulation run on one token
#: per frame: matrix-vector products bound by reading the weights, for which XLA:CPU has no bf16
#: kernel (it would convert the trunk's weights to float32 on every pass).
FLOAT32_MODULES = registry.float32_modules()


def check_matmul_dtype(dtype: Optional[str]) -> Optional[str]:
    """``dtype`` as a name from :data:`MATMUL_DTYPES` (or None); a clear error otherwise."""
    if dtype is None:
        return None
    name = jnp.dtype(dtype).name if not isinstance(dtype, str) else dtype
    if name not in MATMUL_DTYPES:
        raise ValueError(f"matmul_dtype must be one of {MATMUL_DTYPES} or None, got {dtype!r}")
    return name


def is_matmul_weight(path: tuple, value: Any) -> bool:
    """Whether the leaf at ``path`` (a tuple of keys) is a dense layer's ``[out, in]`` kernel
    that mixed precision stores in bfloat16. Convolution kernels (4-D) stay float32: XLA:CPU's
    bf16 convolution is no faster than its float32 one, and a GEMM over patches is faster
    only on the small feature maps. So do the modules of :data:`FLOAT32_MODULES`."""
    return bool(path) and path[-1] == "kernel" and np.ndim(value) == 2 and path[0] not in FLOAT32_MODULES


def cast_leaf(path: tuple, value: Any, dtype: Optional[str]) -> Any:
    """``value`` in ``dtype`` if it is a matmul weight (and ``dtype`` is set), else unchanged.
    Works on numpy and jax arrays alike (the loaders cast leaf by leaf on the host)."""
    if dtype is None or not is_matmul_weight(path, value):
        return value
    return value.astype(jnp.dtype(dtype))


def cast_matmul_weights(params: dict, dtype: Optional[str] = "bfloat16") -> dict:
    """A params tree whose dense-layer kernels are stored in ``dtype`` (see the module docstring).

    Args:
      params: a params tree (nested dicts of arrays) as :func:`xsv_jax.load_pretrained` returns.
      dtype: ``"bfloat16"``, ``"float32"`` (undo) or None (unchanged).

    Returns:
      A new tree; leaves other than the dense kernels are the same objects.
    """
    dtype = check_matmul_dtype(dtype)

    def walk(tree, prefix):
        if isinstance(tree, dict):
            return {k: walk(v, prefix + (k,)) for k, v in tree.items()}
        return cast_leaf(prefix, tree, dtype)

    return walk(params, ())


def matmul_dtype(params: dict) -> str:
    """The dtype the dense kernels of ``params`` are stored in (``"mixed"`` if they differ)."""
    dtypes = set()

    def walk(tree, prefix):
        if isinstance(tree, dict):
            for k, v in tree.items():
                walk(v, prefix + (k,))
        elif is_matmul_weight(prefix, tree):
            dtypes.add(jnp.dtype(tree.dtype).name)

    walk(params, ())
    if not dtypes:
        return "float32"
    return dtypes.pop() if len(dtypes) == 1 else "mixed"


__all__ = [
    "FLOAT32_MODULES",
    "MATMUL_DTYPES",
    "cast_leaf",
    "cast_matmul_weights",
    "check_matmul_dtype",
    "is_matmul_weight",
    "matmul_dtype",
]
