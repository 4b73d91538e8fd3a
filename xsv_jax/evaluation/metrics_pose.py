"""Camera-trajectory metrics: ATE and RPE after a Sim(3) Umeyama alignment (NumPy, float64).

These are ``evo``'s APE and RPE as the pose tables use them (``align=True,
correct_scale=True``, RPE with ``delta = 1`` frame, ``rmse`` statistic):

1. Umeyama: the similarity ``(s, R, t)`` minimising ``sum_i ||s R x_i + t - y_i||^2`` over the
   predicted camera centres ``x_i`` and ground-truth centres ``y_i``. With
   ``Sigma = (1/N) sum (y_i - mu_y)(x_i - mu_x)^T = U D V^T`` and ``W = diag(1, 1, det(U V^T))``:
   ``R = U W V^T``, ``s = tr(D W) / var_x`` (``var_x = (1/N) sum ||x_i - mu_x||^2``),
   ``t = mu_y - s R mu_x``.
2. Each predicted pose ``P_i = [R_i | c_i]`` becomes ``[R R_i | s R c_i + t]``.
3. ``ate = sqrt(mean_i ||c'_i - y_i||^2)``.
4. With ``E_i = (Q_i^-1 Q_{i+1})^-1 (P'_i^-1 P'_{i+1})`` (``Q`` ground truth, ``P'`` aligned):
   ``rpe_trans = sqrt(mean_i ||trans(E_i)||^2)``, ``rpe_rot = sqrt(mean_i angle(E_i)^2)`` in
   degrees, ``angle(R) = arccos((tr R - 1) / 2)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["POSE_METRIC_KEYS", "apply_sim3", "pose_metrics", "rotation_angle_deg", "umeyama"]

POSE_METRIC_KEYS = ("ate", "rpe_trans", "rpe_rot")


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity aligning ``src`` [N, 3] onto ``dst`` [N, 3] (formula in the module docstring).

    Returns:
        ``(s, R [3, 3], t [3])`` with ``dst ~ s R src + t``; ``s = 1`` when ``with_scale`` is False.

    Raises:
        ValueError: fewer than 2 distinct points (no defined alignment).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src and dst must both be [N, 3], got {src.shape} and {dst.shape}")
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    src_c, dst_c = src - mu_src, dst - mu_dst
    var_src = np.mean(np.sum(src_c**2, axis=1))
    if src.shape[0] < 2 or var_src <= 0:
        raise ValueError("Umeyama alignment needs at least two distinct points")
    u, d, vt = np.linalg.svd(dst_c.T @ src_c / src.shape[0])
    w = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        w[2, 2] = -1.0
    rot = u @ w @ vt
    scale = float(np.sum(d * np.diag(w)) / var_src) if with_scale else 1.0
    return scale, rot, mu_dst - scale * rot @ mu_src


def apply_sim3(poses: np.ndarray, scale: float, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Left-apply a similarity to camera-to-world poses [S, 4, 4]: ``[R R_i | s R c_i + t]``."""
    out = np.array(poses, dtype=np.float64)
    out[:, :3, :3] = rot @ out[:, :3, :3]
    out[:, :3, 3] = scale * out[:, :3, 3] @ rot.T + trans
    return out


def rotation_angle_deg(rot: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices [..., 3, 3] in degrees: ``arccos(clip((tr R - 1) / 2, -1, 1))``."""
    cos = (np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _check_poses(name: str, poses) -> np.ndarray:
    """``poses`` as float64 [S, 4, 4] (a [S, 3, 4] input gets the row [0, 0, 0, 1])."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{name} must be [S, 4, 4] camera-to-world poses, got {poses.shape}")
    if poses.shape[1] == 3:
        bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (poses.shape[0], 1, 4))
        poses = np.concatenate([poses, bottom], axis=1)
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{name} holds non-finite values")
    return poses


def pose_metrics(pred_c2w, gt_c2w) -> dict:
    """ATE and RPE (translation, rotation in degrees) of a predicted trajectory.

    Args:
        pred_c2w: [S, 4, 4] (or [S, 3, 4]) predicted camera-to-world poses, any scale.
        gt_c2w: same shape, ground truth; S >= 2.

    Returns:
        dict ``{"ate", "rpe_trans", "rpe_rot"}`` (floats; RMSE statistics, see the module docstring).
    """
    pred = _check_poses("pred_c2w", pred_c2w)
    gt = _check_poses("gt_c2w", gt_c2w)
    if pred.shape != gt.shape or pred.shape[0] < 2:
        raise ValueError(f"pred_c2w and gt_c2w must share a shape with S >= 2, got {pred.shape} and {gt.shape}")
    aligned = apply_sim3(pred, *umeyama(pred[:, :3, 3], gt[:, :3, 3]))
    ate = np.sqrt(np.mean(np.sum((aligned[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1)))
    rel_gt = np.linalg.inv(gt[:-1]) @ gt[1:]
    rel_pred = np.linalg.inv(aligned[:-1]) @ aligned[1:]
    err = np.linalg.inv(rel_gt) @ rel_pred
    rpe_trans = np.sqrt(np.mean(np.sum(err[:, :3, 3] ** 2, axis=1)))
    rpe_rot = np.sqrt(np.mean(rotation_angle_deg(err[:, :3, :3]) ** 2))
    return {"ate": float(ate), "rpe_trans": float(rpe_trans), "rpe_rot": float(rpe_rot)}
