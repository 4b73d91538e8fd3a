"""Camera geometry: quaternions, pose encodings, SE(3) inverses, depth unprojection.

Conventions (those of StreamVGGT / VGGT):

* OpenCV camera axes: x right, y down, z forward.
* ``extrinsic`` = ``[R | t]`` maps world to camera ("camera from world"):
  ``X_cam = R @ X_world + t``. The first frame's camera is the world frame.
* ``intrinsic`` = ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels; pixel ``(u, v)`` =
  (column, row) with integer pixel indices (no +0.5 offset).
* Quaternions are ``(x, y, z, w)``, scalar last.
* The 9-D pose encoding ("absT_quaR_FoV") is ``[t (3), quaternion xyzw (4), fov_h, fov_w]``.
* ``image_size_hw`` is ``(H, W)`` of the network input, as Python numbers.

Every ``jnp`` function here is jitted (``image_size_hw`` is a static Python (H, W)) and
accepts any number of leading batch dimensions. Inputs that are not floating point are cast
to float32; floating inputs keep their dtype. Small matrix products are written as broadcast
multiply-and-sum, so they are exact float32 arithmetic on every backend (no TF32 matmuls).

``unproject_depth_map_to_point_map_np`` is a NumPy float64 path that follows the reference's
arithmetic (which runs in NumPy); the ``jnp`` version is float32 and agrees with it to about
1e-7 relative (see the tests for the figure reached).
"""

from __future__ import annotations

from functools import partial
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "quat_to_mat",
    "mat_to_quat",
    "standardize_quaternion",
    "pose_encoding_to_extri_intri",
    "extri_intri_to_pose_encoding",
    "closed_form_inverse_se3",
    "depth_to_cam_coords_points",
    "depth_to_world_coords_points",
    "unproject_depth_map_to_point_map",
    "closed_form_inverse_se3_np",
    "unproject_depth_map_to_point_map_np",
]


# ----------------------------------------------------------------------------- helpers


def _as_float(x) -> jnp.ndarray:
    """``x`` as a jnp array; non-floating inputs become float32."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return x


def _check_hw(image_size_hw: Sequence[float]) -> tuple[float, float]:
    """Validate ``image_size_hw`` = (H, W) and return it as a tuple of Python numbers."""
    if image_size_hw is None or len(image_size_hw) != 2:
        raise ValueError(f"image_size_hw must be (H, W), got {image_size_hw!r}")
    height, width = image_size_hw
    return float(height), float(width)


def _matvec(mat: jnp.ndarray, vec: jnp.ndarray) -> jnp.ndarray:
    """``mat @ vec`` for ``mat`` [..., M, K] and ``vec`` [..., K] (broadcasting) -> [..., M]."""
    return jnp.sum(mat * vec[..., None, :], axis=-1)


def _matmul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """``a @ b`` for [..., M, K] x [..., K, N] -> [..., M, N], exact fp32 (no MXU/TF32)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


# ----------------------------------------------------------------------------- rotations


@jax.jit
def quat_to_mat(quaternions) -> jnp.ndarray:
    """Quaternions (x, y, z, w) -> rotation matrices.

    Like the reference, the result is scaled by ``2 / |q|^2``, so non-unit quaternions are
    implicitly normalised.

    Args:
        quaternions: [..., 4], scalar last.

    Returns:
        [..., 3, 3] rotation matrices.
    """
    q = _as_float(quaternions)
    i, j, k, r = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    two_s = 2.0 / jnp.sum(q * q, axis=-1)
    entries = (
        1 - two_s * (j * j + k * k),
        two_s * (i * j - k * r),
        two_s * (i * k + j * r),
        two_s * (i * j + k * r),
        1 - two_s * (i * i + k * k),
        two_s * (j * k - i * r),
        two_s * (i * k - j * r),
        two_s * (j * k + i * r),
        1 - two_s * (i * i + j * j),
    )
    return jnp.stack(entries, axis=-1).reshape(q.shape[:-1] + (3, 3))


def _sqrt_positive_part(x: jnp.ndarray) -> jnp.ndarray:
    """``sqrt(max(0, x))`` with a zero (not NaN) gradient where ``x <= 0``. Any shape."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1)), jnp.zeros_like(x))


@jax.jit
def standardize_quaternion(quaternions) -> jnp.ndarray:
    """Flip the sign of quaternions [..., 4] (xyzw) whose real part w is negative -> [..., 4]."""
    q = _as_float(quaternions)
    return jnp.where(q[..., 3:4] < 0, -q, q)


@jax.jit
def mat_to_quat(matrix) -> jnp.ndarray:
    """Rotation matrices -> unit quaternions (x, y, z, w) with w >= 0.

    PyTorch3D's method as used by the reference: four candidate quaternions are formed,
    each divided by ``2 * max(q_abs, 0.1)``, and the best-conditioned one (largest
    ``q_abs``, first on ties) is returned, then the sign is standardised so ``w >= 0``.

    Args:
        matrix: [..., 3, 3].

    Returns:
        [..., 4] quaternions, scalar last.
    """
    m = _as_float(matrix)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"mat_to_quat expects [..., 3, 3] matrices, got shape {m.shape}")
    batch = m.shape[:-2]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = jnp.moveaxis(m.reshape(batch + (9,)), -1, 0)

    q_abs = _sqrt_positive_part(
        jnp.stack(
            [
                1.0 + m00 + m11 + m22,
                1.0 + m00 - m11 - m22,
                1.0 - m00 + m11 - m22,
                1.0 - m00 - m11 + m22,
            ],
            axis=-1,
        )
    )
    # Rows: the quaternion (r, i, j, k) multiplied by r, i, j, k respectively.
    quat_by_rijk = jnp.stack(
        [
            jnp.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            jnp.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], axis=-1),
            jnp.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], axis=-1),
            jnp.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], axis=-1),
        ],
        axis=-2,
    )
    floor = jnp.asarray(0.1, dtype=q_abs.dtype)
    candidates = quat_by_rijk / (2.0 * jnp.maximum(q_abs[..., None], floor))
    best = jnp.argmax(q_abs, axis=-1)
    out_rijk = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    out = out_rijk[..., jnp.array([1, 2, 3, 0])]
    return standardize_quaternion(out)


# ----------------------------------------------------------------------------- pose encoding


def pose_encoding_to_extri_intri(pose_enc, image_size_hw):
    """9-D pose encoding -> (extrinsic, intrinsic).

    Args:
        pose_enc: [..., 9] = ``[t (3), quaternion xyzw (4, need not be unit), fov_h, fov_w]``.
        image_size_hw: (H, W) in pixels of the image the encoding refers to (Python numbers).

    Returns:
        extrinsic: [..., 3, 4] camera-from-world ``[R | t]`` with R = ``quat_to_mat(q)``.
        intrinsic: [..., 3, 3] with fy = (H/2)/tan(fov_h/2), fx = (W/2)/tan(fov_w/2),
        principal point (W/2, H/2).
    """
    return _pose_encoding_to_extri_intri(pose_enc, _check_hw(image_size_hw))


@partial(jax.jit, static_argnums=1)
def _pose_encoding_to_extri_intri(pose_enc, image_size_hw):
    """Jitted body of ``pose_encoding_to_extri_intri`` (``image_size_hw`` static)."""
    height, width = image_size_hw
    enc = _as_float(pose_enc)
    if enc.shape[-1] != 9:
        raise ValueError(f"pose encoding must have 9 channels [..., 9], got shape {enc.shape}")
    t = enc[..., :3]
    rot = quat_to_mat(enc[..., 3:7])
    extrinsic = jnp.concatenate([rot, t[..., None]], axis=-1)

    fy = (height / 2.0) / jnp.tan(enc[..., 7] / 2.0)
    fx = (width / 2.0) / jnp.tan(enc[..., 8] / 2.0)
    zeros = jnp.zeros_like(fx)
    ones = jnp.ones_like(fx)
    cx = jnp.full_like(fx, width / 2)
    cy = jnp.full_like(fx, height / 2)
    intrinsic = jnp.stack([fx, zeros, cx, zeros, fy, cy, zeros, zeros, ones], axis=-1).reshape(enc.shape[:-1] + (3, 3))
    return extrinsic, intrinsic


def extri_intri_to_pose_encoding(extrinsic, intrinsic, image_size_hw) -> jnp.ndarray:
    """(extrinsic, intrinsic) -> 9-D pose encoding (inverse of ``pose_encoding_to_extri_intri``).

    Args:
        extrinsic: [..., 3, 4] (or [..., 4, 4]) camera-from-world ``[R | t]``.
        intrinsic: [..., 3, 3] pinhole intrinsics in pixels.
        image_size_hw: (H, W) in pixels (Python numbers).

    Returns:
        [..., 9] = ``[t, unit quaternion xyzw with w >= 0, fov_h, fov_w]`` where
        fov_h = 2 atan((H/2)/fy) and fov_w = 2 atan((W/2)/fx).
    """
    return _extri_intri_to_pose_encoding(extrinsic, intrinsic, _check_hw(image_size_hw))


@partial(jax.jit, static_argnums=2)
def _extri_intri_to_pose_encoding(extrinsic, intrinsic, image_size_hw) -> jnp.ndarray:
    """Jitted body of ``extri_intri_to_pose_encoding`` (``image_size_hw`` static)."""
    height, width = image_size_hw
    ext = _as_float(extrinsic)
    intr = _as_float(intrinsic)
    quat = mat_to_quat(ext[..., :3, :3])
    t = ext[..., :3, 3]
    fov_h = 2 * jnp.arctan((height / 2) / intr[..., 1, 1])
    fov_w = 2 * jnp.arctan((width / 2) / intr[..., 0, 0])
    return jnp.concatenate([t, quat, fov_h[..., None], fov_w[..., None]], axis=-1)


# ----------------------------------------------------------------------------- SE(3)


@jax.jit
def closed_form_inverse_se3(se3) -> jnp.ndarray:
    """Inverse of rigid transforms ``[R | t]``: ``[R^T | -R^T t]``.

    Args:
        se3: [..., 3, 4] or [..., 4, 4] (the bottom row, if present, is ignored).

    Returns:
        [..., 4, 4] inverted transforms with bottom row ``[0, 0, 0, 1]``.
    """
    m = _as_float(se3)
    if m.shape[-2:] not in ((3, 4), (4, 4)):
        raise ValueError(f"se3 must have shape [..., 3, 4] or [..., 4, 4], got {m.shape}")
    rot_t = jnp.swapaxes(m[..., :3, :3], -1, -2)
    top_right = -_matvec(rot_t, m[..., :3, 3])
    top = jnp.concatenate([rot_t, top_right[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=m.dtype), m.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


# ----------------------------------------------------------------------------- depth


def _pixel_grid(height: int, width: int, dtype) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Integer pixel coordinates ``u`` (column) and ``v`` (row), each [H, W]."""
    v, u = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij")
    return u, v


@jax.jit
def depth_to_cam_coords_points(depth, intrinsic) -> jnp.ndarray:
    """Depth maps -> points in camera coordinates.

    ``X_cam = ((u - cx) d / fx, (v - cy) d / fy, d)`` with integer pixel indices (u, v).

    Args:
        depth: [..., H, W] z-depth.
        intrinsic: [..., 3, 3] (zero skew), broadcastable against depth's leading dims.

    Returns:
        [..., H, W, 3] camera-frame points.
    """
    d = _as_float(depth)
    k = _as_float(intrinsic).astype(d.dtype)
    height, width = d.shape[-2:]
    u, v = _pixel_grid(height, width, d.dtype)
    fu = k[..., 0, 0][..., None, None]
    fv = k[..., 1, 1][..., None, None]
    cu = k[..., 0, 2][..., None, None]
    cv = k[..., 1, 2][..., None, None]
    x = (u - cu) * d / fu
    y = (v - cv) * d / fv
    return jnp.stack([x, y, jnp.broadcast_to(d, x.shape)], axis=-1)


@partial(jax.jit, static_argnames=("eps",))
def depth_to_world_coords_points(depth, extrinsic, intrinsic, eps: float = 1e-8):
    """Depth maps -> (world points, camera points, valid mask).

    Args:
        depth: [..., H, W] z-depth.
        extrinsic: [..., 3, 4] camera-from-world.
        intrinsic: [..., 3, 3].
        eps: depths ``<= eps`` are marked invalid in the mask (points are still computed).

    Returns:
        world: [..., H, W, 3]; cam: [..., H, W, 3]; mask: [..., H, W] bool (``depth > eps``).
    """
    d = _as_float(depth)
    cam = depth_to_cam_coords_points(d, intrinsic)
    cam_to_world = closed_form_inverse_se3(extrinsic).astype(cam.dtype)
    rot = cam_to_world[..., None, None, :3, :3]
    trans = cam_to_world[..., None, None, :3, 3]
    world = _matvec(rot, cam) + trans
    return world, cam, d > eps


def _squeeze_depth(depth, extrinsic_ndim: int):
    """Drop the trailing channel of depth [..., H, W, 1]; leave [..., H, W] unchanged."""
    if depth.ndim == extrinsic_ndim + 1:
        if depth.shape[-1] != 1:
            raise ValueError(f"depth with a channel axis must be [S, H, W, 1], got shape {depth.shape}")
        return depth[..., 0]
    if depth.ndim != extrinsic_ndim:
        raise ValueError(
            f"depth must be [S, H, W] or [S, H, W, 1] matching extrinsic's leading dims; "
            f"got depth {depth.shape} with extrinsic of rank {extrinsic_ndim}"
        )
    return depth


@jax.jit
def unproject_depth_map_to_point_map(depth_map, extrinsic, intrinsic) -> jnp.ndarray:
    """Unproject depth maps to world points (float32 ``jnp``; jit-able).

    Same maths as the reference (whose NumPy version runs partly in float64); this float32
    version agrees with it to about 1e-7 relative. Use
    ``unproject_depth_map_to_point_map_np`` for the float64 path.

    Args:
        depth_map: [S, H, W, 1] or [S, H, W] (any leading dims ``...`` in place of S).
        extrinsic: [S, 3, 4] camera-from-world.
        intrinsic: [S, 3, 3].

    Returns:
        [S, H, W, 3] world points.
    """
    ext = _as_float(extrinsic)
    depth = _squeeze_depth(_as_float(depth_map), ext.ndim)
    world, _, _ = depth_to_world_coords_points(depth, ext, intrinsic)
    return world


# ----------------------------------------------------------------------------- NumPy float64


def closed_form_inverse_se3_np(se3) -> np.ndarray:
    """NumPy ``closed_form_inverse_se3``: [..., 3|4, 4] -> [..., 4, 4] float64.

    As in the reference, ``R^T`` and ``-R^T t`` are computed in the input's dtype and
    written into a float64 identity.
    """
    m = np.asarray(se3)
    if m.shape[-2:] not in ((3, 4), (4, 4)):
        raise ValueError(f"se3 must have shape [..., 3, 4] or [..., 4, 4], got {m.shape}")
    rot_t = np.swapaxes(m[..., :3, :3], -1, -2)
    out = np.broadcast_to(np.eye(4), m.shape[:-2] + (4, 4)).copy()
    out[..., :3, :3] = rot_t
    out[..., :3, 3:] = -np.matmul(rot_t, m[..., :3, 3:])
    return out


def unproject_depth_map_to_point_map_np(depth_map, extrinsic, intrinsic) -> np.ndarray:
    """NumPy version of ``unproject_depth_map_to_point_map`` following the reference's dtypes.

    Camera coordinates are computed in float64 and rounded to float32, the inverse
    extrinsic is formed in the input's dtype, and the camera-to-world transform is applied
    in float64, exactly as the reference does.

    Args:
        depth_map: [S, H, W, 1] or [S, H, W].
        extrinsic: [S, 3, 4] camera-from-world.
        intrinsic: [S, 3, 3].

    Returns:
        [S, H, W, 3] float64 world points.
    """
    ext = np.asarray(extrinsic)
    intr = np.asarray(intrinsic)
    depth = _squeeze_depth(np.asarray(depth_map), ext.ndim).astype(np.float64)
    height, width = depth.shape[-2:]
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    fu = intr[..., 0, 0, None, None].astype(np.float64)
    fv = intr[..., 1, 1, None, None].astype(np.float64)
    cu = intr[..., 0, 2, None, None].astype(np.float64)
    cv = intr[..., 1, 2, None, None].astype(np.float64)
    cam = np.stack(
        ((u - cu) * depth / fu, (v - cv) * depth / fv, np.broadcast_to(depth, (u - cu).shape)),
        axis=-1,
    ).astype(np.float32)
    cam_to_world = closed_form_inverse_se3_np(ext)
    rot_t = np.swapaxes(cam_to_world[..., :3, :3], -1, -2)
    trans = cam_to_world[..., None, :3, 3]
    flat = cam.reshape(cam.shape[:-3] + (height * width, 3)).astype(np.float64)
    world = np.matmul(flat, rot_t) + trans
    return world.reshape(cam.shape)
