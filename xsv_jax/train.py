"""Training: gradients through the model and the stream, and StreamVGGT's distillation recipe.

StreamVGGT is trained by distilling the offline VGGT (teacher: global attention over every
frame) into the streaming model (student: frame-causal attention), with the teacher frozen,
the student initialised from the same weights and its patch embed frozen. Here::

    teacher = forward(teacher_params, video, causal=False)   # offline VGGT, no gradient
    student = forward(student_params, video, causal=True)    # StreamVGGT's batch forward
    loss, aux = distillation_loss(student_params, teacher_params, {"images": video}, config=cfg)

    optimizer = make_optimizer(lr=1e-4, warmup_steps=100, total_steps=10_000)
    opt_state = optimizer.init(params)
    train_step = make_train_step(cfg, optimizer)               # jit-compiled, compiles once
    params, opt_state, metrics = train_step(params, opt_state, batch, teacher_params)

The loss
--------
StreamVGGT's ``DistillLoss`` (``src/dust3r/losses.py``; the loop is ``src/train.py``):
``total = 20 * L_camera + 20 * L_depth + 10 * L_pmap`` (weights in :class:`DistillWeights`),
the teacher's outputs standing in for ground truth:

* ``L_camera``: Huber (delta 0.1, mean) on the pose encoding's components, weighted
  ``1.0 * T[0:3] + 1.0 * quaternion[3:7] + 0.5 * FoV[7:9]``.
* ``L_depth`` / ``L_pmap`` (``DepthOrPmapLoss`` in its training mode), per frame and then
  averaged over frames: both maps are divided by their mean distance to the origin over the
  valid pixels (``normalize_pointcloud``), the student is aligned to the teacher by the
  closed-form least-squares scale and shift over the frame (batch pooled, as the reference),
  then ``mean_valid(conf * |aligned - target|) + L_grad - alpha * mean_valid(log conf)``
  with ``conf`` the *student's* confidence (clamped at 1e-6) and ``alpha = 0.1``. ``L_grad``
  is, for depth, the L1 of the horizontal and vertical finite differences (masked), for points
  the multi-scale (strides 1, 2, 4) normal loss ``1 - cos`` between the normals of the two
  point maps from four neighbour cross products (zero padding at the border, as the reference;
  the reference's validity mask does not enter this term). One deliberate difference: a cross
  product shorter than 1e-6 gives a zero normal (cos 0, no gradient) where the reference
  divides it by 1e-6 and keeps its rounding noise.

Implemented: all three terms above, with the reference's constants and reductions. Left out:
``L_track`` (``0.05 * 10 * L_track``: track positions weighted by the student's track
confidence plus a visibility BCE) -- it needs query points sampled from ground-truth valid
masks and the track head, which the distillation configs here do not carry; its weight is not
in :class:`DistillWeights`. Without a ``valid_mask`` in the batch every pixel is valid (the
reference takes its masks from the dataset; an all-invalid frame counts every pixel, as there).

Because ``conf >= 1`` (``expp1``) and the regulariser is ``-alpha log conf``, the total can go
below zero once the student matches the teacher closely (the optimum confidence is
``alpha / |error|``). ``aux`` therefore also reports the confidence-free regression errors
``depth_l1`` / ``pmap_l1`` and the unweighted ``camera`` loss, which are the numbers to watch.

From ground truth
-----------------
:func:`supervised_loss` (and :func:`make_supervised_train_step`) puts the ground truth in the
teacher's place: :func:`ground_truth_targets` turns a batch of the procedural scenes' keys
(``depth``, ``points``, ``extrinsic``, ``intrinsic``) into the pose encoding, depth and world
points at unit scene scale (:func:`normalize_ground_truth`: divided by the mean distance of the
valid points to the first camera, whose frame is the world frame, as VGGT normalises its
training data), and :func:`loss_terms` scores the model's frame-causal outputs against them with
the same terms, constants and reductions (valid pixels: ``depth > 0``), except that the depth
and point maps are compared at that scale as they are, not normalised and aligned first: the
scale-blind aligned form lets the raw outputs' scale drift until the point head's exponential
activation overflows. ``xsv-train``
(:mod:`xsv_jax.training`) trains with it.

Optimizer
---------
As the reference (``src/train.py``, ``croco.utils.misc``), :func:`make_optimizer`: AdamW with
``b1 = 0.9, b2 = 0.95`` and weight decay only on weights that are neither biases nor 1-D, global-norm
gradient clipping at 1.0, and a linear warm-up to ``lr`` followed by a half-cycle cosine down
to ``min_lr``. Frozen leaves (:func:`freeze_mask`, default the reference's freeze: the whole
``aggregator/patch_embed``, ``aggregator/camera_token`` and ``aggregator/register_token``)
get exactly zero updates through ``optax.multi_transform`` and are excluded from the clipping
norm; :func:`make_train_step` also stops their gradients, so their backward pass is not
computed. The reference trains under bf16 autocast; see "Precision" below.

Gradients
---------
``forward(..., causal=True / False)`` is an ordinary differentiable program.
``forward(..., remat=True)`` rematerialises every block (``jax.checkpoint`` per layer of the
DINO, aggregator and camera-trunk scans) in the backward pass; the gradients equal the plain
ones up to float reassociation (``tests/test_train.py`` checks this).

Through the stream (``stream_scan`` / ``stream_step``, also as the student here:
``distillation_loss(..., student_cache=CacheConfig(...))``) the KV cache is part of the
differentiated program (details in :mod:`xsv_jax.kvcache.cache`, "Gradients through the cache"):

* every float cache entry carries its exact gradient to the frame that produced it;
* pruning selects with ``lax.top_k`` on scores -- the selection is a stop-gradient (no
  gradient through the scores or indices), the gathered kept tokens carry their gradient,
  dropped tokens get none from later frames;
* packed quantized storage (the default XStreamVGGT cache) holds integer codes: the past it
  holds is a constant to autodiff (``stop_gradient`` on the dequantized values), so later
  frames send exactly zero gradient to earlier frames along the quantized caches;
* ``CacheConfig(straight_through=True)`` keeps the same forward values bit for bit (same
  codes, scores, selection, dequantized values) but stores them as float with a
  straight-through estimator, ``sg(fake_quant(x)) + (x - sg(x))``: the gradient passes through
  quantization as through the identity. This is the setting for training through the bounded
  quantized cache; it needs the memory of an unquantized cache. The estimator acts inside one
  step (work buffer -> quantize -> dequantized values used for the scores and stored), and its
  output must be stored as float because a gradient can only cross the ``lax.scan`` carry to
  the next frame through float leaves -- integer codes cannot carry one.

Precision
---------
fp32 by default. ``compute_dtype=jnp.bfloat16`` (in :func:`distillation_loss` and
:func:`make_train_step`) is the mixed precision of inference (:mod:`xsv_jax.model.precision`): the
dense layers' kernels are cast to bfloat16 before both forward passes
(:func:`xsv_jax.model.precision.cast_matmul_weights`), so their GEMMs multiply in bf16 and
accumulate in float32, while the images, activations, norms, softmax, convolutions and the
camera head stay float32. The cast is differentiated: the master params, gradients and
optimizer state stay float32.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import optax

from xsv_jax import stream as stream_mod
from xsv_jax.kvcache.cache import CacheConfig
from xsv_jax.model import network as model_mod
from xsv_jax.model import precision
from xsv_jax.model.config import ModelConfig

Array = jax.Array

#: The reference's freeze (``src/train.py``): the patch embed and the aggregator's special tokens.
FROZEN_DEFAULT = ("aggregator/patch_embed", "aggregator/camera_token", "aggregator/register_token")


@dataclasses.dataclass(frozen=True)
class DistillWeights:
    """Weights and constants of :func:`distillation_loss` (defaults: StreamVGGT's ``DistillLoss``).

    Attributes:
      camera, depth, pmap: weights of the three terms in the total.
      camera_components: weights of the Huber losses on T (0:3), quaternion (3:7), FoV (7:9).
      huber_delta: the camera Huber threshold.
      alpha: weight of the ``-log conf`` regulariser of the depth and point terms.
      grad: weight of the gradient / normal term inside the depth and point terms.
      normal_scales: strides ``1, 2, .., 2^(n-1)`` of the multi-scale normal loss.
    """

    camera: float = 20.0
    depth: float = 20.0
    pmap: float = 10.0
    camera_components: tuple[float, float, float] = (1.0, 1.0, 0.5)
    huber_delta: float = 0.1
    alpha: float = 0.1
    grad: float = 1.0
    normal_scales: int = 3


# ------------------------------------------------------------------------------ loss pieces
def _safe_norm(x: Array, axis: int = -1) -> Array:
    """``|x|`` along ``axis`` with a finite (zero) gradient at x = 0."""
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _masked_mean(x: Array, mask: Array) -> Array:
    """Mean of ``x`` over the True entries of ``mask`` (same shape); 0 when none."""
    m = mask.astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def huber(pred: Array, target: Array, delta: float) -> Array:
    """Elementwise Huber loss in the reference's form: ``0.5 e^2 / delta`` for ``|e| <= delta``,
    ``|e| - 0.5 delta`` beyond."""
    err = jnp.abs(pred - target)
    return jnp.where(err <= delta, 0.5 * err * err / delta, err - 0.5 * delta)


def camera_loss(
    pred_pose: Array, target_pose: Array, *, delta: float = 0.1, weights: Sequence[float] = (1.0, 1.0, 0.5)
) -> Array:
    """Weighted Huber loss on pose-encoding components (the reference's ``CameraLoss``).

    Args:
      pred_pose, target_pose: ``[..., 9]`` pose encodings [T (3), quaternion (4), FoV (2)].

    Returns:
      ``w_T * mean(huber(T)) + w_R * mean(huber(quat)) + w_fl * mean(huber(fov))``, a scalar.
    """
    parts = [(slice(0, 3), weights[0]), (slice(3, 7), weights[1]), (slice(7, 9), weights[2])]
    return sum(w * jnp.mean(huber(pred_pose[..., s], target_pose[..., s], delta)) for s, w in parts)


def normalize_pointcloud(pts: Array, valid: Array, eps: float = 1e-3) -> Array:
    """Divide each map by its mean distance to the origin over the valid pixels.

    Args:
      pts: ``[B, H, W, C]`` (C = 1 for depth: the distance is ``|depth|``; C = 3 for points).
      valid: ``[B, H, W]`` bool.

    Returns:
      ``pts / clip(sum(|p| valid) / (count + eps), eps, 1e3)`` per batch element.
    """
    dist = _safe_norm(pts, axis=-1)
    v = valid.astype(pts.dtype)
    scale = jnp.sum(dist * v, axis=(1, 2)) / (jnp.sum(v, axis=(1, 2)) + eps)
    scale = jnp.clip(scale, eps, 1e3)
    return pts / scale[:, None, None, None]


def closed_form_scale_and_shift(pred: Array, target: Array) -> tuple[Array, Array]:
    """Least-squares ``target ~ scale * pred + shift`` over every pixel of ``[B, H, W, C]``.

    As the reference (no mask; the batch is pooled): per channel for C = 1, one scale and a
    per-channel shift for C = 3; the variance is clamped at 1e-6.

    Returns:
      ``(scale, shift)`` broadcastable to ``[B, H, W, C]``.
    """
    c = pred.shape[-1]
    p = pred.reshape(-1, c)
    t = target.reshape(-1, c)
    pm, tm = jnp.mean(p, axis=0), jnp.mean(t, axis=0)
    pc, tc = p - pm, t - tm
    if c == 1:
        scale = jnp.sum(pc * tc, axis=0) / jnp.maximum(jnp.sum(pc * pc, axis=0), 1e-6)
    elif c == 3:
        scale = jnp.sum(pc * tc) / jnp.maximum(jnp.sum(pc * pc), 1e-6)
    else:
        raise ValueError(f"only 1 or 3 channels are supported, got {c}")
    return scale, tm - scale * pm


def image_gradient_loss(pred: Array, target: Array, valid: Array) -> Array:
    """Mean L1 between the masked horizontal / vertical finite differences (reference
    ``image_gradient_loss``): ``pred, target`` ``[B, H, W, 1]``, ``valid`` ``[B, H, W]``."""
    dx_p, dx_t = pred[:, :, 1:] - pred[:, :, :-1], target[:, :, 1:] - target[:, :, :-1]
    dy_p, dy_t = pred[:, 1:] - pred[:, :-1], target[:, 1:] - target[:, :-1]
    mx = (valid[:, :, 1:] & valid[:, :, :-1])[:, :-1, :, None].astype(pred.dtype)
    my = (valid[:, 1:] & valid[:, :-1])[:, :, :-1, None].astype(pred.dtype)
    dx_p, dx_t = dx_p[:, :-1], dx_t[:, :-1]  # crop both to [B, H-1, W-1, 1]
    dy_p, dy_t = dy_p[:, :, :-1], dy_t[:, :, :-1]
    lx = jnp.mean(jnp.abs(dx_p * mx - dx_t * mx))
    ly = jnp.mean(jnp.abs(dy_p * my - dy_t * my))
    return 0.5 * (lx + ly)


def point_map_normals(points: Array, eps: float = 1e-6) -> Array:
    """Unit normals of a point map from the four neighbour cross products (zero-padded border).

    Args:
      points: ``[B, H, W, 3]``.

    Returns:
      ``[4, B, H, W, 3]``: (up x left, left x down, down x right, right x up), unit length (the
      reference's ``point_map_to_normal``). A cross product shorter than ``eps`` (a degenerate
      neighbourhood, e.g. at each corner where both neighbours are padding) gives a zero normal
      without gradient; the reference divides it by ``eps`` and keeps its rounding noise.
    """
    p = jnp.pad(points, ((0, 0), (1, 1), (1, 1), (0, 0)))
    c = p[:, 1:-1, 1:-1]
    up, left = p[:, :-2, 1:-1] - c, p[:, 1:-1, :-2] - c
    down, right = p[:, 2:, 1:-1] - c, p[:, 1:-1, 2:] - c
    n = jnp.stack([jnp.cross(up, left), jnp.cross(left, down), jnp.cross(down, right), jnp.cross(right, up)])
    length = _safe_norm(n, axis=-1)[..., None]
    ok = length >= eps
    return jnp.where(ok, n / jnp.where(ok, length, 1.0), 0.0)


def normal_loss(pred: Array, target: Array, scales: int = 3) -> Array:
    """Multi-scale ``1 - cos`` between the normals of two ``[B, H, W, 3]`` point maps, averaged
    over strides ``1, 2, .., 2^(scales-1)`` (reference ``gradient_loss_multi_scale``).

    As in the reference the border is zero-padded and every normal counts, so two identical
    maps score ``mean_s 1 / (H_s W_s)`` (the four zero corner normals), not 0."""
    total = 0.0
    for s in range(scales):
        step = 2**s
        a = point_map_normals(pred[:, ::step, ::step])
        b = point_map_normals(target[:, ::step, ::step])
        cos = jnp.sum(a * b, axis=-1) / jnp.maximum(_safe_norm(a) * _safe_norm(b), 1e-8)
        total = total + (1.0 - jnp.mean(cos))
    return total / scales


def confidence_regression_loss(
    pred: Array,
    target: Array,
    conf: Array,
    valid: Array,
    *,
    alpha: float = 0.1,
    grad_weight: float = 1.0,
    normal_scales: int = 3,
    align: bool = True,
) -> tuple[Array, dict]:
    """One frame of the reference's ``DepthOrPmapLoss`` (training mode).

    Args:
      pred: ``[B, H, W, C]`` student depth (C = 1) or points (C = 3).
      target: ``[B, H, W, C]`` teacher map (no gradient is taken through it by the callers).
      conf: ``[B, H, W]`` student confidence (``expp1``: >= 1).
      valid: ``[B, H, W]`` bool; an all-False frame counts every pixel.
      align: normalise both maps and align the prediction to the target (the distillation's
        form: the teacher's scale is its own); False compares them as they are (the ground
        truth at unit scene scale, :func:`supervised_loss`: the prediction must learn that scale,
        which keeps it from drifting).

    Returns:
      ``(loss, parts)`` with ``loss = main + grad_weight * grad + reg``, ``main =
      mean_valid(conf * |aligned - target|)``, ``reg = -alpha mean_valid(log conf)`` and parts
      ``{"main", "grad", "reg", "l1"}`` (``l1`` = mean_valid |aligned - target|, no confidence).
    """
    valid = jnp.where(jnp.any(valid), valid, jnp.ones_like(valid))
    if align:
        p = normalize_pointcloud(pred, valid)
        t = normalize_pointcloud(target, valid)
        scale, shift = closed_form_scale_and_shift(p, t)
        aligned = p * scale + shift
    else:
        aligned, t = pred, target
    sigma = jnp.maximum(conf, 1e-6)
    diff = jnp.abs(aligned - t)
    vc = jnp.broadcast_to(valid[..., None], diff.shape)
    main = _masked_mean(sigma[..., None] * diff, vc)
    if pred.shape[-1] == 1:
        grad = image_gradient_loss(aligned, t, valid)
    else:
        grad = normal_loss(aligned, t, normal_scales)
    reg = -alpha * _masked_mean(jnp.log(sigma), valid)
    parts = {"main": main, "grad": grad, "reg": reg, "l1": _masked_mean(diff, vc)}
    return main + grad_weight * grad + reg, parts


def _per_frame_loss(pred, target, conf, valid, w: DistillWeights, align: bool = True):
    """Mean over frames of :func:`confidence_regression_loss`; inputs ``[B, S, ...]``."""
    fn = functools.partial(
        confidence_regression_loss, alpha=w.alpha, grad_weight=w.grad, normal_scales=w.normal_scales, align=align
    )
    loss, parts = jax.vmap(fn, in_axes=1)(pred, target, conf, valid)
    return jnp.mean(loss), {k: jnp.mean(v) for k, v in parts.items()}


def _run_model(
    params, images, config: ModelConfig, *, causal: bool, remat: bool, cache: Optional[CacheConfig], compute_dtype
) -> dict:
    """Model outputs (float32) of ``images [B, S, H, W, 3]``: the batch forward, or the stream."""
    if compute_dtype is not None:
        params = precision.cast_matmul_weights(params, jnp.dtype(compute_dtype).name)
    if cache is None:
        out = model_mod.forward_batched(
            params, images, None, config=config, causal=causal, return_intermediates=False, remat=remat
        )
    else:
        if remat:
            raise ValueError("remat applies to the batch forward; the stream has no remat option")
        # no retry of non-finite frames (under grad it costs one more forward pass of each
        # chunk): a non-finite frame gives a non-finite loss either way
        out, _ = stream_mod.scan_frames(params, images, None, config, cache, skip_nonfinite=False)
        out = {k: v for k, v in out.items() if k != "cache_len"}
    return {k: v.astype(jnp.float32) for k, v in out.items()}


# ----------------------------------------------------------------------------- distillation
def distillation_loss(
    student_params: dict,
    teacher_params: dict,
    batch: dict,
    *,
    config: ModelConfig,
    teacher_config: Optional[ModelConfig] = None,
    weights: DistillWeights = DistillWeights(),
    remat: bool = False,
    student_cache: Optional[CacheConfig] = None,
    compute_dtype=None,
) -> tuple[Array, dict]:
    """StreamVGGT's distillation loss (see the module docstring for the terms).

    Pure and traceable: differentiate it w.r.t. ``student_params`` (the teacher's outputs are
    behind ``stop_gradient``) and ``jit`` it yourself, or use :func:`make_train_step`.

    Args:
      student_params: the student's params (``config``).
      teacher_params: the teacher's params (``teacher_config``, default ``config``).
      batch: ``{"images": [B, S, H, W, 3]}`` float RGB in [0, 1], optionally ``"valid_mask"``
        ``[B, S, H, W]`` bool (default: every pixel valid).
      weights: :class:`DistillWeights` (hashable: fine as a static argument).
      remat: rematerialise the student's blocks in the backward pass.
      student_cache: None for the student's batch forward ``forward(causal=True)``; a
        :class:`CacheConfig` to run the student through ``stream_scan`` with that cache
        (gradients through the KV cache; ``straight_through=True`` for a quantized one).
      compute_dtype: ``jnp.bfloat16`` runs both forwards with the dense kernels in bf16
        (see "Precision" in the module docstring); None / float32 is fp32.

    Returns:
      ``(loss, aux)``: the scalar total and a dict of scalars ``total``, ``camera``,
      ``depth``, ``pmap`` (weighted, as the reference logs them), ``camera_unweighted``,
      ``depth_l1`` / ``pmap_l1`` (confidence-free aligned L1), ``depth_main``, ``depth_grad``,
      ``depth_reg``, ``pmap_main``, ``pmap_grad``, ``pmap_reg``, ``depth_conf_mean``,
      ``pmap_conf_mean``.
    """
    teacher_config = teacher_config or config
    images = jnp.asarray(batch["images"])
    if images.ndim != 5 or images.shape[-1] != 3:
        raise ValueError(f"batch['images'] must be [B, S, H, W, 3], got {images.shape}")
    teacher = _run_model(
        teacher_params, images, teacher_config, causal=False, remat=False, cache=None, compute_dtype=compute_dtype
    )
    teacher = jax.tree.map(jax.lax.stop_gradient, teacher)
    student = _run_model(
        student_params, images, config, causal=True, remat=remat, cache=student_cache, compute_dtype=compute_dtype
    )
    b, s, h, w, _ = images.shape
    valid = batch.get("valid_mask")
    valid = jnp.ones((b, s, h, w), bool) if valid is None else jnp.asarray(valid, bool)
    return loss_terms(student, teacher, valid, weights)


def loss_terms(
    pred: dict, target: dict, valid: Array, weights: DistillWeights = DistillWeights(), *, align: bool = True
) -> tuple[Array, dict]:
    """The reference's three terms of model outputs ``pred`` against ``target`` (a teacher's
    outputs or the ground truth of :func:`ground_truth_targets`).

    Args:
      pred: model outputs: ``pose_enc`` ``[B, S, 9]``, ``depth`` ``[B, S, H, W, 1]``,
        ``depth_conf`` ``[B, S, H, W]``, ``world_points`` ``[B, S, H, W, 3]``,
        ``world_points_conf`` ``[B, S, H, W]`` (a term whose keys are missing is left out).
      target: ``pose_enc``, ``depth`` and ``world_points`` of the same shapes (no confidences).
      valid: ``[B, S, H, W]`` bool.
      weights: :class:`DistillWeights`.
      align: the depth and point maps normalised and aligned to the target before they are
        compared (a teacher's outputs), or compared as they are (False: the ground truth at unit
        scene scale); see :func:`confidence_regression_loss`.

    Returns:
      ``(loss, aux)`` as :func:`distillation_loss` returns them.
    """
    aux = {}
    total = jnp.zeros((), jnp.float32)
    if "pose_enc" in pred and "pose_enc" in target:
        cam = camera_loss(
            pred["pose_enc"], target["pose_enc"], delta=weights.huber_delta, weights=weights.camera_components
        )
        aux["camera_unweighted"] = cam
        aux["camera"] = weights.camera * cam
        total = total + aux["camera"]
    for name, key, conf_key, weight in (
        ("depth", "depth", "depth_conf", weights.depth),
        ("pmap", "world_points", "world_points_conf", weights.pmap),
    ):
        if key not in pred or key not in target:
            continue
        loss, parts = _per_frame_loss(pred[key], target[key], pred[conf_key], valid, weights, align)
        aux[name] = weight * loss
        aux.update({f"{name}_{k}": v for k, v in parts.items()})
        aux[f"{name}_conf_mean"] = jnp.mean(pred[conf_key])
        total = total + aux[name]
    aux["total"] = total
    return total, aux


# ----------------------------------------------------------------------------- ground truth
def normalize_ground_truth(
    points: Array, extrinsic: Array, valid: Array, eps: float = 1e-3
) -> tuple[Array, Array, Array]:
    """Bring a ground-truth sequence to unit scene scale, as VGGT's training normalises it.

    The world frame is the first camera's (``extrinsic[:, 0] = [I | 0]``, as the procedural
    scenes give it); the scale of each sequence is the mean distance of its valid world points to
    that camera's centre.

    Args:
      points: ``[B, S, H, W, 3]`` world points.
      extrinsic: ``[B, S, 3, 4]`` camera-from-world ``[R | t]``.
      valid: ``[B, S, H, W]`` bool.

    Returns:
      ``(points / scale, extrinsic with t / scale, scale)``; ``scale`` is ``[B]``, clipped to
      ``[eps, 1e3]`` (depth scales the same way: divide it by ``scale[:, None, None, None]``).
    """
    dist = _safe_norm(points, axis=-1)
    v = valid.astype(points.dtype)
    scale = jnp.clip(jnp.sum(dist * v, axis=(1, 2, 3)) / (jnp.sum(v, axis=(1, 2, 3)) + eps), eps, 1e3)
    extrinsic = jnp.concatenate([extrinsic[..., :3], extrinsic[..., 3:] / scale[:, None, None, None]], axis=-1)
    return points / scale[:, None, None, None, None], extrinsic, scale


def ground_truth_targets(batch: dict) -> tuple[dict, Array]:
    """The targets of :func:`loss_terms` from a ground-truth batch (the keys of
    :func:`xsv_jax.scene.procedural_scene` with a leading batch axis).

    Args:
      batch: ``images`` ``[B, S, H, W, 3]``, ``depth`` ``[B, S, H, W]`` (> 0 where valid),
        ``points`` ``[B, S, H, W, 3]`` world points, ``extrinsic`` ``[B, S, 3, 4]``
        camera-from-world (frame 0 the world frame), ``intrinsic`` ``[B, S, 3, 3]``; optionally
        ``valid_mask`` ``[B, S, H, W]`` bool (default ``depth > 0``).

    Returns:
      ``(target, valid)``: ``target`` holds ``pose_enc`` ``[B, S, 9]`` (the pose encoding of the
      normalised cameras), ``depth`` ``[B, S, H, W, 1]`` and ``world_points`` ``[B, S, H, W, 3]``,
      all at unit scene scale (:func:`normalize_ground_truth`); ``valid`` ``[B, S, H, W]``.
    """
    from xsv_jax.geometry import extri_intri_to_pose_encoding

    images = jnp.asarray(batch["images"])
    h, w = images.shape[2:4]
    depth = jnp.asarray(batch["depth"], jnp.float32)
    valid = batch.get("valid_mask")
    valid = depth > 0 if valid is None else jnp.asarray(valid, bool)
    points, extrinsic, scale = normalize_ground_truth(
        jnp.asarray(batch["points"], jnp.float32), jnp.asarray(batch["extrinsic"], jnp.float32), valid
    )
    pose_enc = extri_intri_to_pose_encoding(extrinsic, jnp.asarray(batch["intrinsic"], jnp.float32), (h, w))
    target = {
        "pose_enc": pose_enc,
        "depth": (depth / scale[:, None, None, None])[..., None],
        "world_points": points,
    }
    return target, valid


def supervised_loss(
    params: dict,
    batch: dict,
    *,
    config: ModelConfig,
    weights: DistillWeights = DistillWeights(),
    remat: bool = False,
    compute_dtype=None,
) -> tuple[Array, dict]:
    """The reference's loss terms against the ground truth (no teacher).

    The model runs frame-causally (``forward(causal=True)``, the stream's batch form); the
    targets are :func:`ground_truth_targets` (cameras, depth and points at unit scene scale); the
    terms and reductions are those of :func:`distillation_loss` (:func:`loss_terms`), with the
    ground truth in the teacher's place and the valid mask ``depth > 0`` unless the batch gives one,
    but the depth and point maps compared as they are (``align=False``, as VGGT's training loss
    compares them): the ground truth is at unit scene scale, and the prediction learns that scale
    (the aligned form of the distillation is blind to it, so the scale of the raw outputs drifts
    under AdamW until the point head's exponential activation overflows).

    Args:
      params: the model's params (``config``).
      batch: as :func:`ground_truth_targets` takes it.
      weights, remat, compute_dtype: as in :func:`distillation_loss`.

    Returns:
      ``(loss, aux)`` with the keys of :func:`distillation_loss`.
    """
    images = jnp.asarray(batch["images"])
    if images.ndim != 5 or images.shape[-1] != 3:
        raise ValueError(f"batch['images'] must be [B, S, H, W, 3], got {images.shape}")
    target, valid = ground_truth_targets(batch)
    target = jax.tree.map(jax.lax.stop_gradient, target)
    pred = _run_model(params, images, config, causal=True, remat=remat, cache=None, compute_dtype=compute_dtype)
    return loss_terms(pred, target, valid, weights, align=False)


# -------------------------------------------------------------------------------- optimizer
def _path_str(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return "/".join(parts)


def _matches(path: str, prefixes: Sequence[str]) -> bool:
    return any(path == p or path.startswith(p.rstrip("/") + "/") for p in prefixes)


def freeze_mask(params: Any, frozen: Sequence[str] = FROZEN_DEFAULT) -> Any:
    """A pytree of bools like ``params``: True where the leaf is frozen.

    Args:
      params: the params (arrays or ``jax.ShapeDtypeStruct`` leaves).
      frozen: ``/``-separated subtree paths (e.g. ``"aggregator/patch_embed"``); a leaf is
        frozen when its path equals one of them or lies below it. The default is the
        reference's freeze (:data:`FROZEN_DEFAULT`).
    """
    frozen = tuple(frozen)
    return jax.tree_util.tree_map_with_path(lambda p, _: _matches(_path_str(p), frozen), params)


def decay_mask(params: Any) -> Any:
    """True where AdamW applies weight decay: the reference decays every parameter that is
    neither named ``bias`` nor 1-D."""

    def rule(path, x):
        p = _path_str(path)
        if p.split("/")[-1] == "bias":
            return False
        ndim = len(x.shape)
        return ndim > 1

    return jax.tree_util.tree_map_with_path(rule, params)


def make_schedule(lr: float, warmup_steps: int, total_steps: int, min_lr: float = 0.0):
    """Linear warm-up from 0 to ``lr`` over ``warmup_steps``, then a half-cycle cosine to
    ``min_lr`` at ``total_steps`` (the reference's ``adjust_learning_rate``, per step)."""
    total_steps = max(int(total_steps), int(warmup_steps) + 1)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=lr, warmup_steps=int(warmup_steps), decay_steps=total_steps, end_value=min_lr
    )


def make_optimizer(
    lr: float = 1e-4,
    warmup_steps: int = 0,
    total_steps: int = 10_000,
    weight_decay: float = 0.05,
    *,
    min_lr: float = 0.0,
    b1: float = 0.9,
    b2: float = 0.95,
    clip_norm: Optional[float] = 1.0,
    frozen: Optional[Sequence[str]] = FROZEN_DEFAULT,
) -> optax.GradientTransformation:
    """StreamVGGT's optimizer: clip -> AdamW on the trainable leaves, zero updates on the frozen.

    Args:
      lr: peak learning rate (the reference fine-tunes at 1e-5 down to ``min_lr`` 1e-7).
      warmup_steps, total_steps: the schedule (:func:`make_schedule`).
      weight_decay: AdamW decay (reference 0.05) on :func:`decay_mask` leaves only.
      b1, b2: Adam betas (reference 0.9, 0.95).
      clip_norm: global gradient-norm clip over the trainable leaves (reference 1.0); None: off.
      frozen: subtree paths that get zero updates (:func:`freeze_mask`); None or () freezes
        nothing.

    Returns:
      An ``optax.GradientTransformation`` for the full params tree.
    """
    schedule = make_schedule(lr, warmup_steps, total_steps, min_lr)
    chain = []
    if clip_norm is not None:
        chain.append(optax.clip_by_global_norm(clip_norm))
    chain.append(optax.adamw(schedule, b1=b1, b2=b2, weight_decay=weight_decay, mask=decay_mask))
    train_tx = optax.chain(*chain)
    frozen = tuple(frozen or ())
    if not frozen:
        return train_tx

    def labels(params):
        return jax.tree.map(lambda f: "frozen" if f else "train", freeze_mask(params, frozen))

    return optax.multi_transform({"train": train_tx, "frozen": optax.set_to_zero()}, labels)


# ------------------------------------------------------------------------------- train step
def make_train_step(
    config: ModelConfig,
    optimizer: optax.GradientTransformation,
    *,
    teacher_config: Optional[ModelConfig] = None,
    weights: DistillWeights = DistillWeights(),
    frozen: Optional[Sequence[str]] = FROZEN_DEFAULT,
    remat: bool = False,
    student_cache: Optional[CacheConfig] = None,
    compute_dtype=None,
    donate: bool = False,
) -> Callable:
    """A jit-compiled distillation step.

    ``train_step(params, opt_state, batch, teacher_params) -> (params, opt_state, metrics)``
    with ``batch = {"images": [B, S, H, W, 3]}`` (optionally ``"valid_mask"``); it is traced
    and compiled once per batch shape. ``metrics``
    holds the ``aux`` scalars of :func:`distillation_loss` plus ``loss``, ``grad_norm``
    (global norm of the trainable gradients, before clipping) and ``step``.

    Args:
      config, teacher_config, weights, remat, student_cache, compute_dtype: as in
        :func:`distillation_loss`.
      optimizer: e.g. :func:`make_optimizer` (its own freeze zeroes the frozen updates).
      frozen: subtree paths whose gradients are stopped before the backward pass (saves
        their backward computation; pass the same as to the optimizer).
      donate: donate ``params`` and ``opt_state`` buffers to the step (saves memory; the
        arrays passed in are invalid afterwards).
    """

    def loss_fn(p, batch, teacher_params):
        return distillation_loss(
            p,
            teacher_params,
            batch,
            config=config,
            teacher_config=teacher_config,
            weights=weights,
            remat=remat,
            student_cache=student_cache,
            compute_dtype=compute_dtype,
        )

    return _make_step(loss_fn, optimizer, frozen, donate)


def make_supervised_train_step(
    config: ModelConfig,
    optimizer: optax.GradientTransformation,
    *,
    weights: DistillWeights = DistillWeights(),
    frozen: Optional[Sequence[str]] = (),
    remat: bool = False,
    compute_dtype=None,
    donate: bool = False,
) -> Callable:
    """A jit-compiled step on the ground truth (:func:`supervised_loss`).

    ``train_step(params, opt_state, batch) -> (params, opt_state, metrics)`` with ``batch`` as
    :func:`ground_truth_targets` takes it (``images`` ``[B, S, H, W, 3]``, ``depth``,
    ``points``, ``extrinsic``, ``intrinsic``); compiled once per batch shape. ``metrics`` as in
    :func:`make_train_step`. ``frozen`` defaults to nothing (training from scratch; pass
    :data:`FROZEN_DEFAULT` to fine-tune as the reference does), the other arguments as there.
    """

    def loss_fn(p, batch):
        return supervised_loss(p, batch, config=config, weights=weights, remat=remat, compute_dtype=compute_dtype)

    return _make_step(loss_fn, optimizer, frozen, donate)


def _make_step(loss_fn: Callable, optimizer, frozen, donate: bool) -> Callable:
    """``jit(step)``: ``step(params, opt_state, *args)`` differentiates ``loss_fn(params, *args)``
    with the ``frozen`` leaves' gradients stopped and applies ``optimizer``."""
    frozen = tuple(frozen or ())

    def step(params, opt_state, *args):
        mask = freeze_mask(params, frozen)

        def masked_loss(p):
            p = jax.tree.map(lambda x, f: jax.lax.stop_gradient(x) if f else x, p, mask)
            return loss_fn(p, *args)

        (loss, aux), grads = jax.value_and_grad(masked_loss, has_aux=True)(params)
        trainable = [g for g, f in zip(jax.tree.leaves(grads), jax.tree.leaves(mask)) if not f]
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        metrics = dict(aux, loss=loss, grad_norm=optax.tree.norm(trainable), step=_step_count(opt_state))
        return params, opt_state, metrics

    return jax.jit(step, donate_argnums=(0, 1) if donate else ())


def _step_count(opt_state) -> Array:
    """The optimizer's step counter (the first ``count`` leaf of the state), or -1."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(opt_state)[0]:
        if _path_str(path).split("/")[-1] == "count":
            return jnp.asarray(leaf, jnp.int32)
    return jnp.asarray(-1, jnp.int32)


__all__ = [
    "DistillWeights",
    "FROZEN_DEFAULT",
    "camera_loss",
    "closed_form_scale_and_shift",
    "confidence_regression_loss",
    "decay_mask",
    "distillation_loss",
    "freeze_mask",
    "ground_truth_targets",
    "huber",
    "image_gradient_loss",
    "loss_terms",
    "make_optimizer",
    "make_schedule",
    "make_supervised_train_step",
    "make_train_step",
    "normal_loss",
    "normalize_ground_truth",
    "normalize_pointcloud",
    "point_map_normals",
    "supervised_loss",
]
