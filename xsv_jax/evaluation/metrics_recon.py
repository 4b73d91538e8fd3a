"""Point-cloud reconstruction metrics: accuracy, completion, normal consistency (NumPy + SciPy).

As StreamVGGT's ``src/eval/mv_recon`` (``utils.py`` for the metrics, ``launch.py`` for the
alignment), with ``P`` the predicted points [N, 3], ``G`` the ground-truth points [M, 3], and
``nn_X(y)`` the index of the nearest neighbour of ``y`` in ``X`` (SciPy ``cKDTree``):

* ``acc`` / ``acc_med``: mean / median over ``p in P`` of ``||p - G[nn_G(p)]||``;
* ``comp`` / ``comp_med``: mean / median over ``g in G`` of ``||g - P[nn_P(g)]||``;
* ``nc1`` / ``nc1_med``: mean / median over ``p`` of ``|n_P(p) . n_G(nn_G(p))|``;
* ``nc2`` / ``nc2_med``: mean / median over ``g`` of ``|n_G(g) . n_P(nn_P(g))|``;
* ``nc = (nc1 + nc2) / 2``, ``nc_med = (nc1_med + nc2_med) / 2``.

Normals, where not given, are estimated as Open3D's ``estimate_normals`` does by default: the
eigenvector of the smallest eigenvalue of the covariance of each point's 30 nearest neighbours
(itself included); their sign is arbitrary, which the ``|.|`` above ignores.

Before the metrics the reference aligns the prediction to the ground truth: optionally by a
Sim(3) Umeyama fit on corresponding points (its ``--use_proj`` path), then always by
point-to-point ICP (:func:`icp_point_to_point`, threshold 0.1).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from xsv_jax.evaluation.metrics_pose import umeyama

__all__ = ["RECON_METRIC_KEYS", "align_reconstruction", "estimate_normals", "icp_point_to_point", "recon_metrics"]

RECON_METRIC_KEYS = ("acc", "acc_med", "comp", "comp_med", "nc1", "nc1_med", "nc2", "nc2_med", "nc", "nc_med")
_NORMAL_CHUNK = 65536


def _points(name: str, x) -> np.ndarray:
    """``x`` as float64 [N, 3] with N >= 1 and finite values."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty [N, 3] array, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} holds non-finite values")
    return x


def estimate_normals(points, knn: int = 30) -> np.ndarray:
    """Unit normals [N, 3] by PCA of each point's ``knn`` nearest neighbours (itself included).

    ``n_i`` = eigenvector of the smallest eigenvalue of ``cov({x_j : j in kNN(i)})``.
    """
    points = _points("points", points)
    k = min(knn, points.shape[0])
    _, idx = cKDTree(points).query(points, k=k, workers=-1)
    idx = idx.reshape(points.shape[0], k)
    normals = np.empty_like(points)
    for start in range(0, points.shape[0], _NORMAL_CHUNK):
        nbrs = points[idx[start : start + _NORMAL_CHUNK]]  # [C, k, 3]
        centred = nbrs - nbrs.mean(axis=1, keepdims=True)
        cov = np.einsum("cki,ckj->cij", centred, centred) / k
        _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
        normals[start : start + _NORMAL_CHUNK] = vecs[:, :, 0]
    return normals


def _rigid_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """[4, 4] rigid transform (no scale) minimising ``sum ||R src_i + t - dst_i||^2``."""
    _, rot, trans = umeyama(src, dst, with_scale=False)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, trans
    return out


def _transform(points: np.ndarray, mat: np.ndarray) -> np.ndarray:
    """``R x + t`` for points [N, 3] and a [4, 4] transform."""
    return points @ mat[:3, :3].T + mat[:3, 3]


def icp_point_to_point(
    source,
    target,
    threshold: float,
    init: Optional[np.ndarray] = None,
    max_iteration: int = 30,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
) -> np.ndarray:
    """Point-to-point ICP of ``source`` [N, 3] onto ``target`` [M, 3], as Open3D's ``registration_icp``.

    Each iteration pairs every source point with its nearest target point when their distance
    is below ``threshold``, fits the rigid transform of those pairs (Kabsch) and composes it
    on the left. It stops after ``max_iteration`` fits or when both the fitness (pairs / N)
    and the inlier RMSE change by less than their relative thresholds.

    Returns:
        [4, 4] transform taking ``source`` onto ``target``.
    """
    source = _points("source", source)
    tree = cKDTree(_points("target", target))
    target = tree.data
    mat = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)

    def correspond(points):
        dist, idx = tree.query(points, k=1, distance_upper_bound=threshold, workers=-1)
        inlier = np.isfinite(dist)
        fitness = inlier.sum() / points.shape[0]
        rmse = np.sqrt(np.mean(dist[inlier] ** 2)) if inlier.any() else 0.0
        return inlier, idx, fitness, rmse

    moved = _transform(source, mat)
    inlier, idx, fitness, rmse = correspond(moved)
    for _ in range(max_iteration):
        if inlier.sum() < 3:
            break
        update = _rigid_fit(moved[inlier], target[idx[inlier]])
        mat = update @ mat
        moved = _transform(source, mat)
        prev_fitness, prev_rmse = fitness, rmse
        inlier, idx, fitness, rmse = correspond(moved)
        if abs(prev_fitness - fitness) < relative_fitness and abs(prev_rmse - rmse) < relative_rmse:
            break
    return mat


def align_reconstruction(pred_points, gt_points, *, threshold: float = 0.1, umeyama_first: bool = False) -> np.ndarray:
    """The reference's pre-alignment of a predicted cloud [N, 3] to the ground truth [N, 3].

    ``umeyama_first``: first apply the Sim(3) Umeyama fit of the pairs ``(pred_i, gt_i)``.
    Then point-to-point ICP with ``threshold`` (from the identity).

    Returns:
        [N, 3] aligned predicted points.
    """
    pred = _points("pred_points", pred_points)
    gt = _points("gt_points", gt_points)
    if umeyama_first:
        if pred.shape != gt.shape:
            raise ValueError("the Umeyama pre-alignment needs corresponding points of one shape")
        s, rot, trans = umeyama(pred, gt)
        pred = s * pred @ rot.T + trans
    return _transform(pred, icp_point_to_point(pred, gt, threshold))


def recon_metrics(pred_points, gt_points, pred_normals=None, gt_normals=None) -> dict:
    """Accuracy, completion and normal consistency of a reconstruction (module docstring).

    Args:
        pred_points: [N, 3] predicted (already aligned) points.
        gt_points: [M, 3] ground-truth points.
        pred_normals, gt_normals: optional [N, 3] / [M, 3] unit normals; each one not given is
            estimated with :func:`estimate_normals`.

    Returns:
        dict with the ``RECON_METRIC_KEYS`` (floats).
    """
    pred = _points("pred_points", pred_points)
    gt = _points("gt_points", gt_points)
    n_pred = estimate_normals(pred) if pred_normals is None else np.asarray(pred_normals, dtype=np.float64)
    n_gt = estimate_normals(gt) if gt_normals is None else np.asarray(gt_normals, dtype=np.float64)
    if n_pred.shape != pred.shape or n_gt.shape != gt.shape:
        raise ValueError("normals must have the shape of their points")
    dist_acc, idx_acc = cKDTree(gt).query(pred, workers=-1)
    dist_comp, idx_comp = cKDTree(pred).query(gt, workers=-1)
    dot1 = np.abs(np.sum(n_gt[idx_acc] * n_pred, axis=-1))
    dot2 = np.abs(np.sum(n_gt * n_pred[idx_comp], axis=-1))
    out = {
        "acc": np.mean(dist_acc),
        "acc_med": np.median(dist_acc),
        "comp": np.mean(dist_comp),
        "comp_med": np.median(dist_comp),
        "nc1": np.mean(dot1),
        "nc1_med": np.median(dot1),
        "nc2": np.mean(dot2),
        "nc2_med": np.median(dot2),
    }
    out["nc"] = (out["nc1"] + out["nc2"]) / 2
    out["nc_med"] = (out["nc1_med"] + out["nc2_med"]) / 2
    return {k: float(out[k]) for k in RECON_METRIC_KEYS}
