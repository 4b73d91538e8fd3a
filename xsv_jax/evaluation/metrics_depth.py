"""Depth metrics with the video-depth benchmarks' alignments (NumPy, float64).

The semantics are those of StreamVGGT's ``depth_evaluation`` (``src/eval/video_depth/tools.py``):

* A ``[S, H, W]`` sequence is evaluated as one set of pixels (the reference flattens it to
  ``[S * H, W]``), so one scale (and shift) is fitted per sequence.
* Valid pixels: ``gt > 0`` and, when ``max_depth`` is given, ``gt < max_depth``.
* ``pre_clip_*`` clamp the valid predictions before the alignment, ``post_clip_*`` after it;
  ``mask`` then further restricts the pixels the metrics see (it does not change the fit).
* With ``d`` the aligned prediction and ``g`` the ground truth over the N evaluated pixels::

      abs_rel  = mean(|d - g| / g)          sq_rel = mean((d - g)^2 / g)
      rmse     = sqrt(mean((d - g)^2))      log_rmse = sqrt(mean((log max(d, 1e-5) - log g)^2))
      delta_x  = mean(max(d / g, g / d) < x)   for x in 1.25, 1.25^2, 1.25^3
                                            (with d clamped at 1e-5, as for log_rmse)

  and every metric is 0 when no pixel is valid.

Alignments (``align``):

* ``"median"``: ``d = p * median(g) / median(p)`` (lower median of an even count, as
  ``torch.median``). The single-frame (monodepth) benchmarks call this per frame.
* ``"scale"``: one scale by iteratively re-weighted least squares on the L1 residual
  (Weiszfeld): ``s0 = mean(g) / mean(p)``, then 10 times ``w = 1 / (|s p - g| + 1e-8)``,
  ``s = sum(w p g) / sum(w p^2)``; ``s = max(s, 1e-3)``; ``d = s p`` (the reference's
  ``--align scale``, which its video-depth script runs).
* ``"scale_shift"``: ``(s, t)`` minimising ``sum |s p + t - g|`` by Adam (lr ``1e-4``, betas
  (0.9, 0.999), eps 1e-8, at most 1000 steps, stopping once the loss changes by less than
  1e-6), started at ``s = median(g) / median(p)``, ``t = 0``; ``d = s p + t`` (the reference's
  ``--align scale&shift``).
* ``"lstsq"``: ``(s, t) = argmin sum (s p + t - g)^2``; ``d = s p + t``.
* ``"metric"``: ``d = p``.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

__all__ = ["ALIGNMENTS", "DEPTH_METRIC_KEYS", "align_depth", "depth_metrics", "torch_median", "weighted_mean_metrics"]

ALIGNMENTS = ("median", "scale", "scale_shift", "lstsq", "metric")
DEPTH_METRIC_KEYS = ("abs_rel", "sq_rel", "rmse", "log_rmse", "delta_1.25", "delta_1.25^2", "delta_1.25^3")

_LOG_FLOOR = 1e-5


def torch_median(x: np.ndarray) -> float:
    """Lower median of a flat array: ``sort(x)[(n - 1) // 2]`` (``torch.median``'s rule)."""
    x = np.asarray(x).reshape(-1)
    return float(np.partition(x, (x.size - 1) // 2)[(x.size - 1) // 2])


def _scale_irls(p: np.ndarray, g: np.ndarray, iters: int = 10) -> float:
    """L1 scale by Weiszfeld re-weighting: ``s <- sum(w p g) / sum(w p^2)``, ``w = 1/(|s p - g| + 1e-8)``."""
    s = np.mean(g) / np.mean(p)
    for _ in range(iters):
        w = 1.0 / (np.abs(s * p - g) + 1e-8)
        s = np.sum(w * p * g) / np.sum(w * p * p)
    return float(max(s, 1e-3))


def _scale_shift_adam(
    p: np.ndarray, g: np.ndarray, s: float, lr: float = 1e-4, max_iters: int = 1000, tol: float = 1e-6
) -> tuple[float, float]:
    """``(s, t)`` descending ``L = sum |s p + t - g|`` with Adam, as ``torch.optim.Adam`` steps.

    ``dL/ds = sum(sign(r) p)``, ``dL/dt = sum(sign(r))`` with ``r = s p + t - g`` (sign(0) = 0).
    Stops before the step at which ``|L_prev - L| < tol``.
    """
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    theta = np.array([s, 0.0])
    m = np.zeros(2)
    v = np.zeros(2)
    prev = None
    for step in range(1, max_iters + 1):
        r = theta[0] * p + theta[1] - g
        loss = np.sum(np.abs(r))
        sign = np.sign(r)
        grad = np.array([np.sum(sign * p), np.sum(sign)])
        m = beta1 * m + (1 - beta1) * grad
        v = beta2 * v + (1 - beta2) * grad * grad
        denom = np.sqrt(v) / np.sqrt(1 - beta2**step) + eps
        theta = theta - (lr / (1 - beta1**step)) * m / denom
        # the reference checks convergence after the step, on the loss computed before it
        if prev is not None and abs(prev - loss) < tol:
            break
        prev = loss
    return float(theta[0]), float(theta[1])


def align_depth(p: np.ndarray, g: np.ndarray, align: str, *, lr: float = 1e-4, max_iters: int = 1000) -> np.ndarray:
    """Align valid predictions ``p`` [N] to ground truth ``g`` [N] (see the module docstring).

    Returns:
        [N] float64 aligned predictions.
    """
    if align == "metric":
        return p
    if align == "median":
        return p * (torch_median(g) / torch_median(p))
    if align == "scale":
        return _scale_irls(p, g) * p
    if align == "scale_shift":
        s, t = _scale_shift_adam(p, g, torch_median(g) / torch_median(p), lr=lr, max_iters=max_iters)
        return s * p + t
    if align == "lstsq":
        a = np.stack([p, np.ones_like(p)], axis=1)
        (s, t), *_ = np.linalg.lstsq(a, g, rcond=None)
        return s * p + t
    raise ValueError(f"align must be one of {ALIGNMENTS}, got {align!r}")


def _clip(x: np.ndarray, lo: Optional[float], hi: Optional[float]) -> np.ndarray:
    """``clamp(x, lo, hi)`` where either bound may be None."""
    if lo is not None:
        x = np.maximum(x, lo)
    if hi is not None:
        x = np.minimum(x, hi)
    return x


def depth_metrics(
    pred,
    gt,
    *,
    align: str,
    max_depth: Optional[float] = None,
    mask=None,
    pre_clip_min: Optional[float] = None,
    pre_clip_max: Optional[float] = None,
    post_clip_min: Optional[float] = None,
    post_clip_max: Optional[float] = None,
    lr: float = 1e-4,
    max_iters: int = 1000,
) -> dict:
    """Depth errors of ``pred`` against ``gt`` after an alignment (formulas in the module docstring).

    Args:
        pred: [H, W] or [S, H, W] predicted depth.
        gt: same shape, ground-truth depth (<= 0 = invalid).
        align: one of ``ALIGNMENTS``.
        max_depth: ground truth at or beyond it is invalid (None: no upper bound).
        mask: optional boolean array of ``gt``'s shape; pixels outside it are not evaluated.
        pre_clip_min, pre_clip_max: clamp the prediction before the alignment.
        post_clip_min, post_clip_max: clamp the aligned prediction.
        lr, max_iters: Adam settings of ``"scale_shift"``.

    Returns:
        dict with the ``DEPTH_METRIC_KEYS`` (floats) and ``valid_pixels`` (int).
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim not in (2, 3):
        raise ValueError(f"pred and gt must share a [H, W] or [S, H, W] shape, got {pred.shape} and {gt.shape}")
    if align not in ALIGNMENTS:
        raise ValueError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    valid = gt > 0
    if max_depth is not None:
        valid &= gt < max_depth
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != gt.shape:
            raise ValueError(f"mask must have gt's shape {gt.shape}, got {mask.shape}")
    p, g = pred[valid], gt[valid]
    keep = mask[valid] if mask is not None else np.ones(g.shape, dtype=bool)
    if not keep.any():
        return {**{k: 0.0 for k in DEPTH_METRIC_KEYS}, "valid_pixels": 0}
    d = align_depth(_clip(p, pre_clip_min, pre_clip_max), g, align, lr=lr, max_iters=max_iters)
    d = _clip(d, post_clip_min, post_clip_max)[keep]
    g = g[keep]
    err = d - g
    d_log = np.maximum(d, _LOG_FLOOR)
    ratio = np.maximum(d_log / g, g / d_log)
    return {
        "abs_rel": float(np.mean(np.abs(err) / g)),
        "sq_rel": float(np.mean(err**2 / g)),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "log_rmse": float(np.sqrt(np.mean((np.log(d_log) - np.log(g)) ** 2))),
        "delta_1.25": float(np.mean(ratio < 1.25)),
        "delta_1.25^2": float(np.mean(ratio < 1.25**2)),
        "delta_1.25^3": float(np.mean(ratio < 1.25**3)),
        "valid_pixels": int(g.size),
    }


def weighted_mean_metrics(per_item: list[dict], weight_key: str = "valid_pixels") -> dict:
    """Mean of each metric over sequences (or frames), weighted by ``weight_key`` as the reference does.

    ``mean_k = sum_i w_i m_ik / sum_i w_i``; the weight key itself is left out.
    """
    if not per_item:
        raise ValueError("no results to average")
    weights = np.array([m[weight_key] for m in per_item], dtype=np.float64)
    if not np.isfinite(weights).all() or weights.sum() <= 0:
        raise ValueError(
            f"no item has a positive {weight_key} (the ground truth is NaN, zero or beyond "
            f"max_depth everywhere): nothing to average"
        )
    keys = [k for k in per_item[0] if k != weight_key]
    return {k: float(np.average([m[k] for m in per_item], weights=weights)) for k in keys}
