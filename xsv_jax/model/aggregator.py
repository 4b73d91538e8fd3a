"""The aggregator: DINO patch tokens + special tokens, then alternating frame / global blocks.

tokens of one frame: ``[camera, reg_0 .. reg_3, patch_0 .. patch_{P-1}]`` (N = P + 5);
layer i: frame block (attention inside each frame) -> f_i, global block (attention across
frames: causal mask, full, or a streaming KV cache) -> g_i; intermediate i = concat(f_i, g_i)
``[B, S, N, 2C]``. Only the layers some head reads are kept (all of them on request).
"""

from __future__ import annotations

from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from xsv_jax.kvcache.cache import KVCache
from xsv_jax.model.config import AggregatorConfig, DPTHeadConfig, ModelConfig
from xsv_jax.model.dino import dino_forward, init_dino
from xsv_jax.model.layers import Block, apply_block, init_layers, layer_names, patch_positions, rope_tables

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "SpecialTokens",
    "add_special_tokens",
    "aggregator_block",
    "causal_frame_mask",
    "embed_frames",
    "frame_positions",
    "init_aggregator",
    "layers_needed",
    "patch_tokens",
    "run_layers",
]

Array = jax.Array

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def aggregator_block(cfg: AggregatorConfig) -> Block:
    return Block(
        cfg.embed_dim,
        cfg.num_heads,
        cfg.mlp_hidden,
        cfg.qkv_bias,
        cfg.proj_bias,
        cfg.ffn_bias,
        qk_norm=cfg.qk_norm,
        rope_base=cfg.rope_freq,
        ln_eps=cfg.ln_eps,
        init_values=0.01,
    )


class SpecialTokens(nn.Module):
    """``camera_token [1, 2, 1, C]`` and ``register_token [1, 2, R, C]``: index 0 for the first
    frame of a sequence, index 1 for every later frame."""

    cfg: AggregatorConfig

    @nn.compact
    def __call__(self) -> tuple[Array, Array]:
        c = self.cfg.embed_dim
        init = nn.initializers.normal(1e-6)
        cam = self.param("camera_token", init, (1, 2, 1, c))
        reg = self.param("register_token", init, (1, 2, self.cfg.num_register_tokens, c))
        return cam, reg


def init_aggregator(cfg: ModelConfig, key: Array, image_hw: tuple[int, int]) -> dict:
    k_dino, k_tok, k_frame, k_global = jax.random.split(key, 4)
    agg = cfg.aggregator
    params = dict(SpecialTokens(agg).init(k_tok)["params"])
    params["patch_embed"] = init_dino(cfg.patch_embed, k_dino, image_hw)
    x = jnp.zeros((1, agg.patch_start_idx + 1, agg.embed_dim), jnp.float32)
    params.update(init_layers(aggregator_block(agg), k_frame, "frame_blocks", agg.depth, x))
    params.update(init_layers(aggregator_block(agg), k_global, "global_blocks", agg.depth, x))
    return params


def embed_frames(
    params: dict, images: Array, cfg: ModelConfig, first_frame: Array | bool | None = None, *, remat: bool = False
) -> Array:
    """Frame tokens before the first block: :func:`patch_tokens` then :func:`add_special_tokens`.

    Args:
      images: ``[B, S, H, W, 3]`` in [0, 1].
      first_frame: see :func:`add_special_tokens`.
    Returns ``[B, S, N, C]``.
    """
    return add_special_tokens(params, patch_tokens(params, images, cfg, remat=remat), first_frame)


def patch_tokens(params: dict, images: Array, cfg: ModelConfig, *, remat: bool = False) -> Array:
    """The DINO patch tokens of each frame on its own: ``[B, S, H, W, 3]`` in [0, 1] -> ``[B, S, P, C]``.

    Frames do not interact here, so a stream may embed a chunk of frames in one batch
    ("Chunks of frames" in :mod:`xsv_jax.stream`).
    """
    b, s, h, w, _ = images.shape
    # constants in the images' dtype, so a bf16 forward stays bf16
    x = (images - jnp.asarray(IMAGENET_MEAN, images.dtype)) / jnp.asarray(IMAGENET_STD, images.dtype)
    patches = dino_forward(params["patch_embed"], x.reshape(b * s, h, w, 3), cfg.patch_embed, remat=remat)
    return patches.reshape(b, s, patches.shape[1], patches.shape[2])


def add_special_tokens(params: dict, patches: Array, first_frame: Array | bool | None = None) -> Array:
    """``[camera, registers, patches]`` per frame: ``[B, S, P, C]`` -> ``[B, S, N, C]``.

    ``first_frame``: None for a whole sequence (frame 0 gets the first-frame tokens, later
    frames the others); streaming, bool ``[]`` (S = 1) or ``[S]``: whether each frame is the
    stream's first.
    """
    b, s = patches.shape[:2]
    cam, reg = params["camera_token"], params["register_token"]  # [1, 2, ., C]
    special = jnp.concatenate([cam, reg], axis=2)[0]  # [2, 5, C]
    if first_frame is None:
        which = jnp.where(jnp.arange(s) == 0, 0, 1)
        per_frame = special[which]  # [S, 5, C]
    else:
        first = jnp.reshape(first_frame, (-1, 1, 1))
        per_frame = jnp.where(first, special[0], special[1])  # [S or 1, 5, C]
    per_frame = jnp.broadcast_to(per_frame[None], (b, s, *special.shape[1:])).astype(patches.dtype)
    return jnp.concatenate([per_frame, patches], axis=2)


def frame_positions(cfg: ModelConfig, image_hw: tuple[int, int]) -> np.ndarray:
    """RoPE positions of one frame's tokens ``[N, 2]``."""
    p = cfg.patch_size
    return patch_positions(image_hw[0] // p, image_hw[1] // p, cfg.aggregator.patch_start_idx)


def layers_needed(cfg: ModelConfig, track: bool = False) -> tuple[int, ...]:
    """Aggregator layers whose outputs some head reads."""
    need = {cfg.aggregator.depth - 1}
    for head in vars(cfg).values():  # every dense (DPT) head of the config
        if isinstance(head, DPTHeadConfig):
            need.update(head.intermediate_layer_idx)
    if track and cfg.track_head is not None:
        need.update(cfg.track_head.feature_extractor.intermediate_layer_idx)
    return tuple(sorted(need))


def run_layers(
    params: dict,
    tokens: Array,
    cfg: ModelConfig,
    image_hw: tuple[int, int],
    *,
    keep: Sequence[int],
    global_mask: Optional[Array] = None,
    global_kv: Optional[KVCache] = None,
    cache_ids: Optional[Array] = None,
    remat: bool = False,
) -> tuple[dict[int, Array], Optional[KVCache]]:
    """The alternating blocks, layer by layer.

    Args:
      tokens: ``[B, S, N, C]`` from :func:`embed_frames`.
      keep: layer indices whose intermediates to return.
      global_mask: bool ``[S*N, S*N]`` (True = may attend) for the batch forward, or None.
      global_kv: streaming: one cache per global block; the global blocks attend over them and
        return them updated. :class:`xsv_jax.kvcache.cache.LayerCache` s take one frame (S = 1);
        :class:`xsv_jax.kvcache.cache.FrameChunk` s take a chunk of S frames ("Chunks of frames" in
        :mod:`xsv_jax.stream`; the result is that of S streaming calls).
      cache_ids: ``[B, S*N]`` identities of the current tokens (when the caches record them).
    Returns:
      ``({layer: [B, S, N, 2C]}, the updated global caches (of the kind given) or None)``.
    """
    agg = cfg.aggregator
    block = aggregator_block(agg)
    b, s, n, c = tokens.shape
    pos = frame_positions(cfg, image_hw)  # [N, 2]
    rope_frame = rope_global = None
    if agg.rope_freq is not None:  # once for all blocks
        head_dim = agg.embed_dim // agg.num_heads
        rope_frame = rope_tables(pos, head_dim, agg.rope_freq)
        rope_global = rope_tables(np.tile(pos, (s, 1)), head_dim, agg.rope_freq)  # [S*N] positions
    keep = set(keep)
    inter, new_kv = {}, []
    x = tokens
    frame_names, global_names = layer_names("frame_blocks", agg.depth), layer_names("global_blocks", agg.depth)
    for i in range(agg.depth):
        f, _ = apply_block(block, params[frame_names[i]], x.reshape(b * s, n, c), rope_frame, remat=remat)
        f = f.reshape(b, s, n, c)
        layer_kv = None if global_kv is None else global_kv[i]
        if layer_kv is not None and i:  # what the layer before left for this one
            layer_kv = layer_kv.follow(new_kv[i - 1])
        g, layer_kv = apply_block(
            block,
            params[global_names[i]],
            f.reshape(b, s * n, c),
            rope_global,
            global_mask,
            layer_kv,
            cache_ids,
            remat=remat,
        )
        new_kv.append(layer_kv)
        x = g.reshape(b, s, n, c)
        if i in keep:
            inter[i] = jnp.concatenate([f, x], axis=-1)
    return inter, (tuple(new_kv) if global_kv is not None else None)


def causal_frame_mask(s: int, n: int) -> np.ndarray:
    """``[S*N, S*N]`` bool: a token may attend to every token of its own and earlier frames."""
    frame = np.arange(s * n) // n
    return frame[None, :] <= frame[:, None]
