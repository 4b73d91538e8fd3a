"""Readers for the benchmark data sets, in the layouts the reference evaluation scripts expect.

``--root`` points at one benchmark's folder (the reference's ``data/eval/<name>``):

===========  ==========  =======================================================================
name         task        layout under the root
===========  ==========  =======================================================================
sintel       depth       ``training/final/<seq>/*.png``, ``training/depth/<seq>/*.dpt``
bonn         depth       ``rgbd_bonn_dataset/rgbd_bonn_<seq>/rgb_110/*.png``, ``.../depth_110/*.png``
kitti        depth       ``depth_selection/val_selection_cropped/image_gathered/<seq>/*.png``,
                         ``.../groundtruth_depth_gathered/<seq>/*.png``
tum          pose        ``<seq>/rgb_90/*``, ``<seq>/groundtruth_90.txt`` (TUM lines)
scannet      pose        ``<seq>/color_90/*.jpg``, ``<seq>/pose_90.txt`` (a 4x4 or 3x4 row per frame)
7scenes      recon       ``<scene>/TestSplit.txt``, ``<scene>/seq-XX/frame-NNNNNN.{color.png,
                         depth.proj.png,pose.txt}``; every 200th frame (``kf_every``)
nrgbd        recon       ``<scene>/images/img<i>.png``, ``<scene>/depth/depth<i>.png``,
                         ``<scene>/poses.txt`` (4 rows per frame, OpenGL axes); every
                         ``min(500, n // 2)``-th frame
===========  ==========  =======================================================================

The sequence lists are the reference's (``video_depth/metadata.py``): Sintel's 14 sequences,
Bonn's 5 (110 frames each, as its preparation script cuts them), every KITTI, TUM and ScanNet
folder (90 frames, ScanNet's being every 3rd of the first 270). Depth files decode as the
reference does: Sintel ``.dpt`` (tag 202021.25, width, height, float32 rows), Bonn 16-bit PNG
/ 5000, KITTI 16-bit PNG / 256, 7-Scenes / NRGBD 16-bit PNG / 1000 (65535 and > 10 m invalid);
invalid pixels read as -1 or 0 (both excluded by ``gt > 0``).

Images load with :func:`load_eval_images`: the long side to 518 (aspect kept; Lanczos when
shrinking, bicubic when enlarging), then each side down to a multiple of 14 by a second resize,
no crop -- the reference's ``load_images_for_eval(..., crop=False)``, not the demo's crop loader.

A missing file or folder raises ``FileNotFoundError`` naming it.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Callable, Iterator, Optional, Sequence

import numpy as np
from PIL import Image

from xsv_jax.images import _open_rgb

__all__ = [
    "BENCHMARKS",
    "Benchmark",
    "SequenceData",
    "eval_image_size",
    "iter_sequences",
    "load_eval_images",
    "read_depth_png",
    "read_pose_rows",
    "read_sintel_dpt",
    "read_tum_trajectory",
]

PathLike = os.PathLike | str
_PATCH = 14
_SINTEL_TAG = 202021.25
SINTEL_SEQUENCES = (
    "alley_2",
    "ambush_4",
    "ambush_5",
    "ambush_6",
    "cave_2",
    "cave_4",
    "market_2",
    "market_5",
    "market_6",
    "shaman_3",
    "sleeping_1",
    "sleeping_2",
    "temple_2",
    "temple_3",
)
BONN_SEQUENCES = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclasses.dataclass
class SequenceData:
    """One benchmark sequence: frame files and what the ground truth needs.

    Attributes:
        name: the sequence's name in the results (the reference's folder key).
        image_paths: S frame files, in order.
        depth_paths: S ground-truth depth files (depth and recon tasks), else None.
        read_depth: file -> [H, W] float64 depth in metres (<= 0 invalid).
        poses_c2w: [S, 4, 4] ground-truth camera-to-world poses (pose and recon tasks), else None.
        intrinsic: [3, 3] ground-truth intrinsics at the depth files' resolution (recon), else None.
    """

    name: str
    image_paths: list
    depth_paths: Optional[list] = None
    read_depth: Optional[Callable[[pathlib.Path], np.ndarray]] = None
    poses_c2w: Optional[np.ndarray] = None
    intrinsic: Optional[np.ndarray] = None

    def gt_depth(self) -> np.ndarray:
        """[S, H, W] float64 ground-truth depth of every frame."""
        return np.stack([self.read_depth(p) for p in self.depth_paths])


# ----------------------------------------------------------------------------- files


def _need(path: pathlib.Path, what: str) -> pathlib.Path:
    """``path`` if it exists, else FileNotFoundError naming it."""
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path} (is the data root complete?)")
    return path


def _files(folder: pathlib.Path, pattern: str, what: str) -> list[pathlib.Path]:
    """Files in ``folder`` matching ``pattern``, sorted by name; errors name an absent or empty folder."""
    files = sorted(_need(folder, f"{what} folder").glob(pattern))
    if not files:
        raise FileNotFoundError(f"no {what} files ({pattern}) in {folder}")
    return files


def _subdirs(root: pathlib.Path) -> list[str]:
    """Sorted names of the folders directly in ``root``."""
    names = sorted(p.name for p in _need(root, "data root").iterdir() if p.is_dir())
    if not names:
        raise FileNotFoundError(f"no sequence folders in {root}")
    return names


def read_sintel_dpt(path: PathLike) -> np.ndarray:
    """Sintel ``.dpt``: float32 tag 202021.25, int32 width, int32 height, then H*W float32 -> [H, W]."""
    with open(_need(pathlib.Path(path), "depth file"), "rb") as f:
        tag = np.fromfile(f, dtype="<f4", count=1)
        if tag.size != 1 or tag[0] != _SINTEL_TAG:
            raise ValueError(f"{path} is not a Sintel .dpt file (bad tag)")
        width, height = (int(v) for v in np.fromfile(f, dtype="<i4", count=2))
        if width <= 0 or height <= 0 or width * height > 100_000_000:
            raise ValueError(f"{path}: implausible size {width} x {height}")
        depth = np.fromfile(f, dtype="<f4", count=width * height)
    if depth.size != width * height:
        raise ValueError(f"{path} is truncated")
    return depth.reshape(height, width).astype(np.float64)


def write_sintel_dpt(path: PathLike, depth: np.ndarray) -> None:
    """Write [H, W] depth as a Sintel ``.dpt`` file (the inverse of :func:`read_sintel_dpt`)."""
    depth = np.asarray(depth, dtype="<f4")
    with open(path, "wb") as f:
        np.array([_SINTEL_TAG], dtype="<f4").tofile(f)
        np.array([depth.shape[1], depth.shape[0]], dtype="<i4").tofile(f)
        depth.tofile(f)


def read_depth_png(path: PathLike, divisor: float, max_valid: Optional[float] = None) -> np.ndarray:
    """16-bit depth PNG -> [H, W] float64 ``png / divisor``; 0 (and 65535) -> -1; beyond ``max_valid`` -> 0."""
    from xsv_jax.images import check_decode_size

    path = _need(pathlib.Path(path), "depth file")
    try:
        with Image.open(path) as img:
            check_decode_size(img, path)  # from the header: a small PNG can decode to GBs
            raw = np.array(img, dtype=np.int64)
    except (OSError, SyntaxError, Image.DecompressionBombError, MemoryError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ValueError(f"cannot read depth file {path}: {reason}") from None
    depth = raw / divisor
    depth[(raw == 0) | (raw == 65535)] = -1.0
    if max_valid is not None:
        depth[depth > max_valid] = 0.0
    return depth


def _quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    """Unit quaternions [N, 4] (x, y, z, w) -> rotation matrices [N, 3, 3]."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        axis=1,
    ).reshape(-1, 3, 3)


def read_tum_trajectory(path: PathLike) -> np.ndarray:
    """TUM trajectory lines ``timestamp tx ty tz qx qy qz qw`` (``#`` comments) -> [N, 4, 4] camera-to-world."""
    rows = np.loadtxt(_need(pathlib.Path(path), "trajectory file"), comments="#", ndmin=2)
    if rows.shape[1] != 8:
        raise ValueError(f"{path}: TUM lines have 8 columns, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :3] = _quat_xyzw_to_mat(rows[:, 4:8])
    poses[:, :3, 3] = rows[:, 1:4]
    return poses


def read_pose_rows(path: PathLike) -> np.ndarray:
    """One camera-to-world pose per line, 12 (3x4) or 16 (4x4) numbers row-major -> [N, 4, 4]."""
    rows = np.loadtxt(_need(pathlib.Path(path), "pose file"), ndmin=2)
    if rows.shape[1] not in (12, 16):
        raise ValueError(f"{path}: pose lines have 12 or 16 numbers, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :] = rows[:, :12].reshape(-1, 3, 4)
    return poses


def _read_matrix_blocks(path: pathlib.Path) -> np.ndarray:
    """NRGBD ``poses.txt``: 4 lines per 4x4 matrix (a ``nan`` block = unknown, read as identity)."""
    lines = [ln for ln in _need(path, "pose file").read_text().splitlines() if ln.strip()]
    blocks = []
    for i in range(0, len(lines) - 3, 4):
        block = np.array([[float(v) for v in ln.split()] for ln in lines[i : i + 4]])
        blocks.append(np.eye(4) if np.isnan(block).any() else block)
    return np.stack(blocks)


# ----------------------------------------------------------------------------- images


def eval_image_size(width: int, height: int, long_side: int = 518) -> tuple[int, int]:
    """(W, H) the eval loader gives an image: long side -> 518, each side floored to a multiple of 14.

    ``w' = round(w * 518 / max(w, h))`` (same for h), then ``w'' = 14 * floor(w' / 14)``.
    """
    scale = long_side / max(width, height)
    w1, h1 = (int(round(v * scale)) for v in (width, height))
    return max(_PATCH, w1 // _PATCH * _PATCH), max(_PATCH, h1 // _PATCH * _PATCH)


def load_eval_images(paths: Sequence[PathLike], long_side: int = 518) -> np.ndarray:
    """Frames for evaluation: [S, H, W, 3] float32 in [0, 1] (rules in the module docstring)."""
    frames = []
    for path in paths:
        img = _open_rgb(pathlib.Path(path))
        scale = long_side / max(img.size)
        size1 = tuple(int(round(v * scale)) for v in img.size)
        resample = Image.Resampling.LANCZOS if max(img.size) > long_side else Image.Resampling.BICUBIC
        img = img.resize(size1, resample)
        size2 = eval_image_size(*size1, long_side=long_side)
        if size2 != img.size:
            img = img.resize(size2, Image.Resampling.LANCZOS)
        frames.append(np.asarray(img, dtype=np.float32) / 255.0)
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"a sequence's frames must share a size, got {sorted(shapes)}")
    return np.stack(frames)


# ----------------------------------------------------------------------------- benchmarks


def _sintel(root: pathlib.Path) -> Iterator[SequenceData]:
    for seq in SINTEL_SEQUENCES:
        yield SequenceData(
            seq,
            _files(root / "training" / "final" / seq, "*.png", "Sintel image"),
            _files(root / "training" / "depth" / seq, "*.dpt", "Sintel depth"),
            read_sintel_dpt,
        )


def _bonn(root: pathlib.Path) -> Iterator[SequenceData]:
    for seq in BONN_SEQUENCES:
        base = root / "rgbd_bonn_dataset" / f"rgbd_bonn_{seq}"
        yield SequenceData(
            seq,
            _files(base / "rgb_110", "*.png", "Bonn image"),
            _files(base / "depth_110", "*.png", "Bonn depth"),
            lambda p: read_depth_png(p, 5000.0),
        )


def _kitti(root: pathlib.Path) -> Iterator[SequenceData]:
    base = root / "depth_selection" / "val_selection_cropped"
    for seq in _subdirs(base / "image_gathered"):
        yield SequenceData(
            seq,
            _files(base / "image_gathered" / seq, "*.png", "KITTI image"),
            _files(base / "groundtruth_depth_gathered" / seq, "*.png", "KITTI depth"),
            lambda p: read_depth_png(p, 256.0),
        )


def _with_poses(name: str, images: list, poses: np.ndarray, source: pathlib.Path) -> SequenceData:
    """A pose sequence, checking one ground-truth pose per frame."""
    if len(poses) != len(images):
        raise ValueError(f"{source} holds {len(poses)} poses for {len(images)} frames")
    return SequenceData(name, images, poses_c2w=poses)


def _tum(root: pathlib.Path) -> Iterator[SequenceData]:
    for seq in _subdirs(root):
        gt = root / seq / "groundtruth_90.txt"
        yield _with_poses(seq, _files(root / seq / "rgb_90", "*", "TUM image"), read_tum_trajectory(gt), gt)


def _scannet(root: pathlib.Path) -> Iterator[SequenceData]:
    for seq in _subdirs(root):
        gt = root / seq / "pose_90.txt"
        yield _with_poses(seq, _files(root / seq / "color_90", "*.jpg", "ScanNet image"), read_pose_rows(gt), gt)


SEVEN_SCENES_K = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
NRGBD_K = np.array([[554.2562584220408, 0, 320], [0, 554.2562584220408, 240], [0, 0, 1]])


def _seven_scenes(root: pathlib.Path, kf_every: int = 200) -> Iterator[SequenceData]:
    for scene in _subdirs(root):
        split = _need(root / scene / "TestSplit.txt", "7-Scenes split file")
        for line in split.read_text().split():
            seq = f"seq-{''.join(filter(str.isdigit, line)).zfill(2)}"
            base = root / scene / seq
            count = len(_files(base, "frame-*.color.png", "7-Scenes image"))
            ids = [f"{i:06d}" for i in range(count)][::kf_every]
            poses = np.stack([np.loadtxt(_need(base / f"frame-{i}.pose.txt", "pose file")) for i in ids])
            yield SequenceData(
                f"{scene}/{seq}",
                [_need(base / f"frame-{i}.color.png", "image") for i in ids],
                [_need(base / f"frame-{i}.depth.proj.png", "depth file") for i in ids],
                lambda p: read_depth_png(p, 1000.0, max_valid=10.0),
                poses,
                SEVEN_SCENES_K,
            )


def _nrgbd(root: pathlib.Path, kf_every: int = 500) -> Iterator[SequenceData]:
    for scene in _subdirs(root):
        base = root / scene
        count = len(_files(base / "images", "img*.png", "NRGBD image"))
        ids = list(range(count))[:: max(1, min(kf_every, count // 2))]
        poses = _read_matrix_blocks(base / "poses.txt")
        if len(poses) < count:
            raise ValueError(f"{base / 'poses.txt'} holds {len(poses)} poses for {count} frames")
        yield SequenceData(
            scene,
            [_need(base / "images" / f"img{i}.png", "image") for i in ids],
            [_need(base / "depth" / f"depth{i}.png", "depth file") for i in ids],
            lambda p: read_depth_png(p, 1000.0, max_valid=10.0),
            poses[ids] @ _GL_TO_CV,
            NRGBD_K,
        )


@dataclasses.dataclass(frozen=True)
class Benchmark:
    """A benchmark: its task, reader and the reference's metric options for it."""

    name: str
    task: str  # "depth", "pose" or "recon"
    reader: Callable[[pathlib.Path], Iterator[SequenceData]]
    depth_options: dict = dataclasses.field(default_factory=dict)


BENCHMARKS = {
    "sintel": Benchmark("sintel", "depth", _sintel, dict(max_depth=70.0, post_clip_max=70.0)),
    "bonn": Benchmark("bonn", "depth", _bonn, dict(max_depth=70.0)),
    "kitti": Benchmark("kitti", "depth", _kitti, dict(max_depth=None)),
    "tum": Benchmark("tum", "pose", _tum),
    "scannet": Benchmark("scannet", "pose", _scannet),
    "7scenes": Benchmark("7scenes", "recon", _seven_scenes),
    "nrgbd": Benchmark("nrgbd", "recon", _nrgbd),
}


def iter_sequences(name: str, root: PathLike) -> Iterator[SequenceData]:
    """The sequences of benchmark ``name`` under ``root``, one at a time (see ``BENCHMARKS``)."""
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; expected one of {sorted(BENCHMARKS)}")
    return BENCHMARKS[name].reader(_need(pathlib.Path(root), "data root"))
