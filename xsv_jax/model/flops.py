"""Model FLOPs per streamed frame (2 FLOPs per multiply-add).

Counted: every linear layer, the attention products (QK^T and AV), every convolution of the
DPT heads and the patch embedding. LayerNorm, RoPE, softmax, activations, resizes, pooling and
the pruning scores are below 1 % and ignored. The formulas are derived from a
:class:`~xsv_jax.model.config.ModelConfig`, so they hold for any depth, width or head size; for the
released model at 392 x 518 (N = 1041 tokens) they give (checked against torch's FLOP counter): patch embed
1.25 G, all linear layers 1886.2 G, DINO + frame attention 213.1 G, global attention
102.3 M per attended key, depth / point head 225.7 / 225.8 G, camera head (first frame) 1.73 G.

``keys_attended`` (L) is the number of keys each global layer attends over at this frame:
the valid cache before the frame plus the frame's own N tokens (``(t + 1) N`` without a bound).
A fixed-shape cache computes over its whole (masked) buffer; these are *model* FLOPs, the
work the algorithm needs, not what a given kernel executes.
"""

from __future__ import annotations

from typing import Optional, Sequence

from xsv_jax.model.config import DPTHeadConfig, ModelConfig
from xsv_jax.model.heads.registry import HEADS

__all__ = ["block_flops", "camera_head_flops", "dpt_head_flops", "flops_per_frame", "stream_keys"]

POSE_DIM = 9
FEATURES_2 = 32  # output_conv2's hidden channels, hard-coded in the reference DPT head


def block_flops(tokens: int, keys: int, dim: int, hidden: int) -> tuple[float, float]:
    """(linear, attention) FLOPs of one pre-LN transformer block.

    Linear: qkv (3 dim^2), proj (dim^2) and the two MLP layers (2 dim hidden), at 2 FLOPs per
    multiply-add; attention: QK^T and AV over ``keys`` keys, ``4 tokens keys dim``.
    """
    linear = 2.0 * tokens * (4 * dim * dim + 2 * dim * hidden)
    attention = 4.0 * tokens * keys * dim
    return linear, attention


def _conv(pixels: int, kernel: int, c_in: int, c_out: int) -> float:
    """A k x k convolution producing ``pixels`` outputs."""
    return 2.0 * pixels * kernel * kernel * c_in * c_out


def _stride2(n: int) -> int:
    return (n - 1) // 2 + 1


def dpt_head_flops(head: DPTHeadConfig, image_hw: Sequence[int]) -> float:
    """FLOPs of one DPT head for one frame (projections, resizes, fusion, output convs)."""
    p = head.patch_size
    h, w = int(image_hw[0]) // p, int(image_hw[1]) // p
    oc, f = head.out_channels, head.features
    s1, s2, s3, s4 = 16 * h * w, 4 * h * w, h * w, _stride2(h) * _stride2(w)
    total = sum(_conv(s3, 1, head.dim_in, c) for c in oc)  # projects_k
    total += _conv(s3, 4, oc[0], oc[0]) + _conv(s3, 2, oc[1], oc[1])  # ConvTranspose x4, x2
    total += _conv(s4, 3, oc[3], oc[3])  # 3x3 stride-2 conv
    total += sum(_conv(s, 3, c, f) for s, c in zip((s1, s2, s3, s4), oc))  # layer*_rn
    rcu = lambda s: 2 * _conv(s, 3, f, f)  # noqa: E731
    total += rcu(s4) + _conv(s3, 1, f, f)  # refinenet4
    for size, out in ((s3, s2), (s2, s1), (s1, 4 * s1)):  # refinenet3, 2, 1
        total += 2 * rcu(size) + _conv(out, 1, f, f)
    half = f if head.feature_only else f // 2
    total += _conv(4 * s1, 3, f, half)  # output_conv1
    if not head.feature_only:
        full = (h * p // head.down_ratio) * (w * p // head.down_ratio)
        total += _conv(full, 3, half, FEATURES_2) + _conv(full, 1, FEATURES_2, head.output_dim)
    return total


def camera_head_flops(config: ModelConfig, camera_keys: Optional[Sequence[int]] = None) -> float:
    """FLOPs of the camera head for one frame.

    ``camera_keys[j]`` is the number of keys the trunk attends over at iteration ``j`` (default:
    the first frame, ``j + 1``); in an unbounded stream it is ``iters * t + j + 1`` at frame t.
    """
    cam = config.camera_head
    if cam is None:
        return 0.0
    keys = list(camera_keys) if camera_keys is not None else [j + 1 for j in range(cam.num_iterations)]
    if len(keys) != cam.num_iterations:
        raise ValueError(f"camera_keys needs {cam.num_iterations} entries (one per iteration), got {len(keys)}")
    d = cam.dim_in
    per_iter = 2.0 * (POSE_DIM * d + d * 3 * d + d * (d // 2) + (d // 2) * POSE_DIM)  # embed, adaLN, branch
    total = 0.0
    for k in keys:
        linear, attention = block_flops(1, k, d, cam.mlp_hidden)
        total += per_iter + cam.trunk_depth * (linear + attention)
    return total


def flops_per_frame(
    config: ModelConfig, image_hw: Sequence[int], keys_attended: int, camera_keys: Optional[Sequence[int]] = None
) -> dict[str, float]:
    """Model FLOPs of one streamed frame, by component.

    Args:
      config: the architecture.
      image_hw: (H, W) of the frame.
      keys_attended: L, keys attended by each global layer at this frame (see the module doc).
      camera_keys: per-iteration keys of the camera trunk (see :func:`camera_head_flops`).

    Returns:
      FLOPs (floats) under ``patch_embed``, ``linear`` (every block of DINO, frame and global
      attention), ``frame_attention`` (DINO + frame blocks' QK^T / AV), ``global_attention``,
      ``aggregator`` (the sum of those four), one entry per counted head of
      :data:`xsv_jax.model.heads.registry.HEADS` (``camera_head``, ``depth_head``, ``point_head``: those
      of the released model always, 0 when the config leaves one out; any other head when the
      config has it) and ``total``.
    """
    dino, agg = config.patch_embed, config.aggregator
    p = config.patch_size
    patches = (int(image_hw[0]) // p) * (int(image_hw[1]) // p)
    n = config.tokens_per_frame(image_hw)
    n_dino = patches + 1 + dino.num_register_tokens
    dino_lin, dino_att = block_flops(n_dino, n_dino, dino.embed_dim, dino.mlp_hidden)
    frame_lin, frame_att = block_flops(n, n, agg.embed_dim, agg.mlp_hidden)
    glob_lin, glob_att = block_flops(n, int(keys_attended), agg.embed_dim, agg.mlp_hidden)
    out = {
        "patch_embed": 2.0 * patches * p * p * 3 * dino.embed_dim,
        "linear": dino.depth * dino_lin + agg.depth * (frame_lin + glob_lin),
        "frame_attention": dino.depth * dino_att + agg.depth * frame_att,
        "global_attention": agg.depth * glob_att,
    }
    out["aggregator"] = sum(out.values())
    total = out["aggregator"]
    for head in HEADS:  # the released model's heads always (0 when left out), others when configured
        if head.flops and (head.released is not None or getattr(config, head.name) is not None):
            out[head.name] = _head_flops(config, head, image_hw, camera_keys)
            total += out[head.name]
    out["total"] = total
    return out


def _head_flops(config: ModelConfig, head, image_hw: Sequence[int], camera_keys: Optional[Sequence[int]]) -> float:
    """FLOPs of one head of :data:`~xsv_jax.model.heads.registry.HEADS` for one frame, by its kind (0 when
    the config leaves it out)."""
    if head.kind == "camera":
        return camera_head_flops(config, camera_keys)
    cfg = getattr(config, head.name)
    if head.kind == "dense":
        return dpt_head_flops(cfg, image_hw) if cfg else 0.0
    raise NotImplementedError(f"no FLOP formula for a head of kind {head.kind!r} ({head.name})")


def stream_keys(config: ModelConfig, cache, image_hw: Sequence[int], frame: int) -> tuple[int, list[int]]:
    """Keys attended at 0-based ``frame`` of a stream under ``cache`` (a ``CacheConfig``).

    Returns ``(global L, per-iteration camera keys)``: the valid cache before the call (capped by
    the policy's store, see :mod:`xsv_jax.kvcache.cache`) plus the call's own tokens.
    """
    n = config.tokens_per_frame(image_hw)
    big = 1 << 62

    def valid_before(calls: int, per_call: int) -> int:
        store = cache.capacity(per_call).store if cache.bounded else big
        return min(calls * per_call, store)

    keys = valid_before(frame, n) + n
    cam_keys = []
    if config.camera_head is not None:
        iters = config.camera_head.num_iterations
        cam_keys = [valid_before(frame * iters + j, 1) + 1 for j in range(iters)]
    return keys, cam_keys
