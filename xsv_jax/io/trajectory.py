"""Camera trajectories in the TUM format, written frame by frame.

TUM RGB-D format: one line per frame, ``timestamp tx ty tz qx qy qz qw``, the camera-to-world
pose (camera centre and orientation in the world frame), quaternion scalar last. Lines starting
with ``#`` are comments.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rotation_to_quaternion", "quaternion_to_rotation", "camera_to_world", "tum_lines", "read_tum"]


def rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(w, x, y, z)`` [..., 4] of rotation matrices [..., 3, 3], ``w >= 0``."""
    r = np.asarray(rot, np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # the four candidates 4w^2, 4x^2, 4y^2, 4z^2; use the largest for stability (Shepperd)
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300))
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s21, s02, s10 = r[..., 2, 1] + r[..., 1, 2], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 0] + r[..., 0, 1]
    q = np.stack(
        [
            np.stack([s * s, d21, d02, d10], -1),
            np.stack([d21, s * s, s10, s02], -1),
            np.stack([d02, s10, s * s, s21], -1),
            np.stack([d10, s02, s21, s * s], -1),
        ],
        -2,
    )  # row k is 2 s * q when candidate k is the largest
    q = np.take_along_axis(q, k[..., None, None], -2)[..., 0, :] / (2 * s[..., None])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of quaternions ``(w, x, y, z)`` [..., 4]."""
    q = np.asarray(q, np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def camera_to_world(extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R_c2w [S,3,3], centre [S,3])`` from camera-from-world ``[R | t]`` [S, 3, 4]."""
    e = np.asarray(extrinsic, np.float64)
    rot_c2w = np.swapaxes(e[:, :, :3], 1, 2)
    return rot_c2w, -np.einsum("sij,sj->si", rot_c2w, e[:, :, 3])


def tum_lines(timestamps: np.ndarray, extrinsic: np.ndarray) -> str:
    """TUM lines (``timestamp tx ty tz qx qy qz qw`` + newline each) for ``extrinsic`` [S, 3, 4]."""
    rot, centre = camera_to_world(extrinsic)
    q = rotation_to_quaternion(rot)
    rows = np.concatenate([np.asarray(timestamps, np.float64)[:, None], centre, q[:, 1:], q[:, :1]], -1) + 0.0  # no -0
    return "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in rows)


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """``(timestamps [S], camera-from-world extrinsic [S,3,4])`` from a TUM file."""
    rows = np.loadtxt(path, comments="#", ndmin=2)
    rot_c2w = quaternion_to_rotation(np.concatenate([rows[:, 7:8], rows[:, 4:7]], -1))
    rot = np.swapaxes(rot_c2w, 1, 2)
    t = -np.einsum("sij,sj->si", rot, rows[:, 1:4])
    return rows[:, 0], np.concatenate([rot, t[:, :, None]], -1)
