"""The run's point cloud, built from the output store one chunk at a time.

``store_point_cloud`` keeps the finite points whose ``world_points_conf`` is at or above a
percentile of all confidences, optionally averages them per voxel, and draws an exact uniform
subsample of at most ``max_points``, holding one chunk (plus the result) at a time:

1. the percentile is taken over every confidence when there are at most ``max_samples`` of
   them, else over an evenly strided sample of that size;
2. without a voxel grid, the kept points of each chunk are counted, and the subsample is drawn
   chunk by chunk with hypergeometric counts (uniform over all kept points, without
   replacement); with a voxel grid of side ``voxel_size``, each voxel's points are averaged
   (position and colour) and the voxels are subsampled the same way.

Every function takes ``select``: a :class:`xsv_jax.io.select.PointSelection` (or any callable
with a ``keys`` attribute) that turns each chunk's arrays into the ``world_points``,
``world_points_conf`` and ``images`` used here -- the points unprojected from depth, and
background or per-frame confidence masks (dropped points get a NaN confidence).
"""

from __future__ import annotations

import numpy as np

from xsv_jax.io.safe_files import create_new
from xsv_jax.io.store import iter_chunks, read_manifest

__all__ = ["point_cloud", "store_point_cloud", "write_store_ply", "write_ply", "read_ply", "to_rgb8"]

_KEYS = ("world_points", "world_points_conf", "images")


def _chunks(root, keys, select=None):
    """The store's chunks (``keys``), or ``select``'s view of them."""
    if select is None:
        yield from iter_chunks(root, keys)
        return
    for arrays in iter_chunks(root, select.keys):
        yield select(arrays)


def to_rgb8(images: np.ndarray) -> np.ndarray:
    """[..., 3] colours as uint8 (floats in [0, 1] are scaled and rounded; uint8 passes)."""
    if images.dtype == np.uint8:
        return images
    return np.clip(np.round(images * 255.0), 0, 255).astype(np.uint8)


def point_cloud(
    points: np.ndarray, conf: np.ndarray, images: np.ndarray, percentile: float, max_points: int = 0, seed: int = 0
):
    """Confidence-filtered points and colours of in-memory arrays.

    Keeps finite points whose confidence is at or above the ``percentile``-th percentile of
    ``conf`` and subsamples to ``max_points`` (0: no limit). Returns ``(xyz [M,3] float32,
    rgb [M,3] uint8, threshold)``.
    """
    if not 0.0 <= percentile < 100.0:
        raise ValueError(f"--conf-percentile must be in [0, 100), got {percentile}")
    xyz = points.reshape(-1, 3)
    c = conf.reshape(-1)
    ok = np.isfinite(xyz).all(axis=1) & np.isfinite(c)
    threshold = float(np.percentile(c[ok], percentile)) if ok.any() else float("nan")
    keep = np.flatnonzero(ok & (c >= threshold))
    if max_points and keep.size > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(keep, max_points, replace=False))
    return xyz[keep].astype(np.float32), to_rgb8(images.reshape(-1, 3)[keep]), threshold


def _chunk_points(arrays: dict):
    """``(xyz [N,3], conf [N], rgb [N,3] uint8, finite [N])`` of one chunk."""
    xyz = arrays["world_points"].reshape(-1, 3)
    conf = arrays["world_points_conf"].reshape(-1)
    finite = np.isfinite(xyz).all(axis=1) & np.isfinite(conf)
    return xyz, conf, to_rgb8(arrays["images"].reshape(-1, 3)), finite


def _threshold(root, percentile: float, max_samples: int, select=None) -> float:
    manifest = read_manifest(root)
    conf_key = "world_points_conf" if "world_points_conf" in manifest["keys"] else "depth_conf"
    pixels = int(np.prod(manifest["keys"][conf_key][0])) if manifest["keys"] else 0
    total = manifest["frames"] * pixels
    step = max(1, -(-total // max_samples))
    samples, offset = [], 0
    for arrays in _chunks(root, _KEYS, select):
        xyz, conf, _, finite = _chunk_points(arrays)
        picked = np.arange((-offset) % step, conf.size, step)
        offset += conf.size
        samples.append(conf[picked][finite[picked]])
    values = np.concatenate(samples) if samples else np.zeros(0, np.float32)
    return float(np.percentile(values, percentile)) if values.size else float("nan")


def _draw(counts: list, k: int, rng: np.random.Generator) -> list:
    """How many of a uniform draw of ``k`` items without replacement fall in each group."""
    remaining, out = int(sum(counts)), []
    for n in counts:
        take = int(rng.hypergeometric(n, remaining - n, k)) if k and n else 0
        out.append(take)
        k -= take
        remaining -= n
    return out


def _voxel_merge(acc, keys, xyz, rgb):
    """Running per-voxel sums ``(keys [K,3] int64, sum_xyz, sum_rgb, count)`` plus new points."""
    if acc is not None:
        keys = np.concatenate([acc[0], keys])
        xyz = np.concatenate([acc[1], xyz])
        rgb = np.concatenate([acc[2], rgb])
        count = np.concatenate([acc[3], np.ones(len(keys) - len(acc[0]), np.int64)])
    else:
        count = np.ones(len(keys), np.int64)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    sums = [np.zeros((len(uniq), 3)) for _ in range(2)]
    np.add.at(sums[0], inverse, xyz)
    np.add.at(sums[1], inverse, rgb)
    return uniq, sums[0], sums[1], np.bincount(inverse, weights=count, minlength=len(uniq)).astype(np.int64)


def store_point_cloud(
    root,
    percentile: float = 50.0,
    max_points: int = 0,
    voxel_size: float = 0.0,
    seed: int = 0,
    max_samples: int = 1 << 21,
    select=None,
):
    """The point cloud of a store: ``(xyz [M,3] float32, rgb [M,3] uint8, threshold)``.

    Args:
        root: the store directory.
        percentile: keep points with confidence at or above this percentile (0 <= q < 100).
        max_points: at most this many points (uniform subsample; 0: no limit).
        voxel_size: > 0: average the kept points per cube of this side first (0: off).
        seed: the subsample's random draw.
        max_samples: confidences the percentile is taken over, at most.
        select: which points (see the module docstring; None: the point map as stored).
    """
    if not 0.0 <= percentile < 100.0:
        raise ValueError(f"--conf-percentile must be in [0, 100), got {percentile}")
    threshold = _threshold(root, percentile, max_samples, select)
    rng = np.random.default_rng(seed)
    if voxel_size > 0:
        acc = None
        for arrays in _chunks(root, _KEYS, select):
            xyz, conf, rgb, finite = _chunk_points(arrays)
            keep = finite & (conf >= threshold)
            pts = xyz[keep].astype(np.float64)
            acc = _voxel_merge(acc, np.floor(pts / voxel_size).astype(np.int64), pts, rgb[keep].astype(np.float64))
        if acc is None or not len(acc[0]):
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), threshold
        xyz = (acc[1] / acc[3][:, None]).astype(np.float32)
        rgb = np.clip(np.round(acc[2] / acc[3][:, None]), 0, 255).astype(np.uint8)
        if max_points and len(xyz) > max_points:
            pick = np.sort(rng.choice(len(xyz), max_points, replace=False))
            xyz, rgb = xyz[pick], rgb[pick]
        return xyz, rgb, threshold
    parts = list(iter_selected(root, threshold, max_points, seed, select))
    if not parts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), threshold
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]), threshold


def selection_counts(root, threshold: float, max_points: int, seed: int = 0, select=None) -> tuple[list, list]:
    """Per chunk: points at or above ``threshold`` and how many of them the subsample takes."""
    counts = []
    for arrays in _chunks(root, ("world_points", "world_points_conf"), select):
        xyz = arrays["world_points"].reshape(-1, 3)
        conf = arrays["world_points_conf"].reshape(-1)
        counts.append(int(np.count_nonzero(np.isfinite(xyz).all(axis=1) & np.isfinite(conf) & (conf >= threshold))))
    total = sum(counts)
    takes = _draw(counts, max_points, np.random.default_rng([seed, 1])) if max_points and total > max_points else counts
    return counts, takes


def iter_selected(root, threshold: float, max_points: int, seed: int = 0, select=None):
    """Yields each chunk's selected ``(xyz [m,3] float32, rgb [m,3] uint8)`` (no voxel grid)."""
    counts, takes = selection_counts(root, threshold, max_points, seed, select)
    rng = np.random.default_rng(seed)
    for arrays, n, take in zip(_chunks(root, _KEYS, select), counts, takes):
        xyz, conf, rgb, finite = _chunk_points(arrays)
        idx = np.flatnonzero(finite & (conf >= threshold))
        if take < n:
            idx = np.sort(rng.choice(idx, take, replace=False))
        yield xyz[idx].astype(np.float32), rgb[idx]


def write_store_ply(
    path, root, percentile: float = 50.0, max_points: int = 0, seed: int = 0, max_samples: int = 1 << 21, select=None
) -> tuple[int, float]:
    """``store_point_cloud`` without a voxel grid, written to a PLY one chunk at a time.

    Returns ``(points written, threshold)``; the points equal ``store_point_cloud``'s.
    """
    threshold = _threshold(root, percentile, max_samples, select)
    _, takes = selection_counts(root, threshold, max_points, seed, select)
    total = sum(takes)
    with create_new(path, "wb") as f:
        f.write(_ply_header(total))
        for xyz, rgb in iter_selected(root, threshold, max_points, seed, select):
            f.write(_vertices(xyz, rgb).tobytes())
    return total, threshold


_PLY_DTYPE = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]


def _vertices(xyz: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    vertex = np.empty(len(xyz), dtype=_PLY_DTYPE)
    for i, name in enumerate("xyz"):
        vertex[name] = xyz[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        vertex[name] = rgb[:, i]
    return vertex


def _ply_header(count: int) -> bytes:
    return (
        "ply\nformat binary_little_endian 1.0\ncomment written by xsv-stream\n"
        f"element vertex {count}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    ).encode("ascii")


def write_ply(path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Writes a binary little-endian PLY of ``x y z`` float and ``red green blue`` uchar vertices."""
    with create_new(path, "wb") as f:
        f.write(_ply_header(len(xyz)))
        f.write(_vertices(xyz, rgb).tobytes())


def read_ply(path) -> np.ndarray:
    """The vertices of a PLY written by ``write_ply`` (structured array x y z red green blue)."""
    data = open(path, "rb").read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    count = next(
        int(line.split()[2]) for line in data[:end].decode("ascii").splitlines() if line.startswith("element vertex")
    )
    return np.frombuffer(data[end:], dtype=_PLY_DTYPE, count=count)
