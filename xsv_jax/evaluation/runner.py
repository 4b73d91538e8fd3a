"""Run a benchmark sequence by sequence and write the reference's result files plus a table.

Each task holds one sequence in memory at a time: its frames are loaded, the predictor
streams them, the predictions go to disk, the metrics are kept and the arrays dropped.

Protocols (as the reference scripts):

* ``video-depth``: the whole sequence is streamed; each predicted depth map is resized to the
  ground truth's size (:func:`~xsv_jax.evaluation.resize.resize_cubic`), then one
  :func:`depth_metrics` call per sequence (``align``, default ``"scale"``, and the benchmark's
  ``max_depth`` / clipping). Mean = valid-pixel weighted average over sequences.
  Writes ``<seq>/frame_NNNN.npy`` and ``result_<align>.json`` (the reference's keys).
* ``mono-depth``: every frame streamed alone, median-aligned per frame; mean weighted by valid
  pixels over all frames; writes ``metric.json``.
* ``pose``: :func:`pose_metrics` of the predicted camera-to-world poses per sequence; mean
  over sequences; writes ``<seq>/pred_traj.txt`` (TUM lines) and ``result.json``.
* ``recon``: ground-truth points from the ground-truth depth (nearest-resized to the
  prediction's size, intrinsics scaled) and poses; both clouds cut to the central 224 x 224
  pixels of each frame and to valid ground truth; the prediction aligned by Sim(3) Umeyama
  on corresponding pixels and then point-to-point ICP (threshold 0.1); :func:`recon_metrics`;
  mean over sequences; writes ``<seq>.npz`` and ``result.json``.

Every task also writes ``per_sequence.json``, ``table.md`` (the paper's columns; δ in percent,
as the paper prints it, while the JSON files hold it as a fraction, as the reference's do) and
``run.json`` (what produced the numbers: the model, whether its weights are random, the
cache and the settings, with the mean metrics). Every sequence is found (its files listed and
checked) before the first one is streamed, so a missing one stops the run before any work.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import pathlib
from typing import Callable, Optional

import numpy as np
from tqdm import tqdm

from xsv_jax.evaluation.datasets import BENCHMARKS, SequenceData, iter_sequences, load_eval_images
from xsv_jax.evaluation.metrics_depth import DEPTH_METRIC_KEYS, depth_metrics, weighted_mean_metrics
from xsv_jax.evaluation.metrics_pose import POSE_METRIC_KEYS, pose_metrics
from xsv_jax.evaluation.metrics_recon import RECON_METRIC_KEYS, align_reconstruction, recon_metrics
from xsv_jax.evaluation.resize import resize_cubic

__all__ = ["TASKS", "gt_points", "model_predictor", "oracle_predictor", "run_benchmark"]

TASKS = {"video-depth": "depth", "mono-depth": "depth", "pose": "pose", "recon": "recon"}
#: the reference's names for the depth metrics in its JSON files
REFERENCE_DEPTH_KEYS = {
    "abs_rel": "Abs Rel",
    "sq_rel": "Sq Rel",
    "rmse": "RMSE",
    "log_rmse": "Log RMSE",
    "delta_1.25": "δ < 1.25",
    "delta_1.25^2": "δ < 1.25^2",
    "delta_1.25^3": "δ < 1.25^3",
}
_TABLE_COLUMNS = {
    "depth": (("abs_rel", "Abs Rel ↓"), ("delta_1.25", "δ < 1.25 (%) ↑")),
    "pose": (("ate", "ATE ↓"), ("rpe_trans", "RPE trans ↓"), ("rpe_rot", "RPE rot ↓")),
    "recon": (
        ("acc", "Acc ↓"),
        ("acc_med", "Acc med ↓"),
        ("comp", "Comp ↓"),
        ("comp_med", "Comp med ↓"),
        ("nc", "NC ↑"),
        ("nc_med", "NC med ↑"),
    ),
}
_CROP = 224
#: metrics that table.md prints in percent (the JSON files keep fractions)
PERCENT_METRICS = ("delta_1.25", "delta_1.25^2", "delta_1.25^3")

Predictor = Callable[[SequenceData, np.ndarray], dict]


# ----------------------------------------------------------------------------- predictors


def model_predictor(params, config, cache) -> Predictor:
    """Stream the frames through the model: depth [S, H, W], c2w [S, 4, 4], points [S, H, W, 3]."""
    import jax.numpy as jnp

    from xsv_jax.geometry import closed_form_inverse_se3_np, pose_encoding_to_extri_intri
    from xsv_jax.stream import stream_scan

    def predict(seq: SequenceData, images: np.ndarray) -> dict:
        out = stream_scan(params, jnp.asarray(images), config=config, cache=cache)
        extrinsic, _ = pose_encoding_to_extri_intri(out["pose_enc"], tuple(images.shape[1:3]))
        return {
            "depth": np.asarray(out["depth"][..., 0], dtype=np.float64),
            "c2w": closed_form_inverse_se3_np(np.asarray(extrinsic, dtype=np.float64)),
            "points": np.asarray(out["world_points"], dtype=np.float64),
        }

    return predict


def gt_points(seq: SequenceData, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth world points [S, h, w, 3] and validity [S, h, w] at the prediction's size.

    The depth is resized by nearest neighbour (pixel ``(u, v)`` takes source
    ``(floor(u W / w), floor(v H / h))``) and the intrinsics scaled by ``w / W``, ``h / H``; then
    ``X = c2w (d K^-1 [u, v, 1])``.
    """
    depth = seq.gt_depth()
    height, width = depth.shape[1:]
    h, w = hw
    rows = np.arange(h) * height // h
    cols = np.arange(w) * width // w
    depth = depth[:, rows][:, :, cols]
    k = seq.intrinsic * np.array([[w / width], [h / height], [1.0]])
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones((h, w))], axis=-1)
    cam = depth[..., None] * rays
    world = np.einsum("sij,shwj->shwi", seq.poses_c2w[:, :3, :3], cam) + seq.poses_c2w[:, None, None, :3, 3]
    return world, depth > 0


def oracle_predictor(seq: SequenceData, images: np.ndarray) -> dict:
    """The ground truth as the prediction (checks a data root and the metric pipeline)."""
    out = {}
    if seq.depth_paths is not None:
        out["depth"] = seq.gt_depth()
    if seq.poses_c2w is not None:
        out["c2w"] = seq.poses_c2w
    if seq.intrinsic is not None:
        out["points"] = gt_points(seq, images.shape[1:3])[0]
    return out


# ----------------------------------------------------------------------------- tasks


def _resize_to(pred: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """[S, h, w] predictions resized frame by frame to [S, H, W]."""
    return np.stack([resize_cubic(p, hw) for p in pred])


def _video_depth(seq, images, predict, out_dir, options, align) -> dict:
    pred = predict(seq, images)["depth"]
    (out_dir / seq.name).mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(pred):
        np.save(out_dir / seq.name / f"frame_{i:04d}.npy", frame.astype(np.float32))
    gt = seq.gt_depth()
    return depth_metrics(_resize_to(pred, gt.shape[1:]), gt, align=align, **options)


def _mono_depth(seq, images, predict, out_dir, options, align) -> list:
    (out_dir / seq.name).mkdir(parents=True, exist_ok=True)
    per_frame = []
    for i in range(len(images)):
        one = _frame(seq, i)
        pred = predict(one, images[i : i + 1])["depth"]
        np.save(out_dir / seq.name / f"frame_{i:04d}.npy", pred[0].astype(np.float32))
        gt = one.gt_depth()
        per_frame.append(depth_metrics(_resize_to(pred, gt.shape[1:]), gt, align="median", **options))
    return per_frame


def _frame(seq: SequenceData, i: int) -> SequenceData:
    """Frame ``i`` of a sequence as a one-frame sequence."""
    return dataclasses.replace(
        seq,
        image_paths=seq.image_paths[i : i + 1],
        depth_paths=None if seq.depth_paths is None else seq.depth_paths[i : i + 1],
        poses_c2w=None if seq.poses_c2w is None else seq.poses_c2w[i : i + 1],
    )


def _write_tum(path: pathlib.Path, c2w: np.ndarray) -> None:
    """Camera-to-world poses as TUM lines ``i tx ty tz qx qy qz qw``."""
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()  # x, y, z, w
    rows = np.concatenate([np.arange(len(c2w))[:, None], c2w[:, :3, 3], quat], axis=1)
    np.savetxt(path, rows, fmt="%.8f")


def _pose(seq, images, predict, out_dir, options, align) -> dict:
    c2w = predict(seq, images)["c2w"]
    (out_dir / seq.name).mkdir(parents=True, exist_ok=True)
    _write_tum(out_dir / seq.name / "pred_traj.txt", c2w)
    return pose_metrics(c2w, seq.poses_c2w)


def _central(x: np.ndarray) -> np.ndarray:
    """The central 224 x 224 pixels of [S, H, W, ...] (all of a smaller side)."""
    h, w = x.shape[1:3]
    top, left = max(0, h // 2 - _CROP // 2), max(0, w // 2 - _CROP // 2)
    return x[:, top : top + _CROP, left : left + _CROP]


def _recon(seq, images, predict, out_dir, options, align) -> dict:
    pred = predict(seq, images)["points"]
    gt, valid = gt_points(seq, pred.shape[1:3])
    pred, gt, valid = _central(pred), _central(gt), _central(valid)
    keep = valid & np.all(np.isfinite(pred), axis=-1)
    pred_pts, gt_pts = pred[keep], gt[keep]
    aligned = align_reconstruction(pred_pts, gt_pts, threshold=0.1, umeyama_first=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        out_dir / f"{seq.name.replace('/', '_')}.npz", pred=aligned.astype(np.float32), gt=gt_pts.astype(np.float32)
    )
    return recon_metrics(aligned, gt_pts)


_RUNNERS = {"video-depth": _video_depth, "mono-depth": _mono_depth, "pose": _pose, "recon": _recon}


# ----------------------------------------------------------------------------- results


def markdown_table(task: str, dataset: str, method: str, mean: dict, run_info: Optional[dict] = None) -> str:
    """A one-row Markdown table with the paper's columns for ``task`` (δ in percent, one
    decimal, as the paper; the rest with three decimals), and below it, from ``run_info``,
    the model and settings that produced it."""
    cols = _TABLE_COLUMNS[TASKS[task]]
    head = "| Method | " + " | ".join(f"{dataset} {label}" for _, label in cols) + " |"
    rule = "|---|" + "---|" * len(cols)
    row = (
        f"| {method} | "
        + " | ".join(f"{100 * mean[key]:.1f}" if key in PERCENT_METRICS else f"{mean[key]:.3f}" for key, _ in cols)
        + " |"
    )
    lines = [head, rule, row]
    if run_info:
        model = run_info.get("model", {})
        lines += [
            "",
            f"Model: {model.get('weights', '?')}"
            + (" (RANDOM weights: a smoke test of the pipeline, not a result)" if model.get("random") else "")
            + "; settings: "
            + ", ".join(f"{k} {v}" for k, v in run_info.get("settings", {}).items())
            + " (all in run.json)",
        ]
    return "\n".join(lines) + "\n"


def _mean(task: str, per_seq: dict) -> dict:
    """Mean metrics: valid-pixel weighted for depth (frames for mono-depth), plain for the rest."""
    if task == "video-depth":
        return weighted_mean_metrics(list(per_seq.values()))
    if task == "mono-depth":
        return weighted_mean_metrics([m for frames in per_seq.values() for m in frames])
    keys = POSE_METRIC_KEYS if task == "pose" else RECON_METRIC_KEYS
    return {k: float(np.mean([m[k] for m in per_seq.values()])) for k in keys}


def _reference_layout(task: str, mean: dict) -> tuple[str, dict]:
    """The reference's result file name and content for ``task``."""
    if TASKS[task] == "depth":
        return ("metric.json" if task == "mono-depth" else None), {
            REFERENCE_DEPTH_KEYS[k]: mean[k] for k in DEPTH_METRIC_KEYS
        }
    return "result.json", mean


def _process_share(items: list, index: int, count: int) -> list:
    from xsv_jax.parallel.distributed import share

    return items[share(len(items), index, count)]


def _merge_processes(per_seq: dict, out_dir: pathlib.Path, index: int, count: int) -> dict:
    """Every process's per-sequence metrics, in process (= sequence) order, on every process."""
    from xsv_jax.parallel.distributed import barrier

    part = out_dir / f"per_sequence.process{index}.json"
    part.write_text(json.dumps(per_seq, ensure_ascii=False))
    barrier("xsv-eval per-sequence metrics written")
    merged = {}
    for i in range(count):
        merged.update(json.loads((out_dir / f"per_sequence.process{i}.json").read_text()))
    barrier("xsv-eval per-sequence metrics read")
    part.unlink()
    return merged


def run_benchmark(
    task: str,
    dataset: str,
    root,
    out_dir,
    predict: Predictor,
    *,
    align: str = "scale",
    method: str = "xsv_jax",
    long_side: int = 518,
    progress: bool = True,
    max_sequences: Optional[int] = None,
    process_index: int = 0,
    processes: int = 1,
    run_info: Optional[dict] = None,
) -> dict:
    """Evaluate ``predict`` on one benchmark; write the result files under ``out_dir``.

    Args:
        task: one of ``TASKS``; ``dataset`` must be a benchmark of that task's kind.
        root: the benchmark's data root (layouts in :mod:`xsv_jax.evaluation.datasets`).
        out_dir: output folder (created).
        predict: ``(SequenceData, images [S, H, W, 3]) -> dict`` with ``depth`` [S, h, w],
            ``c2w`` [S, 4, 4] or ``points`` [S, h, w, 3] as the task needs.
        align: the video-depth alignment (see :func:`depth_metrics`).
        method: the row name in ``table.md``.
        long_side: the eval loader's long side (518 as the reference).
        max_sequences: evaluate only the first n sequences.
        process_index, processes: under ``jax.distributed`` (:mod:`xsv_jax.parallel.distributed`), this
            process evaluates its contiguous block of the sequences; the per-sequence metrics
            meet through ``out_dir`` (which every process must see: a shared file system) and
            process 0 writes the summary files. Every process returns the whole result.
        run_info: what produced the predictions (``{"model": {...}, "settings": {...}}``),
            written to ``run.json`` with the task, data and mean metrics, and under ``table.md``.

    Returns:
        ``{"per_sequence": {name: metrics}, "mean": metrics}``; with ``processes > 1`` also
        ``"evaluated_here"``: the names of the sequences this process evaluated.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {sorted(TASKS)}")
    bench = BENCHMARKS.get(dataset)
    if bench is None or bench.task != TASKS[task]:
        fitting = sorted(n for n, b in BENCHMARKS.items() if b.task == TASKS[task])
        raise ValueError(f"{task} runs on {fitting}, not {dataset!r}")
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    per_seq = {}
    if max_sequences is not None and max_sequences < 1:
        raise ValueError(f"--max-sequences must be >= 1, got {max_sequences}")
    # every sequence taken is found (its files listed and checked) before the first is streamed,
    # and none after the first max_sequences is looked at
    sequences = list(itertools.islice(iter_sequences(dataset, root), max_sequences))
    if processes > 1:  # this process's contiguous block of the sequences
        sequences = _process_share(sequences, process_index, processes)
    for seq in tqdm(sequences, desc=f"{task} {dataset}", unit="seq", disable=not progress):
        images = load_eval_images(seq.image_paths, long_side=long_side)
        per_seq[seq.name] = _RUNNERS[task](seq, images, predict, out_dir, bench.depth_options, align)
    here = {"evaluated_here": list(per_seq)} if processes > 1 else {}
    if processes > 1:
        per_seq = _merge_processes(per_seq, out_dir, process_index, processes)
        if process_index != 0:  # process 0 writes the summary files
            return {"per_sequence": per_seq, "mean": _mean(task, per_seq), **here}
    if not per_seq:
        raise ValueError(f"no sequences evaluated under {root}")
    mean = _mean(task, per_seq)
    name, content = _reference_layout(task, mean)
    (out_dir / (name or f"result_{align}.json")).write_text(json.dumps(content, ensure_ascii=False))
    (out_dir / "per_sequence.json").write_text(json.dumps(per_seq, indent=1, ensure_ascii=False))
    (out_dir / "table.md").write_text(markdown_table(task, dataset, method, mean, run_info))
    info = {
        "schema": "xsv-eval/1",
        "task": task,
        "dataset": dataset,
        "root": str(root),
        "method": method,
        "align": align,
        "long_side": long_side,
        "max_sequences": max_sequences,
        "sequences": list(per_seq),
        **(run_info or {}),
        "mean": mean,
    }
    (out_dir / "run.json").write_text(json.dumps(info, indent=1, ensure_ascii=False))
    return {"per_sequence": per_seq, "mean": mean, **here}
