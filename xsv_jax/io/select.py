"""Which points and pixels the exports keep, and per-frame depth / confidence as 16-bit PNG.

:class:`PointSelection` is a view of a store's chunks for :mod:`xsv_jax.io.pointcloud` (the
point cloud, the GLB and the COLMAP points) and :func:`write_depth_pngs`:

* ``points_from="points"`` takes the point map the model predicted (``world_points`` with
  ``world_points_conf``); ``"depth"`` unprojects the depth map with the predicted camera
  (``X = [R | t]^-1 (d K^-1 [u, v, 1])``, :func:`xsv_jax.geometry.unproject_depth_map_to_point_map_np`,
  with the store's ``extrinsic`` / ``intrinsic``) and uses ``depth_conf``;
* ``masks`` drops background pixels, by the colour of the model's input frame:
  ``black`` (R + G + B < 16 of 765, as VGGT's demo), ``white`` (every channel > 240, as VGGT's
  demo) and ``sky`` (a colour heuristic, no segmentation network: bright bluish or bright
  low-saturation pixels, kept as sky only in regions that touch the frame's top edge);
* ``frame_percentile``: each frame keeps only its points at or above that percentile of its own
  confidences (after the masks), so a frame of low confidence everywhere still contributes its
  best points, as the live view does.

A dropped pixel gets a NaN confidence, which every consumer treats as "not kept".
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Optional, Sequence

import numpy as np

__all__ = ["MASKS", "POINT_SOURCES", "PointSelection", "background_mask", "sky_mask", "write_depth_pngs"]

MASKS = ("sky", "black", "white")
POINT_SOURCES = ("points", "depth")
_BLACK_SUM = 16
_WHITE_MIN = 240


def sky_mask(images: np.ndarray) -> np.ndarray:
    """Sky pixels of uint8 frames ``[n, H, W, 3]`` -> bool ``[n, H, W]`` (a heuristic).

    A pixel is a sky candidate when it is bright (max channel > 0.45) and either bluish
    (blue the largest channel, at least 0.05 above red) or a bright grey (saturation < 0.12,
    max channel > 0.75: an overcast sky); the candidates kept are the connected regions that
    touch the top row of the frame.
    """
    from scipy import ndimage

    rgb = np.asarray(images, np.float32) / 255.0
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    vmax, vmin = rgb.max(-1), rgb.min(-1)
    sat = (vmax - vmin) / np.maximum(vmax, 1e-6)
    cand = (vmax > 0.45) & (((b >= r) & (b >= g) & (b - r > 0.05)) | ((sat < 0.12) & (vmax > 0.75)))
    out = np.zeros(cand.shape, bool)
    for i in range(len(cand)):
        labels, _ = ndimage.label(cand[i])
        top = np.unique(labels[0][labels[0] > 0])
        out[i] = np.isin(labels, top)
    return out


def background_mask(images: np.ndarray, masks: Sequence[str]) -> np.ndarray:
    """Pixels of uint8 frames ``[n, H, W, 3]`` that any of ``masks`` (from :data:`MASKS`) drops."""
    images = np.asarray(images)
    out = np.zeros(images.shape[:-1], bool)
    for name in masks:
        if name == "black":
            out |= images.astype(np.int32).sum(-1) < _BLACK_SUM
        elif name == "white":
            out |= (images > _WHITE_MIN).all(-1)
        elif name == "sky":
            out |= sky_mask(images)
        else:
            raise ValueError(f"unknown mask {name!r} (choose from {', '.join(MASKS)})")
    return out


@dataclasses.dataclass(frozen=True)
class PointSelection:
    """A view of the store's chunks: the points, their confidence (NaN: dropped) and colours.

    Attributes:
        points_from: ``"points"`` (the predicted point map) or ``"depth"`` (depth + camera).
        masks: background masks from :data:`MASKS`.
        frame_percentile: keep each frame's points at or above this percentile of its own
            confidences (None: no per-frame filter).
    """

    points_from: str = "points"
    masks: tuple = ()
    frame_percentile: Optional[float] = None

    def __post_init__(self):
        if self.points_from not in POINT_SOURCES:
            raise ValueError(f"--points-from must be one of {', '.join(POINT_SOURCES)}, got {self.points_from!r}")
        bad = [m for m in self.masks if m not in MASKS]
        if bad:
            raise ValueError(f"--mask: unknown {', '.join(bad)} (choose from {', '.join(MASKS)})")
        if self.frame_percentile is not None and not 0.0 <= self.frame_percentile < 100.0:
            raise ValueError(f"the per-frame confidence percentile must be in [0, 100), got {self.frame_percentile}")

    @property
    def is_identity(self) -> bool:
        """True when the view is the stored point map unchanged."""
        return self.points_from == "points" and not self.masks and self.frame_percentile is None

    @property
    def keys(self) -> tuple:
        """The store's arrays the view reads."""
        if self.points_from == "depth":
            return ("depth", "depth_conf", "extrinsic", "intrinsic", "images")
        return ("world_points", "world_points_conf", "images")

    def keep(self, conf: np.ndarray, images: np.ndarray) -> np.ndarray:
        """Per pixel ``[n, H, W]``: kept by the masks and the per-frame filter (and finite)."""
        conf = np.asarray(conf, np.float64)
        keep = np.isfinite(conf)
        if self.masks:
            keep &= ~background_mask(images, self.masks)
        if self.frame_percentile is not None:
            for i in range(len(conf)):
                vals = conf[i][keep[i]]
                if vals.size:
                    keep[i] &= conf[i] >= np.percentile(vals, self.frame_percentile)
        return keep

    def points(self, arrays: dict) -> tuple[np.ndarray, np.ndarray]:
        """``(xyz [n, H, W, 3] float32, conf [n, H, W] float32)`` of a chunk, before masking."""
        if self.points_from == "depth":
            from xsv_jax.geometry import unproject_depth_map_to_point_map_np

            xyz = unproject_depth_map_to_point_map_np(arrays["depth"], arrays["extrinsic"], arrays["intrinsic"])
            return xyz.astype(np.float32), np.asarray(arrays["depth_conf"], np.float32)
        return np.asarray(arrays["world_points"]), np.asarray(arrays["world_points_conf"], np.float32)

    def __call__(self, arrays: dict) -> dict:
        xyz, conf = self.points(arrays)
        conf = np.where(self.keep(conf, arrays["images"]), conf, np.float32(np.nan)).astype(np.float32)
        return {"world_points": xyz, "world_points_conf": conf, "images": arrays["images"]}


def write_depth_pngs(
    store, out_dir, selection: Optional[PointSelection] = None, names: Optional[Sequence[str]] = None
) -> dict:
    """Per-frame depth and confidence of a store as 16-bit greyscale PNG, with a JSON sidecar.

    Writes ``out_dir/depth/<name>.png`` and ``out_dir/depth_conf/<name>.png`` (``<name>``:
    ``frame_NNNNNN`` by source frame index, or ``names[i]`` for the i-th frame of the store) and
    ``out_dir/depth/depth.json``. One scale per run and array: ``depth = value * depth_scale``
    and ``conf = value * conf_scale``, the scales chosen so that the run's largest finite value
    is 65535; 0 means no value (non-finite, or dropped by ``selection``'s masks or per-frame
    confidence filter, which apply here as in the point cloud). Reads the store twice, one chunk
    at a time. Returns the sidecar's content.
    """
    from PIL import Image

    from xsv_jax.io.safe_files import atomic_write, create_new, ensure_dir
    from xsv_jax.io.store import iter_chunks

    selection = selection or PointSelection()
    view = dataclasses.replace(selection, points_from="depth")  # the keep mask judges depth_conf
    keys = ("frame_index", "depth", "depth_conf", "images")
    out_dir = pathlib.Path(out_dir)

    def kept(arrays):
        d = np.asarray(arrays["depth"], np.float64)[..., 0]
        c = np.asarray(arrays["depth_conf"], np.float64)
        keep = view.keep(c, arrays["images"]) & np.isfinite(d) & (d > 0)
        return d, c, keep

    dmax = cmax = 0.0
    for arrays in iter_chunks(store, keys):
        d, c, keep = kept(arrays)
        if keep.any():
            dmax, cmax = max(dmax, float(d[keep].max())), max(cmax, float(c[keep].max()))
    d_scale = dmax / 65535.0 if dmax > 0 else 1.0
    c_scale = cmax / 65535.0 if cmax > 0 else 1.0
    ensure_dir(out_dir / "depth")
    ensure_dir(out_dir / "depth_conf")
    files, position = [], 0
    for arrays in iter_chunks(store, keys):
        d, c, keep = kept(arrays)
        for i in range(len(d)):
            name = names[position] if names is not None else f"frame_{int(arrays['frame_index'][i]):06d}"
            position += 1
            for folder, values, scale in (("depth", d[i], d_scale), ("depth_conf", c[i], c_scale)):
                q = np.where(keep[i], np.clip(np.round(np.where(keep[i], values, 0) / scale), 1, 65535), 0)
                with create_new(out_dir / folder / f"{name}.png", "wb") as f:  # never through a symlink
                    Image.fromarray(q.astype(np.uint16)).save(f, format="PNG")
            files.append({"frame_index": int(arrays["frame_index"][i]), "file": f"{name}.png"})
    sidecar = {
        "format": "16-bit greyscale PNG per frame: depth/<file> and depth_conf/<file>",
        "depth_scale": d_scale,
        "conf_scale": c_scale,
        "decode": "depth = value * depth_scale, conf = value * conf_scale; value 0: no depth (non-finite, "
        "or dropped by the masks / per-frame confidence filter)",
        "depth_unit": "the model's depth, in the scene's units (the camera's z distance)",
        "masks": list(selection.masks),
        "frame_conf_percentile": selection.frame_percentile,
        "frames": files,
    }
    text = json.dumps(sidecar, indent=1)
    atomic_write(out_dir / "depth" / "depth.json", lambda f: f.write(text), mode="w")
    return sidecar
