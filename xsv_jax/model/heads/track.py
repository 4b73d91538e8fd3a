"""Point-tracking head (``track_head``): a DPT feature extractor and an iterative tracker.

Layout is channels-last throughout: feature maps are ``[B, S, H, W, C]`` and points are
pixel coordinates ``(x, y)``. The tracker follows the reference ``BaseTrackerPredictor``:

1. LayerNorm on the feature maps; query points are divided by the tracker stride;
2. query features are sampled bilinearly in frame 0 (``align_corners=True``, border padding);
3. a correlation pyramid (2x2 average pooling per level) is built from the feature maps;
4. ``iters`` refinement steps: correlations of the track features with every level, sampled on
   a ``(2r+1)^2`` grid around the current estimate (zeros padding), go through ``corr_mlp``;
   with a sin-cos flow embedding, the track features, a sampled 2-D sin-cos position
   embedding and the query reference token, they form the input of the
   :class:`EfficientUpdateFormer`, which predicts coordinate and feature updates;
   frame-0 coordinates are reset to the query after every step;
5. visibility and confidence are ``sigmoid(Linear(track_feats))``.

With a single frame (the reference's streaming mode) the frame-0 reset makes the predicted
track equal to the query points; only visibility and confidence carry information.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from xsv_jax.model.config import TrackHeadConfig
from xsv_jax.model.heads.dpt import DPTHead, select_layers
from xsv_jax.model.layers import Dense, Mlp, gelu, layer_norm

__all__ = [
    "AttnBlock",
    "BaseTrackerPredictor",
    "CrossAttnBlock",
    "EfficientUpdateFormer",
    "MultiheadAttention",
    "TrackHead",
    "avg_pool2x2",
    "bilinear_sample",
    "check_query_points",
    "corr_offsets",
    "corr_pyramid",
    "corr_sample",
    "flow_embedding",
    "sincos_pos_embed_2d",
]

_LN_EPS = 1e-5  # torch nn.LayerNorm / nn.GroupNorm default


def _layer_norm(name: str) -> nn.LayerNorm:
    return layer_norm(_LN_EPS, name)


# --------------------------------------------------------------------------- pure functions


def _grid_sample_coord(x: jax.Array, size: int) -> jax.Array:
    """Pixel coordinate -> the coordinate ``grid_sample(align_corners=True)`` ends up using.

    The reference normalises ``x * (2 / max(size - 1, 1)) - 1`` and ``grid_sample``
    unnormalises ``(g + 1) / 2 * (size - 1)``; the round trip is reproduced literally (it is
    the identity up to rounding, and maps everything to 0 when ``size == 1``).
    """
    scale = np.float32(2.0 / max(size - 1, 1))
    g = x * scale - 1.0
    return (g + 1.0) / 2.0 * np.float32(size - 1)


def bilinear_sample(image: jax.Array, coords: jax.Array, padding: str = "border") -> jax.Array:
    """Bilinear sampling with ``align_corners=True`` pixel conventions.

    Equivalent to the reference ``bilinear_sampler`` (``F.grid_sample`` after mapping pixel
    coordinates to [-1, 1]): ``x = 0`` is the centre of the left-most pixel and ``x = W - 1``
    the centre of the right-most one.

    Args:
      image: ``[B, H, W, C]``.
      coords: ``[B, ..., 2]`` pixel coordinates ``(x, y)``.
      padding: ``"border"`` (coordinates are clamped to the image) or ``"zeros"`` (pixels
        outside the image contribute 0).

    Returns:
      ``[B, ..., C]`` samples, in ``image``'s dtype.
    """
    if padding not in ("border", "zeros"):
        raise ValueError(f"bilinear_sample: padding must be 'border' or 'zeros', got {padding!r}")
    if image.ndim != 4 or coords.shape[-1] != 2 or coords.shape[0] != image.shape[0]:
        raise ValueError(
            f"bilinear_sample: expected image [B,H,W,C] and coords [B,...,2], got {image.shape} and {coords.shape}"
        )
    b, h, w, c = image.shape
    pts_shape = coords.shape[1:-1]
    coords = coords.astype(image.dtype).reshape(b, -1, 2)
    x = _grid_sample_coord(coords[..., 0], w)
    y = _grid_sample_coord(coords[..., 1], h)
    if padding == "border":
        x = jnp.clip(x, 0.0, w - 1)
        y = jnp.clip(y, 0.0, h - 1)
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    x1 = x0 + 1.0
    y1 = y0 + 1.0
    flat = image.reshape(b, h * w, c)

    def corner(xc, yc, weight):
        xi = xc.astype(jnp.int32)
        yi = yc.astype(jnp.int32)
        inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        idx = jnp.clip(yi, 0, h - 1) * w + jnp.clip(xi, 0, w - 1)
        vals = jnp.take_along_axis(flat, idx[..., None], axis=1)
        weight = jnp.where(inside, weight, 0.0)
        return vals * weight[..., None]

    out = corner(x0, y0, (x1 - x) * (y1 - y))
    out = out + corner(x1, y0, (x - x0) * (y1 - y))
    out = out + corner(x0, y1, (x1 - x) * (y - y0))
    out = out + corner(x1, y1, (x - x0) * (y - y0))
    return out.reshape((b,) + pts_shape + (c,))


def avg_pool2x2(x: jax.Array) -> jax.Array:
    """2x2 average pooling, stride 2, floor mode (odd trailing rows/columns are dropped).

    ``[..., H, W, C] -> [..., H // 2, W // 2, C]`` (``F.avg_pool2d(kernel_size=2, stride=2)``).
    """
    h, w = x.shape[-3] // 2 * 2, x.shape[-2] // 2 * 2
    x = x[..., :h, :w, :]
    s = x[..., 0::2, 0::2, :] + x[..., 0::2, 1::2, :]
    s = s + x[..., 1::2, 0::2, :]
    s = s + x[..., 1::2, 1::2, :]
    return s / 4.0


def corr_pyramid(fmaps: jax.Array, num_levels: int) -> list[jax.Array]:
    """Feature pyramid for the correlation lookup.

    Args:
      fmaps: ``[B, S, H, W, C]``.
      num_levels: number of levels; level ``i`` is pooled ``i`` times.

    Returns:
      ``num_levels`` arrays, level ``i`` of shape ``[B, S, H_i, W_i, C]`` with
      ``H_i = floor(H_{i-1} / 2)``.
    """
    levels = [fmaps]
    for _ in range(num_levels - 1):
        if levels[-1].shape[2] < 2 or levels[-1].shape[3] < 2:
            raise ValueError(
                f"correlation pyramid: feature map {fmaps.shape[2:4]} is too small for {num_levels} levels"
            )
        levels.append(avg_pool2x2(levels[-1]))
    return levels


def corr_offsets(radius: int) -> np.ndarray:
    """The ``(2r+1)^2`` lookup offsets ``[(2r+1)^2, 2]`` (x, y), in the reference order.

    The reference builds ``stack(meshgrid(dy, dx, indexing="ij"))`` and adds it to ``(x, y)``,
    so the *first* grid axis moves x: entry ``i * (2r+1) + j`` is ``(i - r, j - r)``.
    """
    d = np.linspace(-radius, radius, 2 * radius + 1, dtype=np.float32)
    a, b = np.meshgrid(d, d, indexing="ij")
    return np.stack([a, b], axis=-1).reshape(-1, 2)


def corr_sample(pyramid: Sequence[jax.Array], targets: jax.Array, coords: jax.Array, radius: int) -> jax.Array:
    """Correlation features around the current track estimate.

    For each level ``i``: ``corr = targets . fmap_i / sqrt(C)`` over all pixels, sampled
    bilinearly (zeros padding) at ``coords / 2^i + offsets``.

    Args:
      pyramid: from :func:`corr_pyramid`, level ``i`` ``[B, S, H_i, W_i, C]``.
      targets: ``[B, S, N, C]`` track features.
      coords: ``[B, S, N, 2]`` coordinates at level-0 resolution.
      radius: lookup radius r.

    Returns:
      ``[B, S, N, L * (2r+1)^2]``.
    """
    b, s, n, c = targets.shape
    offsets = jnp.asarray(corr_offsets(radius), coords.dtype)
    out = []
    for i, fmap in enumerate(pyramid):
        _, _, h, w, cf = fmap.shape
        corr = jnp.einsum("bsnc,bsmc->bsnm", targets, fmap.reshape(b, s, h * w, cf))
        corr = corr / math.sqrt(cf)
        corr = corr.reshape(b * s * n, h, w, 1)
        centroid = coords.reshape(b * s * n, 1, 2) / float(2**i)
        pts = centroid + offsets[None]
        sampled = bilinear_sample(corr, pts, padding="zeros")  # [BSN, (2r+1)^2, 1]
        out.append(sampled.reshape(b, s, n, -1))
    return jnp.concatenate(out, axis=-1)


def sincos_pos_embed_2d(embed_dim: int, grid_hw: tuple[int, int]) -> np.ndarray:
    """2-D sin-cos position table ``[H, W, embed_dim]`` (float32, computed in float64).

    Reference ``get_2d_sincos_pos_embed``: the first half of the channels encodes the column
    (x), the second half the row (y); each half is ``[sin(p * w_k), cos(p * w_k)]`` with
    ``w_k = 10000^(-k / (D/4))``.
    """
    if embed_dim % 4 != 0:
        raise ValueError(f"sincos_pos_embed_2d: embed_dim {embed_dim} must be divisible by 4")
    h, w = grid_hw
    yy, xx = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")

    def one_d(dim, pos):
        omega = np.arange(dim // 2, dtype=np.float64) / (dim / 2.0)
        omega = 1.0 / 10000**omega
        out = pos.reshape(-1)[:, None] * omega[None]
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)

    emb = np.concatenate([one_d(embed_dim // 2, xx), one_d(embed_dim // 2, yy)], axis=1)
    return emb.reshape(h, w, embed_dim).astype(np.float32)


def flow_embedding(xy: jax.Array, dim: int) -> jax.Array:
    """Sin-cos embedding of 2-D flows (reference ``get_2d_embedding(cat_coords=False)``).

    Args:
      xy: ``[..., 2]``.
      dim: channels per coordinate (even).

    Returns:
      ``[..., 2 * dim]``: ``[pe(x), pe(y)]`` with ``pe = interleave(sin(v f_k), cos(v f_k))``
      and the (linear) frequencies ``f_k = 2k * 1000 / dim``.
    """
    if dim % 2 != 0:
        raise ValueError(f"flow_embedding: dim {dim} must be even")
    div = jnp.arange(0, dim, 2, dtype=jnp.float32) * np.float32(1000.0 / dim)

    def pe(v):
        a = v[..., None] * div
        return jnp.stack([jnp.sin(a), jnp.cos(a)], axis=-1).reshape(v.shape + (dim,))

    return jnp.concatenate([pe(xy[..., 0]), pe(xy[..., 1])], axis=-1).astype(xy.dtype)


def check_query_points(query_points, batch: int) -> None:
    """Raises ``ValueError`` unless ``query_points`` is ``[batch, N, 2]`` with N >= 1."""
    shape = tuple(getattr(query_points, "shape", ()))
    if len(shape) != 3 or shape[-1] != 2 or shape[0] != batch or shape[1] < 1:
        raise ValueError(
            f"track head: query_points must have shape [B, N, 2] = [{batch}, N, 2] "
            f"(pixel (x, y) per query), got {shape}"
        )


# --------------------------------------------------------------------------- modules


class MultiheadAttention(nn.Module):
    """``torch.nn.MultiheadAttention`` (batch_first, no mask, no dropout).

    Params mirror torch: ``in_proj_weight [3E, E]`` (rows q, k, v, torch layout),
    ``in_proj_bias [3E]``, ``out_proj`` (Dense). Scale ``1 / sqrt(E / num_heads)``.
    ``q [B, Lq, E], kv [B, Lk, E] -> [B, Lq, E]``.
    """

    embed_dim: int
    num_heads: int

    @nn.compact
    def __call__(self, q: jax.Array, kv: jax.Array) -> jax.Array:
        e, nh = self.embed_dim, self.num_heads
        if e % nh != 0:
            raise ValueError(f"MultiheadAttention: embed_dim {e} not divisible by num_heads {nh}")
        hd = e // nh
        w = self.param("in_proj_weight", nn.initializers.lecun_normal(), (3 * e, e))
        bias = self.param("in_proj_bias", nn.initializers.zeros, (3 * e,))
        wq, wk, wv = w[:e], w[e : 2 * e], w[2 * e :]
        bq, bk, bv = bias[:e], bias[e : 2 * e], bias[2 * e :]

        def heads(x):
            return x.reshape(x.shape[:-1] + (nh, hd))

        qh = heads(q @ wq.T + bq) * math.sqrt(1.0 / hd)
        kh = heads(kv @ wk.T + bk)
        vh = heads(kv @ wv.T + bv)
        logits = jnp.einsum("bqhd,bkhd->bhqk", qh, kh)
        attn = jax.nn.softmax(logits, axis=-1)
        out = jnp.einsum("bhqk,bkhd->bqhd", attn, vh).reshape(q.shape[:-1] + (e,))
        return Dense(e, name="out_proj")(out)


class AttnBlock(nn.Module):
    """Self-attention block; the residual is added to the *normalised* input (reference quirk).

    ``x = LN1(x); x = x + MHA(x); x = x + Mlp(LN2(x))``. ``[B, L, E] -> [B, L, E]``.
    """

    hidden_size: int
    num_heads: int
    mlp_ratio: float = 4.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = _layer_norm("norm1")(x)
        x = x + MultiheadAttention(self.hidden_size, self.num_heads, name="attn")(x, x)
        hidden = int(self.hidden_size * self.mlp_ratio)
        return x + Mlp(hidden, self.hidden_size, name="mlp")(_layer_norm("norm2")(x))


class CrossAttnBlock(nn.Module):
    """Cross-attention block (residual on the normalised query, as :class:`AttnBlock`).

    ``x [B, Lq, E], context [B, Lk, E] -> [B, Lq, E]``.
    """

    hidden_size: int
    num_heads: int
    mlp_ratio: float = 4.0

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array) -> jax.Array:
        x = _layer_norm("norm1")(x)
        context = _layer_norm("norm_context")(context)
        x = x + MultiheadAttention(self.hidden_size, self.num_heads, name="cross_attn")(x, context)
        hidden = int(self.hidden_size * self.mlp_ratio)
        return x + Mlp(hidden, self.hidden_size, name="mlp")(_layer_norm("norm2")(x))


class EfficientUpdateFormer(nn.Module):
    """Time attention per track, space attention through virtual tracks.

    ``[B, N, T, input_dim] -> [B, N, T, output_dim]``. The reference's settings with space
    attention on and one space step per time block (``time_depth == space_depth == depth``).
    Params keep the checkpoint layout, one entry per layer ``i``: ``time_blocks_{i}``,
    ``space_virtual2point_blocks_{i}``, ``space_virtual_blocks_{i}``, ``space_point2virtual_blocks_{i}``.
    """

    input_dim: int
    hidden_size: int
    output_dim: int
    depth: int = 6
    num_heads: int = 8
    mlp_ratio: float = 4.0
    num_virtual_tracks: int = 64

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c, nv, depth = self.hidden_size, self.num_virtual_tracks, self.depth
        x = _layer_norm("input_norm")(x)
        tokens = Dense(c, name="input_transform")(x)
        init_tokens = tokens
        b, n_pts, t, _ = tokens.shape
        virtual = self.param("virual_tracks", nn.initializers.normal(1.0), (1, nv, 1, c))
        tokens = jnp.concatenate([tokens, jnp.broadcast_to(virtual, (b, nv, t, c)).astype(tokens.dtype)], axis=1)

        r, h = self.mlp_ratio, self.num_heads
        for i in range(depth):
            # time attention per track, then space attention through the virtual tracks
            b, n, t, _c = tokens.shape
            tokens = AttnBlock(c, h, r, name=f"time_blocks_{i}")(tokens.reshape(b * n, t, c)).reshape(b, n, t, c)
            space = tokens.transpose(0, 2, 1, 3).reshape(b * t, n, c)
            point, virt = space[:, : n - nv], space[:, n - nv :]
            virt = CrossAttnBlock(c, h, r, name=f"space_virtual2point_blocks_{i}")(virt, point)
            virt = AttnBlock(c, h, r, name=f"space_virtual_blocks_{i}")(virt)
            point = CrossAttnBlock(c, h, r, name=f"space_point2virtual_blocks_{i}")(point, virt)
            tokens = jnp.concatenate([point, virt], axis=1).reshape(b, t, n, c).transpose(0, 2, 1, 3)
        tokens = tokens[:, :n_pts]
        tokens = tokens + init_tokens
        tokens = _layer_norm("output_norm")(tokens)
        return Dense(self.output_dim, name="flow_head")(tokens)


class BaseTrackerPredictor(nn.Module):
    """The iterative tracker (``track_head.tracker``).

    Call: ``query_points [B, N, 2]`` (pixels of the input image), ``fmaps [B, S, H', W', C]``
    (channels-last, ``C == config.features``) ->
    ``(coord_preds: list of iters x [B, S, N, 2] pixels, vis [B, S, N], conf [B, S, N] | None)``.
    """

    config: TrackHeadConfig

    @nn.compact
    def __call__(self, query_points: jax.Array, fmaps: jax.Array, iters: Optional[int] = None):
        cfg = self.config
        latent = cfg.features
        iters = cfg.iters if iters is None else int(iters)
        if iters < 1:
            raise ValueError(f"tracker: iters must be >= 1, got {iters}")
        check_query_points(query_points, fmaps.shape[0])
        b, n, _ = query_points.shape
        _, s, hh, ww, c = fmaps.shape
        if c != latent:
            raise ValueError(f"tracker: feature maps have {c} channels, expected {latent}")
        dtype = fmaps.dtype
        transformer_dim = 3 * latent + 4

        query_ref_token = self.param("query_ref_token", nn.initializers.normal(1.0), (1, 2, transformer_dim))
        vis_predictor = Dense(1, name="vis_predictor_0")
        conf_predictor = Dense(1, name="conf_predictor_0") if cfg.predict_conf else None

        fmaps = _layer_norm("fmap_norm")(fmaps)
        query = query_points.astype(dtype) / float(cfg.stride)
        coords = jnp.broadcast_to(query[:, None], (b, s, n, 2))
        query_feat = bilinear_sample(fmaps[:, 0], query, padding="border")  # [B,N,C]
        track_feats = jnp.broadcast_to(query_feat[:, None], (b, s, n, latent))  # [B,S,N,C]
        pyramid = corr_pyramid(fmaps, cfg.corr_levels)

        pos_table = jnp.asarray(sincos_pos_embed_2d(transformer_dim, (hh, ww)), dtype)
        pos_emb = bilinear_sample(
            jnp.broadcast_to(pos_table[None], (b, hh, ww, transformer_dim)), query, padding="border"
        )  # [B,N,D]
        ref = jnp.concatenate(
            [query_ref_token[:, 0:1], jnp.broadcast_to(query_ref_token[:, 1:2], (1, s - 1, transformer_dim))], axis=1
        ).astype(dtype)  # [1,S,D]

        def step(mdl, carry, _):
            """One refinement iteration (params shared across iterations)."""
            coords, track_feats = carry
            coords = jax.lax.stop_gradient(coords)
            fcorrs = corr_sample(pyramid, track_feats, coords, cfg.corr_radius)  # [B,S,N,L]
            fcorrs = Mlp(cfg.hidden_size, latent, name="corr_mlp")(fcorrs.transpose(0, 2, 1, 3))
            flows = (coords - coords[:, 0:1]).transpose(0, 2, 1, 3)  # [B,N,S,2]
            flows_emb = flow_embedding(flows, latent // 2)
            flows_emb = jnp.concatenate(
                [flows_emb, flows / float(cfg.max_scale), flows / float(cfg.max_scale)], axis=-1
            )
            feats_t = track_feats.transpose(0, 2, 1, 3)  # [B,N,S,C]
            x = jnp.concatenate([flows_emb, fcorrs, feats_t], axis=-1)  # [B,N,S,D]
            x = x + pos_emb[:, :, None]
            x = x + ref[:, None]
            delta = EfficientUpdateFormer(
                input_dim=transformer_dim,
                hidden_size=cfg.hidden_size,
                output_dim=latent + 2,
                depth=cfg.depth,
                num_heads=cfg.num_heads,
                mlp_ratio=cfg.mlp_ratio,
                num_virtual_tracks=cfg.num_virtual_tracks,
                name="updateformer",
            )(x)  # [B,N,S,C+2]
            delta_coords, delta_feats = delta[..., :2], delta[..., 2:]
            upd = nn.GroupNorm(num_groups=1, epsilon=_LN_EPS, use_fast_variance=False, name="ffeat_norm")(
                delta_feats.reshape(-1, latent)
            )
            feats_t = gelu(Dense(latent, name="ffeat_updater_0")(upd)) + feats_t.reshape(-1, latent)
            track_feats = feats_t.reshape(b, n, s, latent).transpose(0, 2, 1, 3)
            coords = coords + delta_coords.transpose(0, 2, 1, 3)
            coords = coords.at[:, 0].set(query)
            return (coords, track_feats), coords * float(cfg.stride)

        scan = nn.scan(step, variable_broadcast="params", split_rngs={"params": False}, length=iters)
        (coords, track_feats), preds = scan(self, (coords, track_feats), None)
        coord_preds = [preds[i] for i in range(iters)]

        flat = track_feats.reshape(b * s * n, latent)
        vis = jax.nn.sigmoid(vis_predictor(flat).reshape(b, s, n))
        conf = jax.nn.sigmoid(conf_predictor(flat).reshape(b, s, n)) if conf_predictor else None
        return coord_preds, vis, conf


class TrackHead(nn.Module):
    """Track head: DPT feature extractor (``feature_extractor``) + tracker (``tracker``).

    Call:
      tokens_list: aggregator outputs, one ``[B, S, T, dim_in]`` per layer;
      image_hw: ``(H, W)`` of the input images;
      patch_start_idx: index of the first patch token;
      query_points: ``[B, N, 2]`` pixel ``(x, y)`` queries in frame 0;
      iters: refinement steps (default ``config.iters``).

    Returns:
      ``(coord_preds, vis, conf)``: a list of ``iters`` arrays ``[B, S, N, 2]`` (pixels; the
      last is the track), visibility ``[B, S, N]`` and confidence ``[B, S, N]`` (``None``
      when ``config.predict_conf`` is off), all after a sigmoid.
    """

    config: TrackHeadConfig

    @nn.compact
    def __call__(
        self,
        tokens_list: Sequence[jax.Array],
        image_hw: Sequence[int],
        patch_start_idx: int,
        query_points: jax.Array,
        iters: Optional[int] = None,
    ):
        fe_cfg = self.config.feature_extractor
        batch = select_layers(tokens_list, fe_cfg.intermediate_layer_idx)[0].shape[0]
        check_query_points(query_points, batch)
        if not fe_cfg.feature_only or fe_cfg.features != self.config.features:
            raise ValueError(
                f"track head: the feature extractor must be feature_only with features == {self.config.features}"
            )
        fmaps = DPTHead(fe_cfg, name="feature_extractor")(tokens_list, tuple(image_hw), patch_start_idx)
        return BaseTrackerPredictor(self.config, name="tracker")(query_points, fmaps, iters)
