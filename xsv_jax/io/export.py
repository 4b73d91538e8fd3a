"""Exports other tools read: a GLB scene (trimesh) and a COLMAP text model.

Conventions in: camera-from-world extrinsics ``[R | t]`` [S, 3, 4] (OpenCV axes), pinhole
intrinsics [S, 3, 3] whose pixel (u, v) is the *centre* of the pixel in column u, row v, as in
``xsv_jax.geometry``.

* COLMAP (``cameras.txt``, ``images.txt``, ``points3D.txt``): one ``PINHOLE`` camera per image
  (the model predicts intrinsics per frame); ``images.txt`` holds world-to-camera quaternions
  ``QW QX QY QZ`` and translations ``TX TY TZ`` (COLMAP's convention, same axes as OpenCV);
  COLMAP puts the origin at the top-left *corner* of the first pixel, so its principal point is
  ours + 0.5. Images have no 2-D points and the 3-D points have empty tracks (the model gives
  dense points, not feature tracks), with ERROR 0.
* GLB: the coloured point cloud, plus camera frusta as line segments (at most
  ``max_frusta``, evenly spaced) sized relative to the cloud.
"""

from __future__ import annotations

import pathlib
from typing import Sequence

import numpy as np

from xsv_jax.io.safe_files import atomic_write, create_new, ensure_dir, printable
from xsv_jax.io.trajectory import camera_to_world, rotation_to_quaternion

__all__ = ["write_colmap", "write_glb", "frustum_segments"]


def write_colmap(
    folder,
    extrinsic: np.ndarray,
    intrinsic: np.ndarray,
    image_hw,
    names: Sequence[str],
    xyz: np.ndarray,
    rgb: np.ndarray,
) -> pathlib.Path:
    """Writes a COLMAP text model into ``folder`` (created); returns it. Shapes: see module."""
    folder = ensure_dir(folder)
    h, w = (int(v) for v in image_hw)
    e = np.asarray(extrinsic, np.float64)
    k = np.asarray(intrinsic, np.float64)
    n = len(e)
    with create_new(folder / "cameras.txt") as f:
        f.write(
            "# Camera list with one line of data per camera:\n"
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            f"# Number of cameras: {n}\n"
        )
        for i in range(n):
            f.write(
                f"{i + 1} PINHOLE {w} {h} {k[i, 0, 0]:.9g} {k[i, 1, 1]:.9g} "
                f"{k[i, 0, 2] + 0.5:.9g} {k[i, 1, 2] + 0.5:.9g}\n"
            )
    q = rotation_to_quaternion(e[:, :, :3])
    with create_new(folder / "images.txt") as f:
        f.write(
            "# Image list with two lines of data per image:\n"
            "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
            "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
            f"# Number of images: {n}, mean observations per image: 0\n"
        )
        for i in range(n):
            vals = " ".join(f"{v:.12g}" for v in (*q[i], *e[i, :, 3]))
            # a name holding a newline would forge a record: control characters escaped
            f.write(f"{i + 1} {vals} {i + 1} {printable(names[i])}\n\n")
    with create_new(folder / "points3D.txt") as f:
        f.write(
            "# 3D point list with one line of data per point:\n"
            "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
            f"# Number of points: {len(xyz)}, mean track length: 0\n"
        )
        step = 100_000
        for start in range(0, len(xyz), step):
            p, c = xyz[start : start + step], rgb[start : start + step]
            f.write(
                "".join(
                    f"{start + j + 1} {p[j, 0]:.7g} {p[j, 1]:.7g} {p[j, 2]:.7g} {c[j, 0]} {c[j, 1]} {c[j, 2]} 0\n"
                    for j in range(len(p))
                )
            )
    return folder


def frustum_segments(extrinsic: np.ndarray, intrinsic: np.ndarray, image_hw, depth: float) -> np.ndarray:
    """Line segments [S, 8, 2, 3] of camera frusta: centre to the 4 image corners at ``depth``, and the rim."""
    h, w = image_hw
    rot, centre = camera_to_world(extrinsic)
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    k = np.asarray(intrinsic, np.float64)
    rays = (
        np.stack(
            [
                (corners[None, :, 0] - k[:, None, 0, 2]) / k[:, None, 0, 0],
                (corners[None, :, 1] - k[:, None, 1, 2]) / k[:, None, 1, 1],
                np.ones((len(k), 4)),
            ],
            -1,
        )
        * depth
    )  # [S, 4, 3] in the camera frame
    world = np.einsum("sij,skj->ski", rot, rays) + centre[:, None]
    spokes = np.stack([np.repeat(centre[:, None], 4, 1), world], 2)
    rim = np.stack([world, np.roll(world, -1, axis=1)], 2)
    return np.concatenate([spokes, rim], 1)


def write_glb(
    path,
    xyz: np.ndarray,
    rgb: np.ndarray,
    extrinsic: np.ndarray,
    intrinsic: np.ndarray,
    image_hw,
    max_frusta: int = 200,
) -> None:
    """Writes a GLB scene: the point cloud (``points``) and camera frusta (``cameras``)."""
    import trimesh

    scene = trimesh.Scene()
    if len(xyz):
        colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
        scene.add_geometry(trimesh.PointCloud(np.asarray(xyz, np.float64), colors=colors), geom_name="points")
    if len(extrinsic):
        pick = np.unique(np.linspace(0, len(extrinsic) - 1, min(max_frusta, len(extrinsic))).round().astype(int))
        extent = float(np.linalg.norm(np.percentile(xyz, 95, 0) - np.percentile(xyz, 5, 0))) if len(xyz) else 1.0
        seg = frustum_segments(
            np.asarray(extrinsic)[pick], np.asarray(intrinsic)[pick], image_hw, depth=0.05 * max(extent, 1e-6)
        )
        scene.add_geometry(trimesh.load_path(seg.reshape(-1, 2, 3)), geom_name="cameras")
    data = scene.export(file_type="glb")
    atomic_write(pathlib.Path(path), lambda f: f.write(data))
