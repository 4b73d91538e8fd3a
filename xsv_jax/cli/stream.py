"""``xsv-stream``: stream a folder of images or a video through the model, frame by frame.

Usage::

    xsv-stream [INPUT] [--out DIR] [--checkpoint PATH] [--cache-policy xstream] ...

INPUT is a folder of images (sorted by name), an image, or a video / animated image. Without
INPUT the built-in synthetic scene is streamed. Without ``--checkpoint`` a small built-in
model with random weights is used (its geometry is meaningless; the run shows the pipeline,
the latency and the cache). Writes into DIR (default ``./xsv_out``):

* ``predictions.npz``: ``images [S,H,W,3]``, ``pose_enc [S,9]``, ``extrinsic [S,3,4]``,
  ``intrinsic [S,3,3]``, ``depth [S,H,W,1]``, ``depth_conf [S,H,W]``, ``world_points [S,H,W,3]``,
  ``world_points_conf [S,H,W]``, ``cache_len [S]``, ``latency_ms [S]``;
* ``points.ply``: the confidence-filtered coloured point cloud (binary little endian);
* ``summary.json``: the run's settings, timings, cache memory and outputs.

Errors a user can cause (missing input, empty folder, unreadable image, bad checkpoint, bad
settings) print one line on stderr and exit with code 2.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
import warnings
from typing import Optional

import numpy as np

from xsv_jax.policies import policy_names
from xsv_jax.quant import QUANT_MODES
from xsv_jax.cli import cache_config
from xsv_jax.config import ModelConfig
from xsv_jax.model import random_params
from xsv_jax.stream import cache_bytes_in_use, format_bytes

PROG = "xsv-stream"
DEFAULT_SIZE_CHECKPOINT = 518
DEFAULT_SIZE_DEMO = 112
DEFAULT_SCENE_FRAMES = 8
OUTPUT_KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
RANDOM_WARNING = ("WARNING: no --checkpoint given: the model has RANDOM weights, so depth, points and "
                  "cameras are meaningless (this run shows the pipeline, the latency and the cache).")


class UsageError(Exception):
    """A problem with the user's input or settings: reported in one line, exit code 2."""


# ----------------------------------------------------------------------------- arguments


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``xsv-stream``."""
    p = argparse.ArgumentParser(prog=PROG, description=(
        "Stream images or a video through StreamVGGT with XStreamVGGT's bounded KV cache; write "
        "per-frame predictions (.npz), a point cloud (.ply) and summary.json."))
    p.add_argument("input", nargs="?", help="folder of images, an image, or a video file "
                   "(default: the built-in synthetic scene)")
    p.add_argument("--out", default="xsv_out", help="output directory (default: ./xsv_out)")
    p.add_argument("--checkpoint", help="converted directory (xsv-convert) or a .pth / .safetensors checkpoint")
    p.add_argument("--config", help="architecture JSON (ModelConfig or reference schema); without "
                   "--checkpoint: a random model of that architecture")
    p.add_argument("--size", type=int, help=f"target width, a multiple of 14 (default {DEFAULT_SIZE_CHECKPOINT} "
                   f"with a checkpoint, {DEFAULT_SIZE_DEMO} for the random model)")
    p.add_argument("--frames", type=int, help=f"use at most this many frames (synthetic scene: "
                   f"default {DEFAULT_SCENE_FRAMES})")
    p.add_argument("--stride", type=int, default=1, help="keep every n-th frame of a folder or video")
    p.add_argument("--no-frame-cap", action="store_true", help="without --frames, read every frame of a "
                   "folder or video (default: at most xsv_jax.images.DEFAULT_FRAME_CAP, with a warning)")
    g = p.add_argument_group("KV cache (xsv_jax.CacheConfig)")
    g.add_argument("--cache-policy", default="xstream", choices=policy_names())
    g.add_argument("--max-tokens", type=int, default=2048, help="token budget per cached attention")
    g.add_argument("--pool-size", type=int, default=16, help="query pooling for the pruning scores")
    g.add_argument("--quant", default="auto", choices=("auto", *QUANT_MODES, "none"),
                   help="cache quantization (auto: KCVT for xstream, none otherwise)")
    g.add_argument("--bits", type=int, default=4, choices=(2, 4))
    g.add_argument("--group-size", type=int, default=64)
    o = p.add_argument_group("point cloud")
    o.add_argument("--conf-percentile", type=float, default=50.0,
                   help="keep points whose world_points_conf is at or above this percentile (default 50)")
    o.add_argument("--max-points", type=int, default=1_000_000, help="subsample to at most this many (0: all)")
    p.add_argument("--seed", type=int, default=0, help="random weights and point subsampling")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


# ----------------------------------------------------------------------------- model and input


def load_model(checkpoint: Optional[str], config_path: Optional[str], seed: int = 0):
    """``(params, config, info)``: a checkpoint, or a random model (built-in tiny or ``config_path``)."""
    import xsv_jax

    arch = None
    if config_path:
        try:
            arch = xsv_jax.ModelConfig.from_json_file(config_path)
        except Exception as err:  # noqa: BLE001 - a wrong file or schema, reported in one line
            raise UsageError(f"cannot read --config {config_path}: {_one_line(err)}") from err
    if checkpoint:
        path = pathlib.Path(checkpoint)
        if not path.exists():
            raise UsageError(f"checkpoint not found: {path}")
        try:
            params, config = xsv_jax.load_pretrained(path, config=arch, skip=("track_head",))
        except Exception as err:  # noqa: BLE001 - any failure to read it is the checkpoint's
            raise UsageError(f"cannot load checkpoint {path}: {_one_line(err)}") from err
        return params, config, {"weights": str(path), "random": False}
    config = (arch or ModelConfig.tiny()).replace(track_head=None)
    info = {"weights": "random", "random": True, "architecture": config_path or "built-in tiny"}
    return random_params(config, seed), config, info


def scene_hw(width: int) -> tuple[int, int]:
    """(H, W) of the synthetic scene at target width ``width`` (4:3, multiples of 14)."""
    return max(14, int(round(width * 0.75 / 14)) * 14), width


def load_input(path: Optional[str], size: int, frames: Optional[int], stride: int,
               frame_cap: bool = True):
    """``(images [S,H,W,3], source info, ground truth or None)``.

    Without ``frames`` a folder or video gives at most ``xsv_jax.images.DEFAULT_FRAME_CAP``
    frames (with a warning) unless ``frame_cap`` is False.
    """
    from xsv_jax import images as image_utils

    if size <= 0 or size % 14:
        raise UsageError(f"--size must be a positive multiple of 14 (the patch size), got {size}")
    if stride < 1 or (frames is not None and frames < 1):
        raise UsageError("--stride and --frames must be >= 1")
    cap = image_utils.DEFAULT_FRAME_CAP if frame_cap else None
    if path is None:
        from xsv_jax.scene import synthetic_scene

        scene = synthetic_scene(num_frames=frames or DEFAULT_SCENE_FRAMES, image_hw=scene_hw(size))
        return scene["images"], {"kind": "synthetic_scene", "path": None}, scene
    src = pathlib.Path(path)
    if not src.exists():
        raise UsageError(f"input not found: {src}")
    if src.is_dir():
        files = image_utils.list_image_files(src)[::stride]
        if frames is None and cap is not None and len(files) > cap:
            warnings.warn(f"{src} has {len(files)} frames; using the first {cap} "
                          f"(--frames N or --no-frame-cap to change)", stacklevel=2)
            files = files[:cap]
        files = files[:frames]
        return image_utils.load_and_preprocess_images(files, mode="crop", target=size), \
            {"kind": "image_folder", "path": str(src), "files": [f.name for f in files]}, None
    suffix = src.suffix.lower()
    if suffix in image_utils.IMAGE_EXTENSIONS and suffix not in (".png", ".webp", ".tif", ".tiff"):
        return image_utils.load_and_preprocess_images([src], mode="crop", target=size), \
            {"kind": "image", "path": str(src)}, None
    video = image_utils.read_video_frames(src, mode="crop", target=size, stride=stride, max_frames=frames,
                                          frame_cap=cap)
    return video, {"kind": "video", "path": str(src)}, None


# ----------------------------------------------------------------------------- streaming


def stream_frames(params, config, cache, images: np.ndarray, *, progress: bool = True):
    """Streams ``images`` [S,H,W,3] one ``stream_step`` at a time.

    Returns ``(outputs, latency_ms [S], state)``; ``outputs`` holds numpy ``pose_enc [S,9]``,
    ``depth``, ``depth_conf``, ``world_points``, ``world_points_conf`` and ``cache_len [S]``.
    The first latency includes the one-off jit compile.
    """
    import jax
    from tqdm import tqdm

    import xsv_jax

    s, h, w, _ = images.shape
    state = xsv_jax.init_state(config, cache, image_hw=(h, w),
                               max_frames=s if cache.policy == "unbounded" else None)
    rows = {k: [] for k in OUTPUT_KEYS + ("cache_len",)}
    latency = []
    bar = tqdm(total=s, unit="frame", desc=PROG, disable=not progress, file=sys.stderr)
    for i in range(s):
        t0 = time.perf_counter()
        state, out = xsv_jax.stream_step(params, state, images[i], config=config, cache=cache)
        out = jax.block_until_ready(out)
        latency.append(1e3 * (time.perf_counter() - t0))
        out = jax.device_get(out)
        for k in OUTPUT_KEYS:
            rows[k].append(np.asarray(out[k])[0])
        rows["cache_len"].append(int(out["cache_len"]))
        used = cache_bytes_in_use(state)["total"]
        bar.set_postfix_str(f"{latency[-1]:.0f} ms{' (compile)' if i == 0 else ''}, cache "
                            f"{rows['cache_len'][-1]} tok / {format_bytes(used)}")
        bar.update(1)
    bar.close()
    outputs = {k: np.stack(v) for k, v in rows.items() if k != "cache_len"}
    outputs["cache_len"] = np.asarray(rows["cache_len"], np.int32)
    return outputs, np.asarray(latency), state


def cameras(pose_enc: np.ndarray, image_hw) -> tuple[np.ndarray, np.ndarray]:
    """``(extrinsic [S,3,4], intrinsic [S,3,3])`` numpy from the pose encodings."""
    from xsv_jax.geometry import pose_encoding_to_extri_intri

    extr, intr = pose_encoding_to_extri_intri(pose_enc, tuple(int(x) for x in image_hw))
    return np.asarray(extr, np.float32), np.asarray(intr, np.float32)


def timing_summary(latency_ms: np.ndarray) -> dict:
    """First frame (with compile) and steady-state statistics of per-frame latencies."""
    first = float(latency_ms[0])
    rest = latency_ms[1:]
    steady = float(np.median(rest)) if rest.size else float("nan")
    return {
        "first_frame_s": first / 1e3,
        "compile_s_estimate": (first - steady) / 1e3 if rest.size else None,
        "steady_ms_mean": float(rest.mean()) if rest.size else None,
        "steady_ms_median": steady if rest.size else None,
        "steady_fps": 1e3 / float(rest.mean()) if rest.size else None,
        "latency_ms": [round(float(x), 3) for x in latency_ms],
    }


# ----------------------------------------------------------------------------- point cloud


def check_percentile(percentile: float) -> None:
    """Raises UsageError unless ``0 <= percentile < 100`` (100 would keep no point)."""
    if not 0.0 <= percentile < 100.0:
        raise UsageError(f"--conf-percentile must be in [0, 100), got {percentile}")


def point_cloud(points: np.ndarray, conf: np.ndarray, images: np.ndarray, percentile: float,
                max_points: int = 0, seed: int = 0):
    """Confidence-filtered points and colours.

    Keeps finite points whose confidence is at or above the ``percentile``-th percentile of
    ``conf`` and subsamples to ``max_points`` (0: no limit). Returns ``(xyz [M,3] float32,
    rgb [M,3] uint8, threshold)``.
    """
    check_percentile(percentile)
    xyz = points.reshape(-1, 3)
    c = conf.reshape(-1)
    ok = np.isfinite(xyz).all(axis=1) & np.isfinite(c)
    threshold = float(np.percentile(c[ok], percentile)) if ok.any() else float("nan")
    keep = np.flatnonzero(ok & (c >= threshold))
    if max_points and keep.size > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(keep, max_points, replace=False))
    rgb = np.clip(np.round(images.reshape(-1, 3)[keep] * 255.0), 0, 255).astype(np.uint8)
    return xyz[keep].astype(np.float32), rgb, threshold


def write_ply(path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Writes a binary little-endian PLY of ``x y z`` float and ``red green blue`` uchar vertices."""
    vertex = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, name in enumerate("xyz"):
        vertex[name] = xyz[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        vertex[name] = rgb[:, i]
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by xsv-stream\n"
              f"element vertex {len(xyz)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())


# ----------------------------------------------------------------------------- ground truth


def _rotation_angle_deg(r: np.ndarray) -> np.ndarray:
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def compare_with_ground_truth(outputs: dict, extrinsic: np.ndarray, scene: dict) -> dict:
    """Scale-aligned errors against the synthetic scene (one scale per sequence).

    ``depth_abs_rel`` and ``depth_delta1`` (share with max ratio < 1.25) after median scaling;
    ``points_rel_err``: mean point distance / median GT distance from the first camera, after
    median-norm scaling; ``rotation_err_deg``: mean angle of R_pred R_gt^T;
    ``center_err_rel``: mean camera-centre error after a least-squares scale, over the GT path's
    mean distance from the first camera.
    """
    pred_d = outputs["depth"][..., 0].astype(np.float64)
    gt_d = scene["depth"].astype(np.float64)
    s = np.median(gt_d) / max(np.median(pred_d), 1e-12)
    ratio = np.maximum(s * pred_d / gt_d, gt_d / np.maximum(s * pred_d, 1e-12))
    pts, gt_pts = outputs["world_points"].astype(np.float64), scene["points"].astype(np.float64)
    gt_norm = np.linalg.norm(gt_pts, axis=-1)
    sp = np.median(gt_norm) / max(np.median(np.linalg.norm(pts, axis=-1)), 1e-12)
    rot = extrinsic[:, :, :3].astype(np.float64)
    gt_rot = scene["extrinsic"][:, :, :3].astype(np.float64)
    centers = -np.einsum("sji,sj->si", rot, extrinsic[:, :, 3])
    gt_centers = -np.einsum("sji,sj->si", gt_rot, scene["extrinsic"][:, :, 3].astype(np.float64))
    sc = float(np.sum(centers * gt_centers) / max(np.sum(centers * centers), 1e-12))
    path = float(np.mean(np.linalg.norm(gt_centers, axis=-1)))
    return {
        "depth_abs_rel": float(np.mean(np.abs(s * pred_d - gt_d) / gt_d)),
        "depth_delta1": float(np.mean(ratio < 1.25)),
        "points_rel_err": float(np.mean(np.linalg.norm(sp * pts - gt_pts, axis=-1)) / np.median(gt_norm)),
        "rotation_err_deg": float(np.mean(_rotation_angle_deg(rot @ np.swapaxes(gt_rot, 1, 2)))),
        "center_err_rel": float(np.mean(np.linalg.norm(sc * centers - gt_centers, axis=-1)) / max(path, 1e-12)),
        "note": "one scale per sequence (median depth / median point norm / least-squares centres)",
    }


# ----------------------------------------------------------------------------- main


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def run(args: argparse.Namespace) -> dict:
    """Runs one ``xsv-stream`` invocation from parsed arguments; returns the summary."""
    import jax

    import xsv_jax

    check_percentile(args.conf_percentile)  # before any work, so a bad value writes nothing
    if args.max_points < 0:
        raise UsageError(f"--max-points must be >= 0 (0: all), got {args.max_points}")
    cache = cache_config(args.cache_policy, args.max_tokens, args.pool_size, args.quant, args.bits, args.group_size)
    size = args.size or (DEFAULT_SIZE_CHECKPOINT if args.checkpoint else DEFAULT_SIZE_DEMO)
    images, source, scene = load_input(args.input, size, args.frames, args.stride,
                                       frame_cap=not args.no_frame_cap)
    s, h, w, _ = images.shape
    print(f"{PROG}: {s} frames of {h}x{w} from {source['kind']}{' ' + source['path'] if source['path'] else ''}")
    params, config, model_info = load_model(args.checkpoint, args.config, args.seed)
    if model_info["random"]:
        print(RANDOM_WARNING)
    n_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
    print(f"model: {model_info['weights']} ({n_params / 1e6:.1f} M params), {config.tokens_per_frame((h, w))} "
          f"tokens per frame; cache {cache.policy}, max_tokens {cache.max_tokens}, quant {cache.quant}")

    outputs, latency, state = stream_frames(params, config, cache, images, progress=not args.no_progress)
    extrinsic, intrinsic = cameras(outputs["pose_enc"], (h, w))
    timings = timing_summary(latency)
    print(f"first frame {timings['first_frame_s']:.2f} s (includes the jit compile)"
          + (f"; then {timings['steady_ms_mean']:.1f} ms per frame ({timings['steady_fps']:.1f} fps)"
             if timings["steady_ms_mean"] is not None else ""))
    print(xsv_jax.memory_summary(state))
    in_use = cache_bytes_in_use(state)
    print(f"  in use after {s} frames: {format_bytes(in_use['total'])} ({int(outputs['cache_len'][-1])} "
          f"global tokens per layer)")

    out_dir = pathlib.Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    np.savez(out_dir / "predictions.npz", images=images.astype(np.float32), extrinsic=extrinsic,
             intrinsic=intrinsic, latency_ms=latency.astype(np.float32), **outputs)
    xyz, rgb, threshold = point_cloud(outputs["world_points"], outputs["world_points_conf"], images,
                                      args.conf_percentile, args.max_points, args.seed)
    write_ply(out_dir / "points.ply", xyz, rgb)
    summary = {
        "input": source, "frames": s, "image_hw": [h, w], "model": dict(model_info, num_params=n_params),
        "tokens_per_frame": config.tokens_per_frame((h, w)),
        "cache": {"policy": cache.policy, "max_tokens": cache.max_tokens, "pool_size": cache.pool_size,
                  "quant": cache.quant, "bits": cache.bits, "group_size": cache.group_size},
        "timings": timings,
        "cache_bytes_allocated": xsv_jax.cache_nbytes(state), "cache_bytes_in_use": in_use,
        "cache_len": outputs["cache_len"].tolist(),
        "point_cloud": {"points": int(len(xyz)), "conf_percentile": args.conf_percentile,
                        "conf_threshold": threshold, "max_points": args.max_points},
        "files": {"predictions": "predictions.npz", "point_cloud": "points.ply", "summary": "summary.json"},
    }
    if scene is not None and not model_info["random"]:
        summary["ground_truth"] = compare_with_ground_truth(outputs, extrinsic, scene)
        print("vs ground truth: " + ", ".join(f"{k} {v:.3f}" for k, v in summary["ground_truth"].items()
                                              if isinstance(v, float)))
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {out_dir / 'predictions.npz'}, {out_dir / 'points.ply'} ({len(xyz)} points), "
          f"{out_dir / 'summary.json'}")
    return summary


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one ``xsv-stream: warning: ...`` line on stderr (no source location)."""
    print(f"{PROG}: warning: {_one_line(message)}", file=sys.stderr)


def main(argv=None) -> int:
    """Entry point of ``xsv-stream``; returns the exit code (0 ok, 2 user error)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse: --help (0) or a usage error (2)
        return int(exit_.code or 0)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            run(args)
    except UsageError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError, ValueError, ImportError) as err:
        print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
