"""Camera head: iterative pose refinement with adaLN modulation and a 4-block trunk.

Per iteration j (of ``num_iterations``)::

    m = embed_pose(empty_pose_tokens if j == 0 else pred_raw)
    shift, scale, gate = split3(poseLN_modulation_1(silu(m)))
    x = gate * (adaln(tok) * (1 + scale) + shift) + tok        # tok = token_norm(camera token)
    pred_raw += pose_branch(trunk_norm(trunk(x)))              # pred_raw = delta at j == 0
    out_j = [T, quat, fov] with their activations

In a batch the trunk attends over the S pose tokens of the same iteration, frame-causally;
streaming, each trunk block keeps its own KV cache that gains one token per iteration, so
iteration j of frame t attends over all iterations of earlier frames plus iterations 0..j of
frame t (the reference's streaming recurrence, which differs from batch even at frame 0).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from xsv_jax.kvcache.cache import KVCache
from xsv_jax.model.config import CameraHeadConfig
from xsv_jax.model.heads import activations
from xsv_jax.model.layers import Block, Dense, Mlp, apply_block, apply_layers, init_layers, layer_names, layer_norm

__all__ = [
    "CameraParts",
    "POSE_DIM",
    "activate_pose",
    "camera_batch",
    "camera_stream",
    "init_camera_head",
    "trunk_block",
]

Array = jax.Array
POSE_DIM = 9


def trunk_block(cfg: CameraHeadConfig) -> Block:
    return Block(
        cfg.dim_in, cfg.num_heads, cfg.mlp_hidden, qk_norm=False, rope_base=None, ln_eps=cfg.ln_eps, init_values=0.01
    )


def _act(x: Array, kind: str) -> Array:
    if kind not in activations.POSE:
        raise ValueError(f"unknown pose activation {kind!r}")
    return activations.POSE[kind](x)


def activate_pose(pred: Array, cfg: CameraHeadConfig) -> Array:
    """``[..., 9]`` raw encoding -> [T (3), quaternion xyzw (4), FoV h/w (2)] activated."""
    return jnp.concatenate(
        [_act(pred[..., :3], cfg.trans_act), _act(pred[..., 3:7], cfg.quat_act), _act(pred[..., 7:], cfg.fl_act)],
        axis=-1,
    )


class CameraParts(nn.Module):
    """The camera head's non-trunk parameters and the two halves of an iteration."""

    cfg: CameraHeadConfig

    def setup(self):
        c = self.cfg.dim_in
        self.token_norm = layer_norm(self.cfg.ln_eps, "token_norm")
        self.trunk_norm = layer_norm(self.cfg.ln_eps, "trunk_norm")
        self.adaln_norm = layer_norm(self.cfg.adaln_eps, "adaln_norm", use_affine=False)
        self.empty_pose_tokens = self.param("empty_pose_tokens", nn.initializers.zeros, (1, 1, POSE_DIM))
        self.embed_pose = Dense(c, name="embed_pose")
        self.poseLN_modulation_1 = Dense(3 * c, name="poseLN_modulation_1")
        self.pose_branch = Mlp(c // 2, POSE_DIM, name="pose_branch")

    def normalize(self, camera_tokens: Array) -> Array:
        """``[B, S, C]`` camera tokens of the last aggregator layer -> token_norm'd."""
        return self.token_norm(camera_tokens)

    def empty_pose(self, pose_tokens: Array) -> Array:
        """What iteration 0 embeds: the empty pose tokens, ``[B, S, 9]`` for ``pose_tokens [B, S, C]``."""
        return jnp.broadcast_to(self.empty_pose_tokens, (*pose_tokens.shape[:-1], POSE_DIM))

    def modulate(self, pose_tokens: Array, pred_raw: Array) -> Array:
        """Trunk input of one iteration; ``pred_raw`` ``[B, S, 9]`` (:meth:`empty_pose` at iteration 0)."""
        m = self.embed_pose(jax.lax.stop_gradient(pred_raw))
        shift, scale, gate = jnp.split(self.poseLN_modulation_1(jax.nn.silu(m)), 3, axis=-1)
        return gate * (self.adaln_norm(pose_tokens) * (1 + scale) + shift) + pose_tokens

    def predict(self, trunk_out: Array) -> Array:
        """Trunk output ``[B, S, C]`` -> pose delta ``[B, S, 9]``."""
        return self.pose_branch(self.trunk_norm(trunk_out))

    def __call__(self, camera_tokens: Array) -> Array:  # used by init only
        tok = self.normalize(camera_tokens)
        return self.predict(self.modulate(tok, self.empty_pose(tok)))


def init_camera_head(cfg: CameraHeadConfig, key: Array) -> dict:
    k_parts, k_trunk = jax.random.split(key)
    x = jnp.zeros((1, 1, cfg.dim_in), jnp.float32)
    params = dict(CameraParts(cfg).init(k_parts, x)["params"])
    params.update(init_layers(trunk_block(cfg), k_trunk, "trunk", cfg.trunk_depth, x))
    return params


def _parts(params: dict, cfg: CameraHeadConfig) -> dict:
    trunk = set(layer_names("trunk", cfg.trunk_depth))
    return {"params": {k: v for k, v in params.items() if k not in trunk}}


def _refine(params: dict, cfg: CameraHeadConfig, camera_tokens: Array, run_trunk, carry=None, trace=None):
    """The iteration loop; ``run_trunk(x, iteration, carry) -> (x, carry)`` runs the trunk blocks
    (``iteration``: int32 ``[]``; ``carry``: the streaming caches). Returns ``(per-iteration poses
    [num_iterations, B, S, 9], carry)``, and with ``trace(carry) -> pytree`` also that pytree
    after each iteration (stacked over the iterations).

    One ``lax.scan`` over the iterations, so the program holds the trunk once, not once per
    iteration (its weights are the same in every iteration). Iteration 0 embeds the empty pose
    tokens and its ``pred_raw`` is ``0 + delta`` (= ``delta``, the reference's first value).
    """
    parts, variables = CameraParts(cfg), _parts(params, cfg)
    tok = parts.apply(variables, camera_tokens, method=CameraParts.normalize)

    def iteration(state, it):
        embedded, pred_raw, carry = state
        x = parts.apply(variables, tok, embedded, method=CameraParts.modulate)
        x, carry = run_trunk(x, it, carry)
        pred_raw = pred_raw + parts.apply(variables, x, method=CameraParts.predict)
        out = activate_pose(pred_raw, cfg)
        return (pred_raw, pred_raw, carry), (out if trace is None else (out, trace(carry)))

    empty = parts.apply(variables, tok, method=CameraParts.empty_pose)
    start = (empty, jnp.zeros_like(empty), carry)
    (_, _, carry), ys = jax.lax.scan(iteration, start, jnp.arange(cfg.num_iterations, dtype=jnp.int32))
    if trace is None:
        return ys, carry
    return ys[0], carry, ys[1]


def camera_batch(
    params: dict, camera_tokens: Array, cfg: CameraHeadConfig, *, causal: bool = True, remat: bool = False
) -> Array:
    """All frames at once. ``camera_tokens`` ``[B, S, C]`` -> per-iteration poses
    ``[num_iterations, B, S, 9]``."""
    s = camera_tokens.shape[1]
    mask = jnp.tril(jnp.ones((s, s), bool)) if causal else None
    block = trunk_block(cfg)

    def run_trunk(x, _, carry):
        return apply_layers(block, params, "trunk", cfg.trunk_depth, x, None, mask, remat=remat), carry

    return _refine(params, cfg, camera_tokens, run_trunk)[0]


def camera_stream(
    params: dict, camera_tokens: Array, cfg: CameraHeadConfig, kv: KVCache, frame: Array, trace=None
) -> tuple[Array, KVCache]:
    """One streaming frame. ``camera_tokens`` ``[B, 1, C]``; ``kv`` one cache per trunk block
    (each gains one token per iteration; each block's cache reads what the block before it left
    in the same iteration, :meth:`~xsv_jax.kvcache.cache.LayerCache.follow`). Returns the
    per-iteration poses ``[num_iterations, B, 1, 9]`` and the caches (with ``trace(caches)``, also
    its pytree after each iteration, stacked: :func:`_refine`)."""
    block = trunk_block(cfg)
    batch = camera_tokens.shape[0]
    names = layer_names("trunk", cfg.trunk_depth)

    def run_trunk(x, it, caches):
        ids = None
        if caches[0].ids is not None:
            ids = jnp.full((batch, 1), frame * cfg.num_iterations + it, jnp.int32)
        updated = []
        for name, layer_cache in zip(names, caches):
            if updated:
                layer_cache = layer_cache.follow(updated[-1])
            x, layer_cache = apply_block(block, params[name], x, None, None, layer_cache, ids)
            updated.append(layer_cache)
        return x, tuple(updated)

    return _refine(params, cfg, camera_tokens, run_trunk, tuple(kv), trace)
