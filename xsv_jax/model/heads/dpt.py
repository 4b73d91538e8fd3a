"""DPT dense prediction head (depth / point maps, and the track head's feature extractor).

Channels-last throughout. Frames are independent: the head flattens ``B*S`` and works frame
by frame. The Flax parameter tree mirrors the PyTorch names (list indices become ``_i``)::

    norm/{scale,bias}                       shared LayerNorm of the 4 tapped layers
    projects_{0..3}/{kernel,bias}           1x1 convs to out_channels[k]
    resize_layers_{0,1}/{kernel,bias}       ConvTranspose (kernel = stride = 4, 2), [k,k,in,out]
    resize_layers_3/{kernel,bias}           3x3 conv, stride 2, padding 1
    scratch/layer{1..4}_rn/kernel           3x3 convs to `features`, no bias
    scratch/refinenet{1..4}/...             fusion blocks (refinenet4 has no resConfUnit1)
    scratch/output_conv1/...                3x3 conv
    scratch/output_conv2_{0,2}/...          3x3 conv -> ReLU -> 1x1 conv (not when feature_only)

Reference semantics reproduced here (those of the reference's DPT head):

* ``ResidualConvUnit`` starts with an in-place ReLU, so its skip connection adds relu(x).
* Every bilinear resize uses ``align_corners=True`` (``jax.image.resize`` is half-pixel).
* The stride-2 conv pads (1, 1) on both sides, never "SAME".
* The sin-cos uv position embedding is computed in float64 from a float32 grid, cast to
  float32 and scaled by 0.1.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from xsv_jax.model.config import DPTHeadConfig
from xsv_jax.model.heads import activations
from xsv_jax.model.heads.activations import inverse_log_transform

__all__ = [
    "Conv2d",
    "ConvTransposeStride",
    "DPTHead",
    "DPTScratch",
    "FEATURES_2",
    "FeatureFusionBlock",
    "PATCH_GEMM_MIN_CHANNELS",
    "POS_EMBED_RATIO",
    "ResidualConvUnit",
    "SMALL_MAP_PIXELS",
    "TokenLayers",
    "activate_head",
    "add_pos_embed",
    "bilinear_align_corners",
    "conv2d",
    "conv_transpose_stride",
    "inverse_log_transform",
    "select_layers",
    "stride2_out_size",
    "uv_grid",
    "uv_position_embedding",
]

Array = jax.Array
TokenLayers = Union[Sequence[Array], Mapping[int, Array], Array]

POS_EMBED_RATIO = 0.1
FEATURES_2 = 32  # channels between output_conv2's two convs (hard-coded in the reference)


# ----------------------------------------------------------------------------- pure helpers


def _linspace_f32(start: float, end: float, steps: int) -> np.ndarray:
    """``torch.linspace(start, end, steps, dtype=float32)`` on CPU, bit for bit.

    Torch casts the end points to float32, computes the step in float32 and fills the first
    half forwards from ``start`` and the second half backwards from ``end``.
    """
    start32, end32 = np.float32(start), np.float32(end)
    if steps == 1:
        return np.array([start32], np.float32)
    step = np.float32((end32 - start32) / np.float32(steps - 1))
    i = np.arange(steps)
    fwd = start32 + step * i.astype(np.float32)
    bwd = end32 - step * (steps - 1 - i).astype(np.float32)
    return np.where(i < steps // 2, fwd, bwd).astype(np.float32)


def uv_grid(h: int, w: int, aspect_ratio: float) -> np.ndarray:
    """Normalised uv grid of the reference's ``create_uv_grid`` (float32).

    Args:
      h, w: grid height and width.
      aspect_ratio: image width / height.

    Returns:
      ``[h, w, 2]`` float32, ``[..., 0]`` = x (varies along w), ``[..., 1]`` = y.
    """
    diag = (aspect_ratio**2 + 1.0) ** 0.5
    span_x, span_y = aspect_ratio / diag, 1.0 / diag
    xs = _linspace_f32(-span_x * (w - 1) / w, span_x * (w - 1) / w, w)
    ys = _linspace_f32(-span_y * (h - 1) / h, span_y * (h - 1) / h, h)
    uu, vv = np.meshgrid(xs, ys, indexing="xy")
    return np.stack([uu, vv], axis=-1)


def _sincos_1d(dim: int, pos: np.ndarray, omega_0: float = 100.0) -> np.ndarray:
    """``[M] -> [M, dim]``: ``[sin(pos*omega), cos(pos*omega)]`` in float64."""
    omega = np.arange(dim // 2, dtype=np.float64) / (dim / 2.0)
    omega = 1.0 / omega_0**omega
    out = pos.astype(np.float64)[:, None] * omega[None, :]
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


def uv_position_embedding(h: int, w: int, channels: int, aspect_ratio: float) -> np.ndarray:
    """The DPT sin-cos position embedding of an ``h x w`` map (not yet scaled by 0.1).

    x takes the first ``channels/2`` channels and y the second half; each half is
    ``[sin(p*omega_i), cos(p*omega_i)]`` with ``omega_i = 100^(-i/(channels/4))``. Computed in
    float64 from the float32 grid, then cast, as the reference does.

    Args:
      h, w: map height and width.
      channels: embedding width, divisible by 4.
      aspect_ratio: image width / height.

    Returns:
      ``[h, w, channels]`` float32.
    """
    if channels % 4:
        raise ValueError(f"DPT position embedding needs channels divisible by 4, got {channels}")
    grid = uv_grid(h, w, aspect_ratio).reshape(-1, 2)
    emb_x = _sincos_1d(channels // 2, grid[:, 0]).astype(np.float32)
    emb_y = _sincos_1d(channels // 2, grid[:, 1]).astype(np.float32)
    return np.concatenate([emb_x, emb_y], axis=-1).reshape(h, w, channels)


def add_pos_embed(x: Array, aspect_ratio: float, ratio: float = POS_EMBED_RATIO) -> Array:
    """``x [N, h, w, C]`` + ``ratio`` * uv position embedding of its own size."""
    _, h, w, c = x.shape
    pe = np.float32(ratio) * uv_position_embedding(h, w, c, aspect_ratio)
    return x + jnp.asarray(pe, dtype=x.dtype)


def _align_corners_coords(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source indices i0, i1 and weight of i1 for align_corners=True (PyTorch's float32 rule)."""
    scale = np.float32((n_in - 1) / (n_out - 1)) if n_out > 1 else np.float32(0.0)
    src = scale * np.arange(n_out, dtype=np.float32)
    i0 = np.minimum(np.floor(src).astype(np.int32), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    lam = (src - i0.astype(np.float32)).astype(np.float32)
    return i0, i1, lam


def bilinear_align_corners(x: Array, out_hw: tuple[int, int]) -> Array:
    """Bilinear resize with ``align_corners=True`` (``F.interpolate`` semantics).

    Output pixel ``d`` samples input coordinate ``d * (in - 1) / (out - 1)``, so the corner
    pixels of input and output coincide.

    Args:
      x: ``[N, H, W, C]``.
      out_hw: ``(H_out, W_out)``.

    Returns:
      ``[N, H_out, W_out, C]`` in the dtype of ``x``.
    """
    _, h, w, _ = x.shape
    oh, ow = int(out_hw[0]), int(out_hw[1])
    if (oh, ow) == (h, w):
        return x

    def along(x, axis, n_in, n_out):
        i0, i1, lam = _align_corners_coords(n_in, n_out)
        shape = [1] * x.ndim
        shape[axis] = n_out
        lam = jnp.asarray(lam.reshape(shape), x.dtype)
        a = jnp.take(x, jnp.asarray(i0), axis=axis)
        b = jnp.take(x, jnp.asarray(i1), axis=axis)
        return (1 - lam) * a + lam * b

    return along(along(x, 1, h, oh), 2, w, ow)


def conv_transpose_stride(x: Array, kernel: Array, bias: Optional[Array] = None, precision: Any = None) -> Array:
    """ConvTranspose2d with ``kernel_size == stride``, no padding, as products + depth-to-space.

    ``y[n, s*i + a, s*j + b, o] = sum_c x[n, i, j, c] * kernel[a, b, c, o] + bias[o]``: one
    product per kernel tap ``(a, b)``, batched over the taps, so each reads its ``[C_in, C_out]``
    slice of the kernel in place (as one product over ``[C_in, s s C_out]``, XLA:CPU copies the
    kernel into that layout on every call: 3x the time of the products).

    Args:
      x: ``[N, H, W, C_in]``.
      kernel: ``[s, s, C_in, C_out]`` (torch ``[in, out, kh, kw]`` permuted (2, 3, 0, 1)).
      bias: ``[C_out]`` or None.

    Returns:
      ``[N, s*H, s*W, C_out]``.
    """
    n, h, w, c = x.shape
    kh, kw, _, co = kernel.shape
    taps = jnp.broadcast_to(x.reshape(1, n * h * w, c), (kh * kw, n * h * w, c))
    y = jax.lax.dot_general(
        taps, kernel.reshape(kh * kw, c, co), (((2,), (1,)), ((0,), (0,))), precision=precision
    )  # [s s, N H W, C_out]
    y = y.reshape(kh, kw, n, h, w, co).transpose(2, 3, 0, 4, 1, 5).reshape(n, h * kh, w * kw, co)
    if bias is not None:
        y = y + bias
    return y


def stride2_out_size(n: int) -> int:
    """Output length of the 3x3 / stride 2 / padding 1 conv: ``floor((n - 1) / 2) + 1``."""
    return (n - 1) // 2 + 1


def activate_head(out: Array, activation: str, conf_activation: str) -> tuple[Array, Array]:
    """Splits the head output on the last axis and activates it (reference ``activate_head``).

    Args:
      out: ``[..., D]``; channels ``[:-1]`` are the prediction, channel ``-1`` the confidence.
      activation: a key of :data:`xsv_jax.model.heads.activations.DENSE` (norm_exp, norm, exp, relu,
        inv_log, xy_inv_log, sigmoid, linear).
      conf_activation: a key of :data:`xsv_jax.model.heads.activations.CONFIDENCE` (expp1 = 1 + exp,
        expp0 = exp, sigmoid).

    Returns:
      ``(pred [..., D-1], conf [...])``.
    """
    if activation not in activations.DENSE:
        raise ValueError(f"unknown DPT activation {activation!r}")
    if conf_activation not in activations.CONFIDENCE:
        raise ValueError(f"unknown DPT conf_activation {conf_activation!r}")
    xyz, conf = out[..., :-1], out[..., -1]
    return activations.DENSE[activation](xyz), activations.CONFIDENCE[conf_activation](conf)


def select_layers(tokens: TokenLayers, layer_idx: Sequence[int]) -> list[Array]:
    """Picks the tapped aggregator layers out of ``tokens``.

    Args:
      tokens: the aggregator's per-layer outputs, each ``[B, S, N, 2C]``: a list/tuple indexed
        by layer, a stacked array ``[L, B, S, N, 2C]``, or a dict ``{layer: array}``.
      layer_idx: the layers the head needs.

    Returns:
      ``[tokens[i] for i in layer_idx]``.
    """
    layer_idx = [int(i) for i in layer_idx]
    if isinstance(tokens, Mapping):
        missing = [i for i in layer_idx if i not in tokens]
        if missing:
            raise ValueError(
                f"DPT head needs aggregator layers {layer_idx}, but the token dict "
                f"holds layers {sorted(tokens)} (missing {missing})"
            )
        return [tokens[i] for i in layer_idx]
    n = len(tokens)
    missing = [i for i in layer_idx if not 0 <= i < n]
    if missing:
        raise ValueError(
            f"DPT head needs aggregator layers {layer_idx}, but the token list holds "
            f"only {n} layers (missing {missing}); pass every layer's output or a "
            f"dict {{layer: tokens}}"
        )
    return [tokens[i] for i in layer_idx]


# ----------------------------------------------------------------------------- modules


def _conv(
    features: int, k: int, name: str, *, stride: int = 1, use_bias: bool = True, dtype=None, precision=None
) -> "Conv2d":
    """k x k conv with PyTorch's explicit symmetric padding k // 2."""
    return Conv2d(features, k, stride=stride, use_bias=use_bias, dtype=dtype, precision=precision, name=name)


#: A k x k conv runs as one GEMM over its patches when its output map has at most
#: ``SMALL_MAP_PIXELS`` pixels and its input at least ``PATCH_GEMM_MIN_CHANNELS`` channels (see
#: :func:`conv2d`).
SMALL_MAP_PIXELS = 64
PATCH_GEMM_MIN_CHANNELS = 512


def conv2d(x: Array, kernel: Array, stride: int = 1, precision: Any = None) -> Array:
    """``[N, H, W, C_in]`` conv ``[k, k, C_in, C_out]`` (odd k, padding k // 2) -> ``[N, H', W', C_out]``.

    The same sums in the formulation XLA:CPU runs fastest (to float32 rounding: the products
    sum in another order): a 1 x 1 conv is a matrix product over the channels; a k x k conv of
    a small, deep map (at most :data:`SMALL_MAP_PIXELS` output pixels, at least
    :data:`PATCH_GEMM_MIN_CHANNELS` input channels: the DPT heads' 8 x 8 and 4 x 4 maps of
    1 024 channels at 112 x 112) is one GEMM over its k * k patches, which XLA:CPU runs faster
    there than the direct convolution; the rest use the convolution.
    """
    k, _, c_in, c_out = kernel.shape
    p = k // 2
    _, h, w, _ = x.shape
    dims = (((3,), (0,)), ((), ()))  # the channels of x with the kernel's input axis
    if k == 1 and stride == 1:
        return jax.lax.dot_general(x, kernel[0, 0], dims, precision=precision)
    ho, wo = (h + 2 * p - k) // stride + 1, (w + 2 * p - k) // stride + 1
    if ho * wo <= SMALL_MAP_PIXELS and c_in >= PATCH_GEMM_MIN_CHANNELS:
        xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
        patches = jnp.concatenate(
            [
                xp[:, i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride]
                for i in range(k)
                for j in range(k)
            ],
            axis=-1,
        )  # [N, H', W', k k C_in]
        return jax.lax.dot_general(patches, kernel.reshape(k * k * c_in, c_out), dims, precision=precision)
    return jax.lax.conv_general_dilated(
        x, kernel, (stride, stride), ((p, p), (p, p)), dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=precision
    )


class Conv2d(nn.Module):
    """k x k conv (odd k), PyTorch's symmetric padding k // 2: ``[N, H, W, C] -> [N, H', W', F]``
    (params ``kernel [k, k, C, F]``, ``bias [F]``, as ``flax.linen.Conv``), by :func:`conv2d`."""

    features: int
    kernel_size: int
    stride: int = 1
    use_bias: bool = True
    dtype: Any = None
    precision: Any = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x, kernel, bias = _kernel_and_bias(self, x, self.kernel_size, self.use_bias)
        y = conv2d(x, kernel, self.stride, precision=self.precision)
        return y if bias is None else y + bias


def _kernel_and_bias(module: nn.Module, x: Array, k: int, use_bias: bool = True):
    """A conv module's ``kernel [k, k, C, F]`` (lecun normal) and ``bias [F]`` (zeros; None
    without one), created in ``module`` (``features``, ``dtype`` fields), and ``x``: all three
    in the computation dtype (``module.dtype``, else that of ``x`` and the kernel)."""
    kernel = module.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], module.features))
    bias = module.param("bias", nn.initializers.zeros, (module.features,)) if use_bias else None
    dtype = module.dtype or jnp.result_type(x, kernel)
    return x.astype(dtype), kernel.astype(dtype), None if bias is None else bias.astype(dtype)


class ConvTransposeStride(nn.Module):
    """ConvTranspose2d with kernel_size = stride and no padding. ``[N,H,W,C] -> [N,sH,sW,F]``."""

    features: int
    stride: int
    dtype: Any = None
    precision: Any = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x, kernel, bias = _kernel_and_bias(self, x, self.stride)
        return conv_transpose_stride(x, kernel, bias, precision=self.precision)


class ResidualConvUnit(nn.Module):
    """``relu(x) + conv2(relu(conv1(relu(x))))``: the reference's in-place ReLU also hits the skip."""

    features: int
    dtype: Any = None
    precision: Any = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x = jax.nn.relu(x)
        out = _conv(self.features, 3, "conv1", dtype=self.dtype, precision=self.precision)(x)
        out = _conv(self.features, 3, "conv2", dtype=self.dtype, precision=self.precision)(jax.nn.relu(out))
        return out + x


class FeatureFusionBlock(nn.Module):
    """RefineNet fusion: ``out_conv(resize(RCU2(x + RCU1(skip)), size))``, align_corners=True.

    ``size`` defaults to twice the input size.
    """

    features: int
    has_residual: bool = True
    dtype: Any = None
    precision: Any = None

    @nn.compact
    def __call__(self, x: Array, skip: Optional[Array] = None, size: Optional[tuple[int, int]] = None) -> Array:
        kw = dict(dtype=self.dtype, precision=self.precision)
        if self.has_residual:
            if skip is None:
                raise ValueError("this fusion block needs a skip input")
            x = x + ResidualConvUnit(self.features, name="resConfUnit1", **kw)(skip)
        x = ResidualConvUnit(self.features, name="resConfUnit2", **kw)(x)
        if size is None:
            size = (2 * x.shape[1], 2 * x.shape[2])
        x = bilinear_align_corners(x, size)
        return _conv(self.features, 1, "out_conv", **kw)(x)


class DPTScratch(nn.Module):
    """The reference's ``scratch`` namespace: layer*_rn, refinenets and the output convs."""

    features: int
    output_dim: int
    feature_only: bool = False
    dtype: Any = None
    precision: Any = None

    def setup(self):
        kw = dict(dtype=self.dtype, precision=self.precision)
        f = self.features
        self.layer1_rn = _conv(f, 3, "layer1_rn", use_bias=False, **kw)
        self.layer2_rn = _conv(f, 3, "layer2_rn", use_bias=False, **kw)
        self.layer3_rn = _conv(f, 3, "layer3_rn", use_bias=False, **kw)
        self.layer4_rn = _conv(f, 3, "layer4_rn", use_bias=False, **kw)
        self.refinenet1 = FeatureFusionBlock(f, **kw)
        self.refinenet2 = FeatureFusionBlock(f, **kw)
        self.refinenet3 = FeatureFusionBlock(f, **kw)
        self.refinenet4 = FeatureFusionBlock(f, has_residual=False, **kw)
        self.output_conv1 = _conv(f if self.feature_only else f // 2, 3, "output_conv1", **kw)
        if not self.feature_only:
            self.output_conv2_0 = _conv(FEATURES_2, 3, "output_conv2_0", **kw)
            self.output_conv2_2 = _conv(self.output_dim, 1, "output_conv2_2", **kw)

    def fuse(self, layers: Sequence[Array]) -> Array:
        """4 resized maps (finest first) -> ``output_conv1`` of the fused map, ``[N, 2h1, 2w1, F']``."""
        l1, l2, l3, l4 = (
            conv(x) for conv, x in zip((self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn), layers)
        )
        out = self.refinenet4(l4, size=l3.shape[1:3])
        out = self.refinenet3(out, l3, size=l2.shape[1:3])
        out = self.refinenet2(out, l2, size=l1.shape[1:3])
        out = self.refinenet1(out, l1)
        return self.output_conv1(out)

    def head(self, x: Array) -> Array:
        """``output_conv2``: 3x3 conv -> ReLU -> 1x1 conv to ``output_dim``."""
        return self.output_conv2_2(jax.nn.relu(self.output_conv2_0(x)))


class DPTHead(nn.Module):
    """DPT head on the aggregator's tokens.

    Attributes:
      config: the head's :class:`DPTHeadConfig`.
      dtype: computation dtype (None: follow inputs and params).
      precision: ``lax`` precision for every conv / einsum (None: the global default).
    """

    config: DPTHeadConfig
    dtype: Any = None
    precision: Any = None

    @nn.compact
    def __call__(
        self,
        tokens: TokenLayers,
        image_hw: tuple[int, int],
        patch_start_idx: int,
        frames_chunk_size: Optional[int] = None,
    ):
        """Runs the head.

        Args:
          tokens: the aggregator's per-layer outputs, each ``[B, S, N, dim_in]`` (N = special
            + patch tokens): a list indexed by layer, a stacked ``[L, B, S, N, dim_in]`` array or
            a dict ``{layer: array}``; the head reads ``config.intermediate_layer_idx``.
          image_hw: ``(H, W)`` of the input images; the patch grid is ``(H // p, W // p)``.
          patch_start_idx: index of the first patch token.
          frames_chunk_size: when set, frames run ``lax.map``-ed in chunks of this many, which
            bounds memory and does not change the result.

        Returns:
          ``(pred [B, S, H', W', output_dim - 1], conf [B, S, H', W'])`` after the activations,
          with ``H' = 14 * (H // 14) / down_ratio``; or, when ``feature_only``, the features
          ``[B, S, H', W', features]``.
        """
        cfg = self.config
        layers = select_layers(tokens, cfg.intermediate_layer_idx)
        H, W = int(image_hw[0]), int(image_hw[1])
        ph, pw = H // cfg.patch_size, W // cfg.patch_size
        shape = tuple(layers[0].shape)
        if len(shape) != 4 or shape[-1] != cfg.dim_in:
            raise ValueError(f"DPT head expects tokens [B, S, N, {cfg.dim_in}], got {shape}")
        for x in layers:
            if tuple(x.shape) != shape:
                raise ValueError(f"DPT head: tapped layers have different shapes {[tuple(t.shape) for t in layers]}")
        B, S, N, C = shape
        if N - patch_start_idx != ph * pw:
            raise ValueError(
                f"DPT head: {N} tokens - patch_start_idx {patch_start_idx} != {ph}x{pw} patches of a {H}x{W} image"
            )

        if frames_chunk_size and B * S > frames_chunk_size and not self.is_initializing():
            return self._chunked(layers, (H, W), patch_start_idx, frames_chunk_size)

        kw = dict(dtype=self.dtype, precision=self.precision)
        aspect = W / H
        norm = nn.LayerNorm(epsilon=cfg.ln_eps, use_fast_variance=False, dtype=self.dtype, name="norm")
        resized = []
        for k, x in enumerate(layers):
            x = x[:, :, patch_start_idx:].reshape(B * S, ph, pw, C)
            x = norm(x)
            x = _conv(cfg.out_channels[k], 1, f"projects_{k}", **kw)(x)
            if cfg.pos_embed:
                x = add_pos_embed(x, aspect)
            x = self._resize(k, x)
            resized.append(x)

        scratch = DPTScratch(cfg.features, cfg.output_dim, cfg.feature_only, name="scratch", **kw)
        out = scratch.fuse(resized)
        out_hw = (int(ph * cfg.patch_size / cfg.down_ratio), int(pw * cfg.patch_size / cfg.down_ratio))
        out = bilinear_align_corners(out, out_hw)
        if cfg.pos_embed:
            out = add_pos_embed(out, aspect)
        if cfg.feature_only:
            return out.reshape(B, S, *out.shape[1:])

        out = scratch.head(out)
        pred, conf = activate_head(out, cfg.activation, cfg.conf_activation)
        return pred.reshape(B, S, *pred.shape[1:]), conf.reshape(B, S, *conf.shape[1:])

    def _resize(self, k: int, x: Array) -> Array:
        """resize_layers[k]: ConvT x4, ConvT x2, identity, 3x3 conv stride 2 (padding 1)."""
        c = self.config.out_channels[k]
        kw = dict(dtype=self.dtype, precision=self.precision)
        if k == 0:
            return ConvTransposeStride(c, 4, name="resize_layers_0", **kw)(x)
        if k == 1:
            return ConvTransposeStride(c, 2, name="resize_layers_1", **kw)(x)
        if k == 2:
            return x
        return _conv(c, 3, "resize_layers_3", stride=2, **kw)(x)

    def _chunked(self, layers: list[Array], image_hw, patch_start_idx: int, chunk: int):
        """Same result as the plain call, with frames processed ``chunk`` at a time by lax.map."""
        B, S, N, C = layers[0].shape
        n = B * S
        n_chunks = math.ceil(n / chunk)
        pad = n_chunks * chunk - n
        idx = list(self.config.intermediate_layer_idx)

        def split(x):  # [B, S, N, C] -> [n_chunks, 1, chunk, N, C]; padded frames are dropped later
            x = x.reshape(n, N, C)
            x = jnp.pad(x, ((0, pad), (0, 0), (0, 0)))
            return x.reshape(n_chunks, 1, chunk, N, C)

        xs = {i: split(x) for i, x in zip(idx, layers)}
        variables = self.variables
        head = self.clone(parent=None)

        def one(chunk_tokens):
            return head.apply(variables, chunk_tokens, image_hw, patch_start_idx)

        outs = jax.lax.map(one, xs)

        def merge(y):  # [n_chunks, 1, chunk, ...] -> [B, S, ...]
            y = y.reshape(n_chunks * chunk, *y.shape[3:])[:n]
            return y.reshape(B, S, *y.shape[1:])

        return jax.tree_util.tree_map(merge, outs)
