"""DINOv2-with-registers patch embed (``aggregator.patch_embed``).

images ``[B, H, W, 3]`` (ImageNet-normalised) -> patch tokens ``[B, P, C]`` (the final-norm
patch outputs; DINO's own cls and register outputs are discarded, as in the reference).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from xsv_jax.model.config import DinoConfig
from xsv_jax.model.layers import Block, apply_layers, init_layers, layer_names, layer_norm

__all__ = ["DinoEmbed", "DinoNorm", "PatchConv", "dino_block", "dino_forward", "init_dino", "interpolate_pos_embed"]

Array = jax.Array


def dino_block(cfg: DinoConfig) -> Block:
    return Block(
        cfg.embed_dim,
        cfg.num_heads,
        cfg.mlp_hidden,
        cfg.qkv_bias,
        cfg.proj_bias,
        cfg.ffn_bias,
        qk_norm=False,
        rope_base=None,
        ln_eps=cfg.ln_eps,
        init_values=1.0,
    )


def interpolate_pos_embed(pos_embed: Array, grid_hw: tuple[int, int]) -> Array:
    """The position table for a ``grid_h x grid_w`` patch grid.

    The stored ``[1, 1 + M*M, C]`` table is used as is for the square ``M x M`` grid; otherwise
    its patch rows are resized with antialiased bicubic (Keys a = -0.5, PIL style), size-based,
    as the reference's ``interpolate_offset=0`` path does. Returns ``[1, 1 + gh*gw, C]``.
    """
    m2 = pos_embed.shape[1] - 1
    m = int(round(m2**0.5))
    gh, gw = grid_hw
    if gh == m and gw == m:
        return pos_embed
    cls_row = pos_embed[:, :1]
    grid = pos_embed[0, 1:].astype(jnp.float32).reshape(m, m, -1)
    grid = jax.image.resize(grid, (gh, gw, grid.shape[-1]), method="cubic", antialias=True)
    return jnp.concatenate([cls_row, grid.reshape(1, gh * gw, -1).astype(pos_embed.dtype)], axis=1)


class DinoEmbed(nn.Module):
    """Everything of the patch embed except its blocks: conv, cls, registers, position table."""

    cfg: DinoConfig

    @nn.compact
    def __call__(self, images: Array) -> Array:
        """images ``[B, H, W, 3]`` -> tokens ``[B, 1 + R + P, C]`` (cls, registers, patches)."""
        cfg = self.cfg
        c, p = cfg.embed_dim, cfg.patch_size
        init = nn.initializers.normal(0.02)
        cls_token = self.param("cls_token", init, (1, 1, c))
        pos_embed = self.param("pos_embed", init, (1, 1 + cfg.grid_size**2, c))
        registers = self.param("register_tokens", init, (1, cfg.num_register_tokens, c))
        self.param("mask_token", nn.initializers.zeros, (1, c))  # unused at inference
        b, h, w, _ = images.shape
        x = PatchConv(c, p, name="patch_embed")(images)  # [B, P, C]
        x = jnp.concatenate([jnp.broadcast_to(cls_token, (b, 1, c)), x], axis=1)
        x = x + interpolate_pos_embed(pos_embed, (h // p, w // p))
        return jnp.concatenate([x[:, :1], jnp.broadcast_to(registers, (b, registers.shape[1], c)), x[:, 1:]], axis=1)


class PatchConv(nn.Module):
    """14x14 stride-14 conv (``patch_embed.proj``), flattened row-major to tokens."""

    dim: int
    patch: int

    @nn.compact
    def __call__(self, images: Array) -> Array:
        x = nn.Conv(self.dim, (self.patch, self.patch), strides=(self.patch, self.patch), padding="VALID", name="proj")(
            images
        )
        b, gh, gw, c = x.shape
        return x.reshape(b, gh * gw, c)


class DinoNorm(nn.Module):
    cfg: DinoConfig

    @nn.compact
    def __call__(self, x: Array) -> Array:
        return layer_norm(self.cfg.ln_eps, "norm")(x)


def init_dino(cfg: DinoConfig, key: Array, image_hw: tuple[int, int]) -> dict:
    """Random params of the patch embed (the same tree a checkpoint converts to)."""
    k_embed, k_blocks, k_norm = jax.random.split(key, 3)
    img = jnp.zeros((1, *image_hw, 3), jnp.float32)
    params = DinoEmbed(cfg).init(k_embed, img)["params"]
    tokens = jnp.zeros((1, 4, cfg.embed_dim), jnp.float32)
    params.update(init_layers(dino_block(cfg), k_blocks, "blocks", cfg.depth, tokens))
    params["norm"] = DinoNorm(cfg).init(k_norm, tokens)["params"]["norm"]
    return params


def dino_forward(params: dict, images: Array, cfg: DinoConfig, *, remat: bool = False) -> Array:
    """Patch tokens of normalised images.

    Args:
      params: the ``aggregator.patch_embed`` subtree.
      images: ``[B, H, W, 3]`` ImageNet-normalised, H and W multiples of the patch size.
    Returns:
      ``[B, P, C]``: ``x_norm_patchtokens`` (final LayerNorm, cls and registers dropped).
    """
    own = set(layer_names("blocks", cfg.depth)) | {"norm"}
    embed_params = {k: v for k, v in params.items() if k not in own}
    x = DinoEmbed(cfg).apply({"params": embed_params}, images)
    x = apply_layers(dino_block(cfg), params, "blocks", cfg.depth, x, remat=remat)
    x = DinoNorm(cfg).apply({"params": {"norm": params["norm"]}}, x)
    return x[:, 1 + cfg.num_register_tokens :]
