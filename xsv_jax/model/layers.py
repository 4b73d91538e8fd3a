"""Transformer building blocks shared by DINO, the aggregator and the camera trunk.

Parameter names mirror the PyTorch reference (``norm1``, ``attn.qkv``, ``ls1.gamma`` ...), so
the checkpoint key map stays mechanical (see :mod:`xsv_jax.loading.keymap`).

Attention takes the layer's cache (a :class:`xsv_jax.kvcache.cache.LayerCache`, or None) and returns
``(out, new_cache)``: with a cache, the current keys/values join the cached ones, the queries
attend over the valid prefix only (:func:`prefix_attention`), and the cache compresses itself.

Repeated blocks are held per layer (``blocks_0``, ``blocks_1``, ..., the checkpoint's own
layout) and applied by a Python loop: on CPU, slicing one layer out of stacked weights inside a
``lax.scan`` copies that layer's weights every call, which costs more than the blocks' GEMMs.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from xsv_jax.kvcache.attention import dot_product_attention
from xsv_jax.parallel import sharding

__all__ = [
    "Attention",
    "Block",
    "Dense",
    "LayerScale",
    "Mlp",
    "RopeTables",
    "apply_block",
    "apply_layers",
    "gelu",
    "init_layers",
    "layer_names",
    "layer_norm",
    "patch_positions",
    "rope_2d",
    "rope_tables",
]

Array = jax.Array


def _transposed_init(init):
    """``init`` drawn in ``flax.linen.Dense``'s ``[in, out]`` layout and transposed: the same
    values as flax's kernel for a key, stored ``[out, in]``."""

    def transposed(key, shape, dtype=jnp.float32):
        return init(key, tuple(shape[::-1]), dtype).T

    return transposed


class Dense(nn.Module):
    """``x @ kernel.T + bias`` that multiplies in the kernel's dtype and accumulates in float32.

    The kernel is stored ``[features, in]``: ``torch.nn.Linear``'s layout, kept as the
    checkpoint has it. XLA:CPU's GEMMs contracting both operands' last axis run faster at these
    shapes than over a ``[in, features]`` kernel (``docs/benchmark.md``), and the
    converter copies the weights without a transpose. With float32 weights this is
    ``flax.linen.Dense`` with its kernel transposed (same initial values for a key). With
    bfloat16 kernels (:func:`xsv_jax.model.precision.cast_matmul_weights`) the input is rounded to
    bfloat16 for the product only: the GEMM runs on the CPU's bf16 units (or a GPU's tensor cores) and its
    float32 result keeps float32 activations everywhere else.

    x ``[..., in]`` -> ``[..., features]`` in ``promote_types(x.dtype, kernel.dtype)``.
    """

    features: int
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: Array) -> Array:
        kernel = self.param("kernel", _transposed_init(nn.initializers.lecun_normal()), (self.features, x.shape[-1]))
        acc_dtype = jnp.promote_types(kernel.dtype, jnp.float32)
        y = jax.lax.dot_general(
            x.astype(kernel.dtype), kernel, (((x.ndim - 1,), (1,)), ((), ())), preferred_element_type=acc_dtype
        )
        y = y.astype(jnp.promote_types(x.dtype, kernel.dtype))
        if self.use_bias:
            bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
            y = y + bias.astype(y.dtype)
        return y


def gelu(x: Array) -> Array:
    """Exact (erf) GELU, as ``torch.nn.GELU()``; Flax's default is the tanh approximation."""
    return jax.nn.gelu(x, approximate=False)


def layer_norm(eps: float, name: str, use_affine: bool = True) -> nn.LayerNorm:
    """PyTorch-equivalent LayerNorm: explicit eps and the two-pass variance."""
    return nn.LayerNorm(epsilon=eps, use_fast_variance=False, use_bias=use_affine, use_scale=use_affine, name=name)


class LayerScale(nn.Module):
    dim: int
    init_values: float = 1e-5

    @nn.compact
    def __call__(self, x: Array) -> Array:
        gamma = self.param("gamma", nn.initializers.constant(self.init_values), (self.dim,))
        return x * gamma


class Mlp(nn.Module):
    """fc1 -> GELU(erf) -> fc2."""

    hidden: int
    out: int
    bias: bool = True

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x = Dense(self.hidden, use_bias=self.bias, name="fc1")(x)
        return Dense(self.out, use_bias=self.bias, name="fc2")(gelu(x))


# ------------------------------------------------------------------------------------- RoPE
class RopeTables(NamedTuple):
    """The cosines and sines of :func:`rope_2d` for one set of positions, per half of the head
    dim (y, then x): ``cos``, ``sin`` ``[2, B, 1, N, D/2]`` float32."""

    cos: Array
    sin: Array


@jax.jit
def _cos_sin(angles: Array) -> tuple[Array, Array]:
    return jnp.cos(angles), jnp.sin(angles)


def rope_tables(pos: Array, head_dim: int, base: float) -> RopeTables:
    """:class:`RopeTables` of ``pos`` (``[B, N, 2]`` or ``[N, 2]`` integer (y, x)).

    A stack of blocks computes them once and hands them to every block. NumPy positions (the
    frame's patch grid) give tables computed when a program is traced, with XLA's own cosine
    (one small compiled program per shape, run at once under
    :func:`jax.ensure_compile_time_eval`), that the program reads as constants: computed inside
    the program, XLA:CPU fuses the cosines into every q / k fusion and evaluates them once per
    head and layer. Traced positions give tables
    computed in the program.
    """
    d = head_dim // 2
    inv_freq = 1.0 / (base ** (np.arange(0, d, 2, dtype=np.float32) / np.float32(d)))
    xp = np if isinstance(pos, np.ndarray) else jnp
    pos = xp.asarray(pos, xp.float32)
    if pos.ndim == 2:
        pos = pos[None]
    angles = pos[..., None] * inv_freq.astype(np.float32)  # [B, N, 2, d/2]
    angles = xp.moveaxis(xp.concatenate([angles, angles], axis=-1), 2, 0)[:, :, None]  # [2, B, 1, N, d]
    with jax.ensure_compile_time_eval():
        return RopeTables(*_cos_sin(angles))


def rope_2d(x: Array, pos: Array | RopeTables, base: float) -> Array:
    """2D rotary embedding of the reference (``RotaryPositionEmbedding2D``).

    The first half of the head dim rotates with the row (y) coordinate, the second half with
    the column (x); each half uses rotate-half pairs (i, i + d/4) with inv_freq = base^(-2i/(d/2)).

    Args:
      x: ``[B, heads, N, D]``; D divisible by 4.
      pos: ``[B, N, 2]`` or ``[N, 2]`` integer (y, x) positions, or their :func:`rope_tables`
        (computed with the same ``base``).
    """
    d = x.shape[-1] // 2
    tables = pos if isinstance(pos, RopeTables) else rope_tables(pos, x.shape[-1], base)
    out = []
    for axis, chunk in enumerate((x[..., :d], x[..., d:])):
        cos, sin = tables.cos[axis].astype(x.dtype), tables.sin[axis].astype(x.dtype)
        half = chunk.shape[-1] // 2
        rotated = jnp.concatenate([-chunk[..., half:], chunk[..., :half]], axis=-1)
        out.append(chunk * cos + rotated * sin)
    return jnp.concatenate(out, axis=-1)


def patch_positions(grid_h: int, grid_w: int, num_special: int) -> np.ndarray:
    """Token positions of one frame: ``(0, 0)`` for the special tokens, ``(row+1, col+1)`` for patches.

    Returns ``[num_special + grid_h * grid_w, 2]`` int32 (y, x), patches row-major.
    """
    yy, xx = np.meshgrid(np.arange(grid_h), np.arange(grid_w), indexing="ij")
    patches = np.stack([yy.ravel(), xx.ravel()], axis=-1) + 1
    return np.concatenate([np.zeros((num_special, 2), np.int64), patches]).astype(np.int32)


class Attention(nn.Module):
    """Multi-head self-attention with optional qk-norm, 2D RoPE and a KV cache."""

    dim: int
    num_heads: int
    qkv_bias: bool = True
    proj_bias: bool = True
    qk_norm: bool = False
    rope_base: Optional[float] = None
    ln_eps: float = 1e-5

    @nn.compact
    def __call__(
        self,
        x: Array,
        pos: Optional[Array | RopeTables] = None,
        key_valid: Optional[Array] = None,
        cache: Optional[Any] = None,
        cache_ids: Optional[Array] = None,
    ) -> tuple[Array, Any]:
        """x ``[B, N, C]`` -> (``[B, N, C]``, the updated cache or None).

        ``pos``: the tokens' RoPE positions ``[N, 2]`` / ``[B, N, 2]``, or their
        :func:`rope_tables` (a stack of blocks computes them once). ``key_valid``: bool
        broadcastable to ``[B, heads, N, N]`` (no cache). ``cache``: this layer's
        :class:`xsv_jax.kvcache.cache.LayerCache`; ``cache_ids`` ``[B, N]``: identities of the current
        tokens, when the cache records them.
        """
        b, n, c = x.shape
        hd = c // self.num_heads
        qkv = Dense(3 * c, use_bias=self.qkv_bias, name="qkv")(x)
        qkv = qkv.reshape(b, n, 3, self.num_heads, hd).transpose(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # [B, h, N, hd]
        q, k, v = sharding.heads(q), sharding.heads(k), sharding.heads(v)  # no-op without a mesh
        if self.qk_norm:
            q = layer_norm(self.ln_eps, "q_norm")(q)
            k = layer_norm(self.ln_eps, "k_norm")(k)
        if self.rope_base is not None and pos is not None:
            q = rope_2d(q, pos, self.rope_base)
            k = rope_2d(k, pos, self.rope_base)
        if cache is None:
            o = dot_product_attention(q, k, v, key_valid)
        else:
            o, cache = cache.attend(q, k, v, cache_ids)
        o = o.transpose(0, 2, 1, 3).reshape(b, n, c)
        return Dense(c, use_bias=self.proj_bias, name="proj")(o), cache


class Block(nn.Module):
    """Pre-LN transformer block with LayerScale:
    x += ls1 * attn(norm1(x)); x += ls2 * mlp(norm2(x))."""

    dim: int
    num_heads: int
    mlp_hidden: int
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    qk_norm: bool = False
    rope_base: Optional[float] = None
    ln_eps: float = 1e-5
    init_values: float = 0.01

    @nn.compact
    def __call__(
        self,
        x: Array,
        pos: Optional[Array] = None,
        key_valid: Optional[Array] = None,
        cache: Optional[Any] = None,
        cache_ids: Optional[Array] = None,
    ) -> tuple[Array, Any]:
        """x ``[B, N, C]`` -> (``[B, N, C]``, the updated cache or None); see :class:`Attention`."""
        h, cache = Attention(
            self.dim,
            self.num_heads,
            self.qkv_bias,
            self.proj_bias,
            self.qk_norm,
            self.rope_base,
            self.ln_eps,
            name="attn",
        )(layer_norm(self.ln_eps, "norm1")(x), pos, key_valid, cache, cache_ids)
        x = x + LayerScale(self.dim, self.init_values, name="ls1")(h)
        h = Mlp(self.mlp_hidden, self.dim, self.ffn_bias, name="mlp")(layer_norm(self.ln_eps, "norm2")(x))
        h = LayerScale(self.dim, self.init_values, name="ls2")(h)
        if cache is not None:  # a policy may rank by the FFN residual, or select its slots now
            cache = cache.observe(h)
        return x + h, cache


def layer_names(prefix: str, depth: int) -> list[str]:
    """The params keys of ``depth`` repeated blocks: ``prefix_0 .. prefix_{depth-1}``."""
    return [f"{prefix}_{i}" for i in range(depth)]


def init_layers(module: nn.Module, key: Array, prefix: str, depth: int, *example_args) -> dict:
    """Params of ``depth`` independent copies of ``module``: ``{prefix_i: params}``."""
    keys = jax.random.split(key, depth)
    return {name: module.init(k, *example_args)["params"] for name, k in zip(layer_names(prefix, depth), keys)}


def apply_block(block: nn.Module, params: dict, *args, remat: bool = False, **kw):
    """``block.apply`` on one layer's params; ``remat`` rematerialises it in the backward pass."""

    def run(p, *a):
        return block.apply({"params": p}, *a, **kw)

    return (jax.checkpoint(run) if remat else run)(params, *args)


def apply_layers(
    block: nn.Module, params: dict, prefix: str, depth: int, x: Array, *args, remat: bool = False
) -> Array:
    """Runs ``depth`` uncached blocks ``params[prefix_i]`` in order: ``x -> x``."""
    for name in layer_names(prefix, depth):
        x, _ = apply_block(block, params[name], x, *args, remat=remat)
    return x
