"""``xsv-stream``: stream a folder of images, a video, a camera or the built-in scene through the
model, frame by frame, with host memory that does not grow with the number of frames.

Usage::

    xsv-stream [INPUT ... | --input-list FILE | --camera N] [--out DIR] [--checkpoint PATH | hf:OWNER/NAME]
               [--max-frames N] [--view] [--precision bfloat16] [--distributed [--coordinator HOST:PORT
               --num-processes N --process-id I]] ...

INPUT is a folder of images (sorted by name), an image, or a video / animated image; with
``--camera N`` the frames come from capture device N; without either, the built-in synthetic
scene is streamed (its camera path goes on for as many frames as asked). ``--checkpoint`` is a
converted directory, a ``.pth`` / ``.safetensors`` file, or released weights by name
(``hf:lch01/StreamVGGT``: see :mod:`xsv_jax.loading.hub`); without it a small built-in model
with random weights is used (its geometry is meaningless; the run shows the pipeline, the
latency and the cache). ``--view`` serves a live 3-D view of the stream (:mod:`xsv_jax.io.view`).

Several inputs (positional, or one a line in ``--input-list FILE``) are streamed one after the
other, each into ``DIR/<name>/`` (``<name>``: the folder's name, or the file's name without its
suffix; two inputs of the same name are an error) with the outputs below; the model is loaded
and compiled once. With ``--distributed`` the process joins a ``jax.distributed`` job
(``docs/distributed.md``) and streams only its share: the contiguous block
:func:`xsv_jax.parallel.distributed.share` gives it of the inputs in the order given (the same list on
every process), again into ``DIR/<name>/``; ``summary.json`` records the process.

Frames are read and preprocessed one at a time and go through the model ``--frames-per-step``
at a time (default 4 from a file, a folder or the scene, :func:`xsv_jax.stream_chunk`; "Chunks of
frames" in :mod:`xsv_jax.stream`; 1 from a camera).
Every output is written as it comes, into DIR (default ``./xsv_out``):

* ``frames/``: the chunked store (``xsv_jax.io.store``): ``manifest.json`` and one
  ``chunk_NNNNNN.npz`` per ``--chunk-frames`` frames holding ``frame_index``, ``images``
  (uint8), ``pose_enc``, ``extrinsic``, ``intrinsic``, ``depth``, ``depth_conf``,
  ``world_points``, ``world_points_conf``, ``cache_len``, ``latency_ms``, ``frame_valid``;
* ``trajectory.txt``: camera-to-world poses in the TUM format, a line per frame (the first
  camera is the world frame: its line is the identity; :func:`rebase_rows`);
* ``points.ply``: the confidence-filtered coloured point cloud, built from the store at the end
  (always; ``--mask``, ``--conf-per-frame`` and ``--points-from depth`` choose its points);
* ``scene.glb``, ``colmap/``, ``depth/`` + ``depth_conf/`` (16-bit PNG): with ``--export
  glb,colmap,depth`` (COLMAP is refused in one line, exit code 2, when the intrinsics are not
  finite);
* ``stream_state.npz``: the stream state every ``--save-state-every`` frames, for ``--resume OUT``;
* ``summary.json``: the run's settings, timings, cache memory and outputs.

``--keep`` chooses the store's arrays and ``--compress`` compresses its chunks; ``-q`` / ``-v``
set how much is printed; the persistent JAX compilation cache (:func:`xsv_jax.cli.enable_compile_cache`)
is on unless ``--no-compile-cache``.

Errors a user can cause (missing input, empty folder, unreadable input, a file that is not an
image or a video, bad checkpoint, bad settings or arguments, an output directory that cannot be
written) print one line on stderr and exit with code 2. An image of a folder that cannot be read
is skipped with a warning; a video or camera whose next frame cannot be decoded ends the stream
there with a warning, and the run finishes normally with the frames before it. Ctrl-C stops the
stream: the frames done so far are in the store (``manifest.json`` has ``"complete": false``
only while a run is writing), the point cloud and summary are written from them, and the exit
code is 130.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import pathlib
import sys
import time
import warnings
from typing import Optional

import numpy as np

from xsv_jax.cli import (
    ArgumentParser,
    Console,
    add_compile_cache_args,
    add_distributed_args,
    add_verbosity_args,
    cache_config,
    check_distributed_args,
    enable_compile_cache,
    join_distributed,
    parse_policy_options,
)
from xsv_jax.io import pointcloud, safe_files
from xsv_jax.io.sources import Source, open_source, scene_hw
from xsv_jax.io.store import ChunkWriter, iter_chunks, read_frames, read_manifest
from xsv_jax.io.trajectory import tum_lines
from xsv_jax.kvcache.policies import policy_names
from xsv_jax.kvcache.quant import QUANT_MODES
from xsv_jax.model.config import ModelConfig
from xsv_jax.model.heads import registry
from xsv_jax.model.network import random_params
from xsv_jax.stream import cache_bytes_in_use, format_bytes
from xsv_jax.stream.hostmem import release_host_memory

__all__ = [
    "ALWAYS_KEPT",
    "DEFAULT_SCENE_FRAMES",
    "DEFAULT_SIZE_CHECKPOINT",
    "DEFAULT_SIZE_DEMO",
    "DEFAULT_STATE_EVERY",
    "EXPORTS",
    "FRAMES_PER_STEP",
    "GROUND_TRUTH_FRAMES",
    "OUTPUT_KEYS",
    "PROG",
    "RANDOM_WARNING",
    "RESUME_FLAGS",
    "STATE_FILE",
    "STATE_FILE_NAME",
    "STORE_KEYS",
    "TRAJECTORY_HEADER",
    "UsageError",
    "build_parser",
    "cameras",
    "check_camera",
    "check_input_kind",
    "check_out_dir",
    "check_percentile",
    "check_settings",
    "check_view_args",
    "claim_out_dir",
    "colmap_camera_problem",
    "compare_with_ground_truth",
    "config_hint",
    "format_accuracy",
    "ground_truth_errors",
    "input_name",
    "list_inputs",
    "load_model",
    "main",
    "open_view",
    "parse_exports",
    "parse_keep",
    "point_cloud",
    "point_selection",
    "read_input_list",
    "rebase_rows",
    "reopen_store",
    "resolve_frames_per_step",
    "resume_args",
    "run",
    "run_all",
    "scene_hw",
    "state_every",
    "store_cameras",
    "stream_to_store",
    "timing_summary",
    "view_feeder",
    "wait_for_interrupt",
    "warn_if_public",
    "write_outputs",
    "write_ply",
]

PROG = "xsv-stream"
STATE_FILE_NAME = "stream_state.npz"
DEFAULT_STATE_EVERY = 64
DEFAULT_SIZE_CHECKPOINT = 518
DEFAULT_SIZE_DEMO = 112
DEFAULT_SCENE_FRAMES = 8
FRAMES_PER_STEP = 4  # as xsv_jax.stream_scan's chunk (docs/benchmark.md, "A recorded video")
GROUND_TRUTH_FRAMES = 64
EXPORTS = ("ply", "glb", "colmap", "depth")
#: every frame's head outputs under the released architecture (:data:`xsv_jax.model.heads.registry.HEADS`);
#: the store also keeps those of other heads of the registry that the model has
OUTPUT_KEYS = registry.frame_outputs(released=True)
_OTHER_OUTPUTS = tuple(k for k in registry.frame_outputs() if k not in OUTPUT_KEYS)
#: the confidence outputs of the dense heads (one [H, W] map per frame)
_DENSE_CONF = tuple(conf for _, conf in registry.dense_outputs().values())
RANDOM_WARNING = (
    "WARNING: the model has RANDOM weights (--random-weights or --config without --checkpoint), so "
    "depth, points and cameras are meaningless (this run shows the pipeline, the latency and the cache)."
)

point_cloud = pointcloud.point_cloud
write_ply = pointcloud.write_ply


class UsageError(Exception):
    """A problem with the user's input or settings: reported in one line, exit code 2."""


# ----------------------------------------------------------------------------- arguments


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``xsv-stream``."""
    p = ArgumentParser(
        prog=PROG,
        description=(
            "Stream images, a video or a camera through StreamVGGT with XStreamVGGT's bounded KV cache; "
            "write per-frame predictions (a chunked .npz store), the trajectory, a point cloud and summary.json."
        ),
    )
    p.add_argument(
        "inputs",
        nargs="*",
        metavar="INPUT",
        help="folder of images, an image, or a video "
        "file; several: each into OUT/<name>/ (default: the built-in synthetic scene)",
    )
    p.add_argument(
        "--input-list",
        metavar="FILE",
        help="a text file of inputs, one a line (blank lines "
        "and lines starting with # are skipped; relative paths from the current directory)",
    )
    p.add_argument("--camera", type=int, metavar="N", help="read capture device N (OpenCV, the video extra)")
    p.add_argument(
        "--out",
        default="xsv_out",
        help="output directory (default: ./xsv_out); a non-empty "
        "folder must hold a previous run (frames/manifest.json) unless --overwrite",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="write into a non-empty --out that holds no "
        "previous run: files of the same names are replaced, no other file is removed",
    )
    p.add_argument(
        "--checkpoint",
        help="converted directory (xsv-convert), a .pth / .safetensors checkpoint, or "
        "released weights by name: hf:lch01/StreamVGGT (huggingface_hub; converted once into $XSV_CACHE)",
    )
    p.add_argument(
        "--config",
        help="architecture JSON (ModelConfig or reference schema); without "
        "--checkpoint: a random model of that architecture",
    )
    p.add_argument(
        "--random-weights",
        action="store_true",
        help="a model of random weights (the built-in tiny architecture, or --config's) instead of "
        "the shipped trained model (docs/model_card.md)",
    )
    p.add_argument(
        "--size",
        type=int,
        help=f"target width, a multiple of 14 (default {DEFAULT_SIZE_CHECKPOINT} "
        f"with a checkpoint, {DEFAULT_SIZE_DEMO} for the random model)",
    )
    p.add_argument(
        "--max-frames",
        "--frames",
        dest="max_frames",
        type=int,
        help=f"stream at most this many frames (synthetic scene: default {DEFAULT_SCENE_FRAMES}; camera: until Ctrl-C)",
    )
    p.add_argument("--start", type=int, default=0, help="skip the source's first frames")
    p.add_argument("--stride", type=int, default=1, help="keep every n-th frame")
    p.add_argument(
        "--no-frame-cap",
        action="store_true",
        help="without --max-frames, read every frame of a "
        "folder or video (default: at most xsv_jax.images.DEFAULT_FRAME_CAP, with a warning)",
    )
    p.add_argument("--chunk-frames", type=int, default=16, help="frames per .npz chunk of the store (default 16)")
    p.add_argument(
        "--frames-per-step",
        type=int,
        metavar="N",
        help="frames the model takes per call "
        f"(xsv_jax.stream_chunk: its GEMMs on N frames at once, the cache still frame by frame; "
        f"default {FRAMES_PER_STEP} for a file, folder or the scene, 1 for --camera)",
    )
    g = p.add_argument_group("KV cache (xsv_jax.CacheConfig)")
    g.add_argument("--cache-policy", default="xstream", choices=policy_names())
    g.add_argument("--max-tokens", type=int, default=2048, help="token budget per cached attention")
    g.add_argument("--pool-size", type=int, default=16, help="query pooling for the pruning scores")
    g.add_argument(
        "--quant",
        default="auto",
        choices=("auto", *QUANT_MODES, "none"),
        help="cache quantization (auto: KCVT for xstream, none otherwise)",
    )
    g.add_argument("--bits", type=int, default=4, choices=(2, 4))
    g.add_argument("--group-size", type=int, default=64)
    g.add_argument(
        "--budget-cap",
        type=float,
        metavar="X",
        help="infinite / ovggt: a layer holds at most "
        "X * --max-tokens tokens (CacheConfig.budget_cap; default: the rule's largest budget)",
    )
    g.add_argument(
        "--policy-option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="an option of the cache policy (CacheConfig.policy_options), repeatable, e.g. "
        "--policy-option anchors=coverage --policy-option anchor_interval=50 for ovggt "
        "(docs/usage.md lists each policy's options)",
    )
    o = p.add_argument_group("point cloud and exports")
    o.add_argument(
        "--conf-percentile",
        type=float,
        default=50.0,
        help="keep points whose world_points_conf is at or above this percentile (default 50)",
    )
    o.add_argument("--max-points", type=int, default=1_000_000, help="subsample to at most this many (0: all)")
    o.add_argument(
        "--voxel-size",
        type=float,
        default=0.0,
        help="average the kept points per voxel of this side first (default 0: off)",
    )
    o.add_argument(
        "--export",
        default="ply",
        help=f"comma-separated, from {','.join(EXPORTS)} (default ply; "
        "points.ply is always written; depth: per-frame depth and confidence as 16-bit PNG)",
    )
    o.add_argument(
        "--mask",
        default="",
        metavar="LIST",
        help="drop background pixels in every export: comma-separated, from sky,black,white (sky: a colour heuristic)",
    )
    o.add_argument(
        "--conf-per-frame",
        action="store_true",
        help="take --conf-percentile per frame (each frame keeps its own best points) instead of over the whole run",
    )
    o.add_argument(
        "--points-from",
        default="points",
        choices=("points", "depth"),
        help="the cloud from the "
        "predicted point map (default) or from the depth map unprojected with the predicted cameras",
    )
    s_ = p.add_argument_group("store and resume")
    s_.add_argument(
        "--keep",
        metavar="LIST",
        help="the arrays the store keeps, comma-separated (default all; "
        "frame_index, frame_valid, extrinsic and intrinsic always)",
    )
    s_.add_argument("--compress", action="store_true", help="compressed store chunks (np.savez_compressed)")
    s_.add_argument(
        "--save-state-every",
        type=int,
        metavar="N",
        help="save the stream state beside the store "
        f"({STATE_FILE_NAME}) every N frames and at the end, for --resume (default 64; 0: never; "
        "--cache-policy unbounded: 0, its state grows with the video)",
    )
    s_.add_argument(
        "--resume",
        metavar="OUT",
        help="continue the run whose outputs are in OUT from its last saved "
        "state, with its settings (only -q/-v, --no-progress, --no-compile-cache and a larger "
        "--max-frames may be given with it)",
    )
    v = p.add_argument_group("live 3-D view (viser, the view extra)")
    v.add_argument(
        "--view",
        action="store_true",
        help="serve a web page showing the point cloud and cameras "
        "growing frame by frame, with confidence and frame sliders",
    )
    v.add_argument(
        "--view-port",
        type=int,
        default=8080,
        metavar="P",
        help="port of the page (default 8080; 0: any free port; taken: the next free one)",
    )
    v.add_argument(
        "--view-host",
        default="127.0.0.1",
        metavar="HOST",
        help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0: every interface)",
    )
    v.add_argument(
        "--view-points", type=int, default=2000, metavar="N", help="points per frame sent to the page (default 2000)"
    )
    v.add_argument(
        "--view-exit",
        action="store_true",
        help="stop serving when the stream ends (default: keep the page up until Ctrl-C)",
    )
    p.add_argument("--seed", type=int, default=0, help="random weights and point subsampling")
    p.add_argument(
        "--precision",
        choices=("float32", "bfloat16"),
        default="float32",
        help="bfloat16: the dense layers' weights in bfloat16 with float32 accumulation (half the "
        "weight memory, faster GEMMs on CPUs with bf16 units; see xsv_jax.model.precision)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verbosity_args(p)
    add_compile_cache_args(p)
    add_distributed_args(p, "inputs")
    return p


# ----------------------------------------------------------------------------- model and output


def load_model(
    checkpoint: Optional[str],
    config_path: Optional[str],
    seed: int = 0,
    precision: str = "float32",
    random_weights: bool = False,
):
    """``(params, config, info)`` with the dense weights in ``precision`` (:mod:`xsv_jax.model.precision`):
    the ``checkpoint``; else, with ``random_weights`` or a ``config_path``, a model of random
    weights (seed ``seed``; the built-in tiny architecture or ``config_path``'s); else the
    shipped model (:mod:`xsv_jax.weights`, ``docs/model_card.md``). ``info["random"]`` says
    whether the weights are random, ``info["builtin"]`` whether they are the shipped model's."""
    import xsv_jax
    from xsv_jax import weights

    matmul_dtype = None if precision == "float32" else precision
    if checkpoint and random_weights:
        raise UsageError("--random-weights and --checkpoint exclude each other")
    arch = None
    if config_path:
        try:
            arch = xsv_jax.ModelConfig.from_json_file(config_path)
        except Exception as err:
            raise UsageError(f"cannot read --config {config_path}: {_one_line(err)}") from err
    if checkpoint:
        from xsv_jax.loading import hub

        info = {"weights": checkpoint, "random": False, "builtin": False, "precision": precision}
        if hub.is_hub_spec(checkpoint):
            try:
                path = hub.load_from_hub(checkpoint, arch)  # downloads and converts only what is missing
            except hub.HubCheckpointNotFoundError as err:
                raise UsageError(_one_line(err)) from err
            except Exception as err:
                raise UsageError(
                    f"cannot load checkpoint {checkpoint}: {_one_line(err)}{config_hint(err, config_path)}"
                ) from err
            info["converted"] = str(path)
        else:
            path = pathlib.Path(checkpoint)
            if not path.exists():
                raise UsageError(f"checkpoint not found: {path}")
        try:
            params, config = xsv_jax.load_pretrained(path, config=arch, skip=("track_head",), matmul_dtype=matmul_dtype)
        except Exception as err:
            raise UsageError(f"cannot load checkpoint {path}: {_one_line(err)}{config_hint(err, config_path)}") from err
        return params, config, info
    if random_weights or arch is not None:
        config = (arch or ModelConfig.tiny()).replace(track_head=None)
        info = {
            "weights": "random",
            "random": True,
            "builtin": False,
            "architecture": config_path or "built-in tiny",
            "precision": precision,
        }
        return xsv_jax.model.precision.cast_matmul_weights(random_params(config, seed), matmul_dtype), config, info
    training = weights.builtin_training_info()
    if training is None:
        raise UsageError(
            f"this install has no shipped model ({weights.BUILTIN_MODEL}); give --checkpoint, or --random-weights"
        )
    params, config = weights.load_shipped_model(skip=("track_head",), matmul_dtype=matmul_dtype)
    info = {
        "weights": f"built-in {weights.BUILTIN_MODEL}",
        "random": False,
        "builtin": True,
        "step": training["step"],
        "trained_at": list(weights.builtin_image_hw()),
        "precision": precision,
    }
    return params, config, info


def config_hint(err: BaseException, config_path: Optional[str]) -> str:
    """For a checkpoint whose keys do not fit the model (``CheckpointMismatchError`` anywhere in
    ``err``'s chain), the advice to append to its one-line message; else ``""``."""
    from xsv_jax.loading.errors import CheckpointMismatchError

    seen = err
    while seen is not None and not isinstance(seen, CheckpointMismatchError):
        seen = seen.__cause__ or seen.__context__
    if seen is None:
        return ""
    if config_path:
        return f"; does --config {config_path} describe this checkpoint's architecture?"
    return (
        "; the checkpoint has another architecture than the released StreamVGGT: pass --config ARCH.json "
        "(the reference constructor's arguments or a ModelConfig JSON)"
    )


def check_out_dir(path: pathlib.Path) -> None:
    """Raises UsageError unless ``path`` is, or can be created as, a writable directory."""
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise UsageError(f"output directory {path} cannot be created: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"output directory {path} is not writable ({probe})")


def claim_out_dir(path: pathlib.Path, args) -> None:
    """Raises UsageError unless ``path`` is absent, empty, a previous run's, or ``--overwrite``
    is given (see :func:`xsv_jax.io.safe_files.claim_output_dir`)."""
    try:
        safe_files.claim_output_dir(path, overwrite=getattr(args, "overwrite", False))
    except safe_files.OutputPathError as err:
        raise UsageError(str(err)) from None


def parse_exports(text: str) -> tuple:
    """``--export`` as a tuple of names from ``EXPORTS``; ``ply`` is always among them (the point
    cloud is written by every run, the other exports come in addition to it)."""
    names = tuple(dict.fromkeys(n.strip().lower() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in EXPORTS]
    if bad:
        raise UsageError(f"--export: unknown {', '.join(bad)} (choose from {', '.join(EXPORTS)})")
    return tuple(dict.fromkeys(("ply", *names)))


def parse_keep(text: Optional[str]) -> Optional[tuple]:
    """``--keep`` as a tuple of store keys (None: all); the cameras, ``frame_index`` and
    ``frame_valid`` are always added."""
    if text is None:
        return None
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in STORE_KEYS]
    if bad:
        raise UsageError(f"--keep: unknown {', '.join(bad)} (choose from {', '.join(STORE_KEYS)})")
    return tuple(dict.fromkeys((*ALWAYS_KEPT, *names)))


def check_percentile(percentile: float) -> None:
    """Raises UsageError unless ``0 <= percentile < 100`` (100 would keep no point)."""
    if not 0.0 <= percentile < 100.0:
        raise UsageError(f"--conf-percentile must be in [0, 100), got {percentile}")


def cameras(pose_enc: np.ndarray, image_hw) -> tuple[np.ndarray, np.ndarray]:
    """``(extrinsic [S,3,4], intrinsic [S,3,3])`` numpy from the pose encodings."""
    from xsv_jax.geometry import pose_encoding_to_extri_intri

    extr, intr = pose_encoding_to_extri_intri(pose_enc, tuple(int(x) for x in image_hw))
    return np.asarray(extr, np.float32), np.asarray(intr, np.float32)


def timing_summary(latency_ms: np.ndarray, frames_per_step: int = 1) -> dict:
    """The first call's time (its frames' outputs come together, with the compile) and
    steady-state statistics of the per-frame latencies after it (a call's time over its frames)."""
    head = latency_ms[:frames_per_step]
    first = float(np.sum(head))
    rest = latency_ms[frames_per_step:]
    steady = float(np.median(rest)) if rest.size else float("nan")
    return {
        "frames_per_step": int(frames_per_step),
        "first_frame_s": first / 1e3,
        "compile_s_estimate": (first - steady * head.size) / 1e3 if rest.size else None,
        "steady_ms_mean": float(rest.mean()) if rest.size else None,
        "steady_ms_median": steady if rest.size else None,
        "steady_ms_p99": float(np.percentile(rest, 99)) if rest.size else None,
        "steady_fps": 1e3 / float(rest.mean()) if rest.size else None,
    }


# ----------------------------------------------------------------------------- streaming


def stream_to_store(
    params,
    config,
    cache,
    source: Source,
    out_dir: pathlib.Path,
    *,
    chunk_frames: int = 16,
    frames_per_step: int = 1,
    progress: bool = True,
    on_chunk=None,
    on_frame=None,
    keep: Optional[tuple] = None,
    compress: bool = False,
    state_every: int = 0,
    state_extra: Optional[dict] = None,
    resume: bool = False,
) -> dict:
    """Streams ``source`` ``frames_per_step`` frames a call, writing each frame's outputs as it comes.

    One frame a call is :func:`xsv_jax.stream_step`; more is :func:`xsv_jax.stream_chunk` (a chunk,
    see :mod:`xsv_jax.stream`; the last call padded to the same size). Writes ``out_dir/frames`` (the store) and
    ``out_dir/trajectory.txt``; holds at most one chunk of outputs. ``on_chunk(arrays)`` is
    called after each chunk is written, and ``on_frame(row)`` after each frame with its outputs
    (the store's keys but the cameras, without the frame axis). A KeyboardInterrupt stops the
    stream after writing what is done.

    ``keep``: the arrays the store keeps (None: all; the cameras and ``frame_index`` /
    ``frame_valid`` always); ``compress``: ``np.savez_compressed`` chunks. ``state_every`` > 0
    saves the stream state (:func:`xsv_jax.save_state`, with ``state_extra`` and the store's
    position) to ``out_dir/stream_state.npz`` whenever at least that many frames were written
    since the last save and every streamed frame is in the store, and once more at the end.
    ``resume``: continue from that file instead of starting empty (the store is cut back to the
    state's frames, the trajectory rewritten from it, and as many frames of ``source`` skipped).

    Returns ``{"frames", "image_hw", "latency_ms" [S], "state", "interrupted", "cache_len_last",
    "resumed_from"}``: each frame's latency is its call's time over the frames of the call (the
    frames streamed by this call of the function); the first call's include the one-off jit
    compile; ``resumed_from``: the frames the store held from before (0 without ``resume``).
    """
    import jax
    from tqdm import tqdm

    import xsv_jax
    from xsv_jax.io.state_io import read_state_meta

    state_path = out_dir / STATE_FILE
    saved = read_state_meta(state_path)["extra"] if resume else {}
    frames = iter(source.frames)
    if resume:  # the frames the saved state has seen are in the store: skip them in the source
        frames = itertools.islice(frames, saved["frames"], None)
    first = next(frames, None)  # decoding errors of the first frame reach the caller before any output
    if first is None and not resume:
        raise UsageError(f"no frames to stream from {source.path or source.kind}")
    h, w = first.image.shape[:2] if first is not None else saved["image_hw"]
    c = frames_per_step
    unbounded = not cache.bounded
    if unbounded and source.length is None:
        raise UsageError("--cache-policy unbounded grows with every frame: give --max-frames")
    # an unbounded cache also holds the last call's padding frames (written, then dropped)
    capacity = -(-source.length // c) * c if unbounded else None
    if resume:
        state = xsv_jax.load_state(state_path, params, config, cache, image_hw=(h, w), max_frames=capacity)
    else:
        state = xsv_jax.init_state(config, cache, image_hw=(h, w), max_frames=capacity)
    try:
        frames_dir = safe_files.ensure_dir(out_dir / "frames")
        if resume:
            writer = reopen_store(frames_dir, chunk_frames, saved["chunks"], compress=compress)
            trajectory = safe_files.create_new(out_dir / "trajectory.txt")
            trajectory.write(TRAJECTORY_HEADER)
            for arrays in iter_chunks(frames_dir, ("frame_index", "extrinsic")):
                trajectory.write(tum_lines(arrays["frame_index"], arrays["extrinsic"]))
        else:
            writer = ChunkWriter(frames_dir, chunk_frames, meta={"image_hw": [h, w]}, compress=compress)
            trajectory = safe_files.create_new(out_dir / "trajectory.txt")
            trajectory.write(TRAJECTORY_HEADER)
    except safe_files.OutputPathError as err:
        raise UsageError(str(err)) from None
    except OSError as err:
        raise UsageError(f"cannot write to {out_dir}: {_one_line(err)}") from err
    resumed_from = writer.frames
    keep = None if keep is None else tuple(dict.fromkeys((*ALWAYS_KEPT, *keep)))

    def write_chunk(arrays):
        if arrays is None:
            return
        trajectory.write(tum_lines(arrays["frame_index"], arrays["extrinsic"]))
        trajectory.flush()
        if on_chunk is not None:
            on_chunk(arrays)

    latency, interrupted, last_len = [], False, 0
    # the first valid frame's predicted camera (rebase_rows)
    reference = {"m0": np.asarray(saved["reference"])} if saved.get("reference") is not None else {}
    if resume:
        last_len = int(saved.get("cache_len_last", 0))
    streamed = [writer.frames, writer.frames]  # frames whose rows are all pending or written; at the last save

    def save_state(force: bool = False):
        if state_every <= 0 or pending or writer.frames != streamed[0]:
            return  # the state must describe exactly the frames in the store
        if not force and writer.frames - streamed[1] < state_every:
            return
        extra = dict(
            state_extra or {},
            frames=writer.frames,
            chunks=len(writer.chunks),
            image_hw=[h, w],
            cache_len_last=last_len,
            reference=None if "m0" not in reference else np.asarray(reference["m0"]).tolist(),
        )
        xsv_jax.save_state(state_path, state, params, config, cache, extra=extra)
        streamed[1] = writer.frames

    bar = tqdm(total=source.length, unit="frame", desc=PROG, disable=not progress, file=sys.stderr)
    pending = []  # rows of the chunk being filled, before their cameras are decoded
    step = None
    try:
        group = [first] if first is not None else []
        while group:
            group += list(itertools.islice(frames, c - len(group)))
            t0 = time.perf_counter()
            images = np.stack([f.image for f in group])  # [n, H, W, 3]
            # stream_step's one frame (outputs [B = 1, ...]: the batch axis stands for the frame
            # axis), or the call's c frames, padded
            frames_in = images[0] if c == 1 else _padded(images, c)
            if step is None:  # compiled ahead of time: the program outlives JAX's caches
                compile_ = xsv_jax.compile_step if c == 1 else xsv_jax.compile_chunk
                step = compile_(params, state, frames_in, config=config, cache=cache)
            present = {} if c == 1 else {"present": np.arange(c) < len(group)}
            state, out = step(params, state, frames_in, **present)
            out = jax.device_get(jax.block_until_ready(out))
            latency += [1e3 * (time.perf_counter() - t0) / len(group)] * len(group)
            first_call = len(latency) == len(group)
            if first_call:  # the compiler's freed working memory and JAX's caches
                release_host_memory(clear_jax_caches=True)
            for row in _rows(out, group, latency[-1]):
                last_len = int(row["cache_len"])
                pending.append(row)
                if on_frame is not None:
                    on_frame(row)
                if len(pending) >= chunk_frames:
                    write_chunk(_write_rows(writer, pending, (h, w), reference, keep))
                    pending = []
            streamed[0] += len(group)
            save_state()
            bar.set_postfix_str(
                f"{latency[-1]:.0f} ms/frame{' (compile)' if first_call else ''}, cache "
                f"{last_len} tok / {format_bytes(cache_bytes_in_use(state)['total'])}"
            )
            bar.update(len(group))
            group = list(itertools.islice(frames, 1))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        write_chunk(_write_rows(writer, pending, (h, w), reference, keep))
        pending = []
        writer.close(interrupted=interrupted, skipped=list(source.skipped), stopped=source.stopped)
        trajectory.close()
        save_state(force=True)
    return {
        "frames": writer.frames,
        "image_hw": (h, w),
        "latency_ms": np.asarray(latency),
        "state": state,
        "interrupted": interrupted,
        "cache_len_last": last_len,
        "resumed_from": resumed_from,
    }


STATE_FILE = STATE_FILE_NAME
TRAJECTORY_HEADER = "# timestamp tx ty tz qx qy qz qw (camera-to-world; timestamp = source frame index)\n"
#: arrays every store keeps, whatever --keep says (the trajectory and the cameras need them)
ALWAYS_KEPT = ("frame_index", "frame_valid", "extrinsic", "intrinsic")
_POSE_KEYS = registry.by_name("camera_head").outputs
#: every array a store can hold: the cameras follow the camera head's outputs, then the other heads'
STORE_KEYS = (
    "frame_index",
    "images",
    *_POSE_KEYS,
    "extrinsic",
    "intrinsic",
    *(k for k in registry.frame_outputs() if k not in _POSE_KEYS),
    "cache_len",
    "latency_ms",
    "frame_valid",
)


def reopen_store(root: pathlib.Path, chunk_frames: int, chunks: int, compress: bool = False) -> ChunkWriter:
    """A :class:`ChunkWriter` that continues the store in ``root`` after its first ``chunks``
    chunks (any later ones, written after the state that is resumed, are dropped)."""
    manifest = read_manifest(root)
    if type(manifest.get("chunks")) is not list:
        raise UsageError(f"the manifest of {root} holds no list of chunks: not a store of ours, refusing to resume")
    if len(manifest["chunks"]) < chunks:
        raise UsageError(
            f"{root} holds {len(manifest['chunks'])} chunks, fewer than the {chunks} of the saved "
            f"state: the store and the state are not of the same run"
        )
    kept = manifest["chunks"][:chunks]
    for i, chunk in enumerate(kept):  # names checked as the store checks them, before anything moves
        name = chunk.get("file") if type(chunk) is dict else None
        frames = chunk.get("frames") if type(chunk) is dict else None
        if (
            not (name == f"chunk_{i:06d}.npz" and type(frames) is int and frames >= 0)
            or (root / name).is_symlink()
            or not (root / name).is_file()
        ):
            raise UsageError(
                f"the manifest of {root} lists {str(chunk)[:80]} as chunk {i}, which is not a chunk "
                f"file this store wrote (chunk_{i:06d}.npz, a regular file): refusing to resume"
            )
    aside = []
    for chunk in kept:  # out of the new writer's way while it clears the folder
        tmp = root / f".resume_{chunk['file']}"
        os.replace(root / chunk["file"], tmp)
        aside.append((tmp, root / chunk["file"]))
    meta = {
        k: v
        for k, v in manifest.items()
        if k
        not in ("version", "frames", "complete", "chunk_frames", "keys", "chunks", "interrupted", "skipped", "stopped")
    }
    writer = ChunkWriter(root, chunk_frames, meta=meta, compress=compress)
    for tmp, name in aside:
        os.replace(tmp, name)
    writer.chunks = [dict(c) for c in kept]
    writer.frames = sum(c["frames"] for c in kept)
    writer.keys = manifest["keys"] if kept else {}
    writer._write_manifest(complete=False)
    return writer


def _rows(out: dict, group: list, latency_ms: float) -> list:
    """The store's rows (without the cameras) of the frames ``group`` of one call, from its
    outputs ``out`` (``{name: [n, ...]}``, or stream_step's ``[B = 1, ...]``)."""
    cache_len = np.asarray(out["cache_len"]).reshape(-1)
    frame_valid = np.asarray(out["frame_valid"]).reshape(-1)
    rows = []
    for i, frame in enumerate(group):
        row = {k: np.asarray(out[k])[i] for k in (*OUTPUT_KEYS, *(k for k in _OTHER_OUTPUTS if k in out))}
        h, w = frame.image.shape[:2]
        row.update(
            frame_index=np.int64(frame.index),
            images=pointcloud.to_rgb8(frame.image),
            cache_len=np.int32(cache_len[i]),
            latency_ms=np.float32(latency_ms),
            frame_valid=np.bool_(frame_valid[i]),
        )
        row.update({k: row[k].reshape(h, w) for k in _DENSE_CONF if k in row})
        rows.append(row)
    return rows


def _padded(images: np.ndarray, c: int) -> np.ndarray:
    """``images [n, H, W, 3]`` with copies of the last one up to ``c`` frames."""
    return np.concatenate([images, np.repeat(images[-1:], c - len(images), axis=0)])


def _write_rows(
    writer: ChunkWriter, rows: list, image_hw, reference: Optional[dict] = None, keep: Optional[tuple] = None
) -> Optional[dict]:
    """Adds the cameras to ``rows``, expresses them in the first camera's frame
    (:func:`rebase_rows`, ``reference`` its state) and writes them (the ``keep`` arrays, default
    all) as one chunk; returns its arrays."""
    if not rows:
        return None
    extr, intr = cameras(np.stack([r["pose_enc"] for r in rows]), image_hw)
    for r, e, k in zip(rows, extr, intr):
        r["extrinsic"], r["intrinsic"] = e, k
    rebase_rows(rows, {} if reference is None else reference)
    if keep is not None:
        rows = [{k: r[k] for k in keep} for r in rows]
    return writer.write(rows)


def _homogeneous(extrinsic: np.ndarray) -> np.ndarray:
    """``[R | t]`` [..., 3, 4] as [..., 4, 4] float64."""
    e = np.asarray(extrinsic, np.float64)
    out = np.zeros(e.shape[:-2] + (4, 4))
    out[..., :3, :] = e
    out[..., 3, 3] = 1.0
    return out


def rebase_rows(rows: list, reference: dict) -> None:
    """Expresses the rows' cameras and point maps in the frame of the stream's first camera, in place.

    The model predicts every camera and point in its own world frame, which is meant to be the
    first frame's camera; its prediction for that camera is close to, but not exactly, the
    identity (and far from it for random weights). So the first valid frame's predicted
    camera-from-world ``M0`` is held in ``reference["m0"]`` (4x4) and each frame's
    ``extrinsic`` becomes ``M M0^-1`` (the first frame's: the identity, exactly) and its
    ``world_points`` ``M0 X``: cameras and points move together, so every export (trajectory,
    point cloud, GLB, COLMAP, points from depth) agrees, with the first camera at the origin.
    ``pose_enc`` stays the model's raw output. Rows before the first valid frame are left as
    predicted.
    """
    for r in rows:
        if "m0" not in reference:
            if not bool(r["frame_valid"]):
                continue
            reference["m0"] = _homogeneous(r["extrinsic"])
            rel = np.eye(4)
        else:
            rel = _homogeneous(r["extrinsic"]) @ np.linalg.inv(reference["m0"])
        m0 = reference["m0"]
        r["extrinsic"] = rel[:3].astype(np.float32)
        pts = np.asarray(r["world_points"], np.float64)
        r["world_points"] = (pts @ m0[:3, :3].T + m0[:3, 3]).astype(np.float32)


# ----------------------------------------------------------------------------- outputs from the store


def store_cameras(store: pathlib.Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(frame_index [S], extrinsic [S,3,4], intrinsic [S,3,3])`` of every frame of a store."""
    parts = [[], [], []]
    for arrays in iter_chunks(store, ("frame_index", "extrinsic", "intrinsic")):
        for part, key in zip(parts, ("frame_index", "extrinsic", "intrinsic")):
            part.append(arrays[key])
    if not parts[0]:
        return np.zeros(0, np.int64), np.zeros((0, 3, 4), np.float32), np.zeros((0, 3, 3), np.float32)
    return tuple(np.concatenate(p) for p in parts)


def ground_truth_errors(store: pathlib.Path, frames: int, truth) -> dict:
    """``compare_with_ground_truth`` on up to GROUND_TRUTH_FRAMES evenly spaced frames of the store
    (all of them in a stream of at most that many; the RPE is between consecutive compared frames)."""
    positions = np.unique(np.linspace(0, frames - 1, min(frames, GROUND_TRUTH_FRAMES)).round().astype(int))
    pred = read_frames(store, positions, ("frame_index", "depth", "world_points", "extrinsic"))
    gt = [truth(int(i)) for i in pred["frame_index"]]
    scene = {k: np.stack([g[k] for g in gt]) for k in ("depth", "points", "extrinsic")}
    # the scene's world frame is its path's start; the model's is the first streamed frame
    errors = compare_with_ground_truth(pred, pred["extrinsic"], _rebase(scene, truth(int(pred["frame_index"][0]))))
    errors["frames_compared"] = int(len(positions))
    return errors


def format_accuracy(errors: dict) -> str:
    """One line of :func:`ground_truth_errors`' result."""
    pose = (
        f"camera ATE {errors['ate']:.3f} ({100 * errors['ate_rel_path']:.1f}% of the path), "
        f"RPE {errors['rpe_trans']:.3f} / {errors['rpe_rot']:.2f} deg"
        if errors.get("ate") is not None
        else "camera: one frame, no trajectory"
    )
    return (
        f"accuracy vs the scene's ground truth over {errors['frames_compared']} frames: depth abs_rel "
        f"{errors['depth_abs_rel']:.3f}, delta<1.25 {errors['depth_delta1']:.3f} (median-scaled); {pose}; "
        f"points rel. error {errors['points_rel_err']:.3f}"
    )


def _rebase(scene: dict, first: dict) -> dict:
    """Ground truth re-expressed in the frame of camera ``first`` (the model's world frame)."""
    r0, t0 = first["extrinsic"][:, :3].astype(np.float64), first["extrinsic"][:, 3].astype(np.float64)
    pts = np.einsum("ij,...j->...i", r0, scene["points"].astype(np.float64)) + t0
    rot = scene["extrinsic"][:, :, :3].astype(np.float64) @ r0.T
    t = scene["extrinsic"][:, :, 3].astype(np.float64) - np.einsum("sij,j->si", rot, t0)
    return {
        "depth": scene["depth"],
        "points": pts.astype(np.float32),
        "extrinsic": np.concatenate([rot, t[:, :, None]], -1).astype(np.float32),
    }


# ----------------------------------------------------------------------------- ground truth


def compare_with_ground_truth(outputs: dict, extrinsic: np.ndarray, scene: dict) -> dict:
    """Scale-aligned errors against the synthetic scene (one scale per sequence).

    Args:
      outputs: ``depth`` [S, H, W, 1] and ``world_points`` [S, H, W, 3] predicted.
      extrinsic: [S, 3, 4] predicted camera-from-world.
      scene: the ground truth, ``depth`` [S, H, W], ``points`` [S, H, W, 3], ``extrinsic``
        [S, 3, 4], in the predicted cameras' world frame (the first camera's).

    Returns:
      ``depth_abs_rel`` and ``depth_delta1`` (share with max ratio < 1.25) after median scaling;
      ``points_rel_err``: mean point distance / median GT distance from the first camera, after
      median-norm scaling; ``ate``, ``rpe_trans``, ``rpe_rot`` (degrees):
      :func:`xsv_jax.evaluation.metrics_pose.pose_metrics` (Sim(3)-aligned camera centres, in the
      scene's units; None for a single frame) and ``ate_rel_path``: ATE over the length of the
      ground-truth path through the frames compared.
    """
    from xsv_jax.evaluation.metrics_pose import pose_metrics
    from xsv_jax.geometry import closed_form_inverse_se3_np

    pred_d = outputs["depth"][..., 0].astype(np.float64)
    gt_d = scene["depth"].astype(np.float64)
    s = np.median(gt_d) / max(np.median(pred_d), 1e-12)
    ratio = np.maximum(s * pred_d / gt_d, gt_d / np.maximum(s * pred_d, 1e-12))
    pts, gt_pts = outputs["world_points"].astype(np.float64), scene["points"].astype(np.float64)
    gt_norm = np.linalg.norm(gt_pts, axis=-1)
    sp = np.median(gt_norm) / max(np.median(np.linalg.norm(pts, axis=-1)), 1e-12)
    errors = {
        "depth_abs_rel": float(np.mean(np.abs(s * pred_d - gt_d) / gt_d)),
        "depth_delta1": float(np.mean(ratio < 1.25)),
        "points_rel_err": float(np.mean(np.linalg.norm(sp * pts - gt_pts, axis=-1)) / np.median(gt_norm)),
        "ate": None,
        "ate_rel_path": None,
        "rpe_trans": None,
        "rpe_rot": None,
        "note": "one scale per sequence (median depth / median point norm / Sim(3) of the camera centres)",
    }
    if len(extrinsic) >= 2:
        pred_c2w = closed_form_inverse_se3_np(np.asarray(extrinsic, np.float64))
        gt_c2w = closed_form_inverse_se3_np(np.asarray(scene["extrinsic"], np.float64))
        errors.update(pose_metrics(pred_c2w, gt_c2w))
        path = float(np.sum(np.linalg.norm(np.diff(gt_c2w[:, :3, 3], axis=0), axis=-1)))
        errors["ate_rel_path"] = errors["ate"] / path if path > 0 else None
    return errors


# ----------------------------------------------------------------------------- main


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return safe_files.printable(text[0]) if text else type(err).__name__


def _frame_names(source_names: Optional[list], indices: np.ndarray) -> list:
    """Image names for the COLMAP model: the folder's file names, else ``frame_NNNNNN.png``."""
    if source_names is not None:
        return [source_names[int(i)] for i in indices]
    return [f"frame_{int(i):06d}.png" for i in indices]


def point_selection(args):
    """The :class:`~xsv_jax.io.select.PointSelection` of ``--points-from``, ``--mask`` and
    ``--conf-per-frame``, and the run-wide percentile left to apply (0 with ``--conf-per-frame``)."""
    from xsv_jax.io.select import PointSelection

    masks = tuple(dict.fromkeys(m.strip().lower() for m in (getattr(args, "mask", "") or "").split(",") if m.strip()))
    per_frame = getattr(args, "conf_per_frame", False)
    try:
        sel = PointSelection(
            getattr(args, "points_from", "points") or "points", masks, args.conf_percentile if per_frame else None
        )
    except ValueError as err:
        raise UsageError(str(err)) from err
    return sel, (0.0 if per_frame else args.conf_percentile)


def write_outputs(out_dir: pathlib.Path, exports: tuple, args, image_hw, folder_files=None) -> dict:
    """Point cloud and exports from the store in ``out_dir/frames``; returns their summary."""
    store = out_dir / "frames"
    files = {"store": "frames/manifest.json", "trajectory": "trajectory.txt"}
    refused = {}
    xyz = rgb = None
    sel, percentile = point_selection(args)
    select = None if sel.is_identity else sel
    if args.voxel_size > 0 or "glb" in exports or "colmap" in exports:
        xyz, rgb, threshold = pointcloud.store_point_cloud(
            store, percentile, args.max_points, args.voxel_size, args.seed, select=select
        )
        count = len(xyz)
    if "depth" in exports:
        from xsv_jax.io.select import write_depth_pngs

        write_depth_pngs(store, out_dir, sel)
        files["depth"] = "depth/"
        files["depth_conf"] = "depth_conf/"
    if "ply" in exports:
        if xyz is None:  # streamed from the store, one chunk at a time
            count, threshold = pointcloud.write_store_ply(
                out_dir / "points.ply", store, percentile, args.max_points, args.seed, select=select
            )
        else:
            pointcloud.write_ply(out_dir / "points.ply", xyz, rgb)
        files["point_cloud"] = "points.ply"
    if "glb" in exports or "colmap" in exports:
        index, extr, intr = store_cameras(store)
        if "glb" in exports:
            from xsv_jax.io.export import write_glb

            write_glb(out_dir / "scene.glb", xyz, rgb, extr, intr, image_hw)
            files["glb"] = "scene.glb"
        if "colmap" in exports:
            problem = colmap_camera_problem(index, intr)
            if problem is not None:
                refused["colmap"] = problem
            else:
                from xsv_jax.io.export import write_colmap

                write_colmap(out_dir / "colmap", extr, intr, image_hw, _frame_names(folder_files, index), xyz, rgb)
                files["colmap"] = "colmap/"
    cloud = {
        "points": int(count),
        "conf_percentile": args.conf_percentile,
        "conf_threshold": threshold,
        "max_points": args.max_points,
        "voxel_size": args.voxel_size,
        "points_from": sel.points_from,
        "masks": list(sel.masks),
        "conf_per_frame": sel.frame_percentile is not None,
    }
    return {"point_cloud": cloud, "files": files, **({"refused": refused} if refused else {})}


def colmap_camera_problem(index: np.ndarray, intrinsic: np.ndarray) -> Optional[str]:
    """Why the cameras cannot make a valid COLMAP model (``PINHOLE`` needs finite, positive focal
    lengths and a finite principal point), in one line; None when they can."""
    k = np.asarray(intrinsic, np.float64)
    params = np.stack([k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]], -1) if len(k) else np.zeros((0, 4))
    bad = ~np.isfinite(params).all(-1) | (params[:, 0] <= 0) | (params[:, 1] <= 0)
    if not bad.any():
        return None
    i = int(np.flatnonzero(bad)[0])
    fx, fy, cx, cy = (f"{v:.4g}" for v in params[i])
    return (
        f"--export colmap: the model's intrinsics are not finite positive (frame {int(index[i])}: fx {fx}, "
        f"fy {fy}, cx {cx}, cy {cy}; {int(bad.sum())} of {len(k)} frames), which COLMAP refuses; no colmap/ "
        f"was written (the other outputs were)"
    )


def state_every(args, cache) -> int:
    """``--save-state-every``: default :data:`DEFAULT_STATE_EVERY` frames, 0 (never) for the
    unbounded cache, whose state grows with every frame."""
    if args.save_state_every is not None:
        return args.save_state_every
    return 0 if not cache.bounded else DEFAULT_STATE_EVERY


#: the flags that may be given with --resume (the rest come from the saved run)
RESUME_FLAGS = ("quiet", "verbose", "no_progress", "no_compile_cache", "max_frames", "resume")


def resume_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> argparse.Namespace:
    """The settings of the run ``--resume OUT`` continues: those saved with its state, the
    allowed flags given now (:data:`RESUME_FLAGS`) on top. Raises UsageError in one line."""
    from xsv_jax.io.state_io import read_state_meta

    out = pathlib.Path(args.resume)
    path = out / STATE_FILE
    given = sorted(
        f"--{k.replace('_', '-')}"
        for k, v in vars(args).items()
        if k not in RESUME_FLAGS and v != parser.get_default(k) and v not in (None, [])
    )
    if given:
        raise UsageError(
            f"--resume takes the run's own settings: give no {', '.join(given)} with it (only -q/-v, "
            f"--no-progress, --no-compile-cache and --max-frames)"
        )
    try:
        extra = read_state_meta(path)["extra"]
    except FileNotFoundError as err:
        raise UsageError(
            f"--resume {out}: no saved state ({path} does not exist; a run saves one unless --save-state-every 0)"
        ) from err
    except ValueError as err:
        raise UsageError(f"--resume {out}: {_one_line(err)}") from err
    if extra.get("args", {}).get("camera") is not None:
        raise UsageError(
            f"--resume {out}: a camera's run cannot be resumed (its next frames are not the ones it missed)"
        )
    merged = vars(parser.parse_args([]))
    merged.update({k: v for k, v in extra.get("args", {}).items() if k in merged})
    merged.update(
        inputs=[extra["input"]] if extra.get("input") else [],
        input_list=None,
        out=str(out),
        distributed=False,
        coordinator=None,
        num_processes=None,
        process_id=None,
        resume=str(out),
    )
    for k in ("quiet", "verbose", "no_progress", "no_compile_cache"):
        merged[k] = getattr(args, k)
    if args.max_frames is not None:
        merged["max_frames"] = args.max_frames
    return argparse.Namespace(**merged)


def resolve_frames_per_step(args: argparse.Namespace, source: Source) -> int:
    """``--frames-per-step``, else :data:`FRAMES_PER_STEP` for a recorded source and 1 for a camera
    (a live frame is not held back to wait for the next ones) or a policy whose layers share
    one budget (``infinite``: each frame's budgets need the whole previous frame)."""
    from xsv_jax.kvcache.policies import get_policy

    one_at_a_time = get_policy(args.cache_policy).shares_budget
    if args.frames_per_step is not None:
        if one_at_a_time and args.frames_per_step > 1:
            raise UsageError(
                f"--cache-policy {args.cache_policy} takes one frame a step (its budgets are planned "
                f"frame by frame); drop --frames-per-step {args.frames_per_step}"
            )
        return args.frames_per_step
    return 1 if source.kind == "camera" or one_at_a_time else FRAMES_PER_STEP


def cache_from_args(args: argparse.Namespace):
    """The run's :class:`~xsv_jax.CacheConfig` from the KV-cache flags; ``UsageError`` (one line
    naming the setting) for one the config or the policy refuses."""
    try:
        return cache_config(
            args.cache_policy,
            args.max_tokens,
            args.pool_size,
            args.quant,
            args.bits,
            args.group_size,
            args.budget_cap,
            parse_policy_options(args.policy_option),
        )
    except ValueError as err:
        raise UsageError(str(err)) from err


def check_settings(args: argparse.Namespace) -> tuple:
    """Checks the settings that need no input or model; returns the ``--export`` names."""
    check_percentile(args.conf_percentile)  # before any work, so a bad value writes nothing
    cache_from_args(args)
    for flag, value, low in (
        ("--max-frames", args.max_frames, 1),
        ("--stride", args.stride, 1),
        ("--start", args.start, 0),
    ):
        if value is not None and value < low:
            raise UsageError(f"{flag} must be >= {low}, got {value}")
    if args.size is not None and (args.size <= 0 or args.size % 14):
        raise UsageError(f"--size must be a positive multiple of 14 (the patch size), got {args.size}")
    if args.max_points < 0:
        raise UsageError(f"--max-points must be >= 0 (0: all), got {args.max_points}")
    if args.voxel_size < 0:
        raise UsageError(f"--voxel-size must be >= 0 (0: off), got {args.voxel_size}")
    if args.chunk_frames < 1:
        raise UsageError(f"--chunk-frames must be >= 1, got {args.chunk_frames}")
    if args.frames_per_step is not None and args.frames_per_step < 1:
        raise UsageError(f"--frames-per-step must be >= 1, got {args.frames_per_step}")
    check_view_args(args)
    try:
        check_distributed_args(args)
    except ValueError as err:
        raise UsageError(str(err)) from err
    exports = parse_exports(args.export)
    sel, _ = point_selection(args)
    if args.save_state_every is not None and args.save_state_every < 0:
        raise UsageError(f"--save-state-every must be >= 0 (0: never), got {args.save_state_every}")
    keep = parse_keep(args.keep)
    if keep is not None:
        need = {"the point cloud": sel.keys}
        if "depth" in exports:
            need["--export depth"] = ("depth", "depth_conf", "images")
        for what, keys in need.items():
            missing = [k for k in keys if k not in keep]
            if missing:
                raise UsageError(f"--keep leaves out {', '.join(missing)}, which {what} is made from")
    if "glb" in exports:
        try:
            import trimesh  # noqa: F401
        except ImportError as err:
            raise UsageError("--export glb needs trimesh: pip install trimesh (the export extra)") from err
    return exports


def read_input_list(path: str) -> list:
    """The inputs listed in ``path``: one a line, blank lines and ``#`` comments skipped."""
    try:
        if pathlib.Path(path).exists() and not pathlib.Path(path).is_file():  # a FIFO would block the read
            raise OSError(f"{path} is not a regular file")
        lines = pathlib.Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise UsageError(f"cannot read --input-list {path}: {_one_line(err)}") from err
    items = [line.strip() for line in lines]
    items = [x for x in items if x and not x.startswith("#")]
    if not items:
        raise UsageError(f"--input-list {path} lists no input")
    return items


def input_name(path: str) -> str:
    """The folder ``DIR/<name>/`` an input streams into: a folder's name, a file's name without
    its suffix."""
    p = pathlib.Path(path)
    name = p.resolve().name if p.name in ("", ".", "..") else p.name
    return name if p.is_dir() else (pathlib.Path(name).stem or name)


def list_inputs(args: argparse.Namespace) -> list:
    """The inputs of this invocation (the same on every process), with their output folders:
    ``[(input or None, out_dir)]``. One input (or none: the scene, a camera) without
    ``--input-list`` or ``--distributed`` writes into ``--out`` itself; otherwise each input
    writes into ``--out/<name>/``."""
    inputs = list(args.inputs)
    if args.input_list:
        inputs += read_input_list(args.input_list)
    if args.camera is not None and inputs:
        raise UsageError("give either INPUT(s) or --camera, not both")
    out = pathlib.Path(args.out)
    if len(inputs) <= 1 and not args.input_list and not args.distributed:
        return [(inputs[0] if inputs else None, out)]
    if not inputs:
        raise UsageError("--distributed streams a list of inputs: give INPUT(s) or --input-list")
    missing = [x for x in inputs if not pathlib.Path(x).exists()]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise UsageError(f"input not found: {missing[0]}{more}")
    seen = {}
    for x in inputs:
        name = input_name(x)
        if name in seen:
            raise UsageError(f"inputs {seen[name]} and {x} would both write {out / name}; rename one")
        seen[name] = x
    return [(x, out / input_name(x)) for x in inputs]


def run_all(args: argparse.Namespace) -> list:
    """Runs one ``xsv-stream`` invocation: this process's share of the inputs, one after the
    other with one model; returns their summaries (in input order)."""
    exports = check_settings(args)
    jobs = list_inputs(args)
    try:
        index, count = join_distributed(args)  # before any other JAX call
    except ValueError as err:
        raise UsageError(str(err)) from err
    from xsv_jax.parallel.distributed import share

    mine = jobs[share(len(jobs), index, count)]
    if count > 1:
        Console.from_args(args).info(
            f"{PROG}: process {index} of {count}: {len(mine)} of {len(jobs)} inputs"
            + (f" ({', '.join(str(x) for x, _ in mine)})" if mine else "")
        )
    for _, out_dir in mine:
        check_out_dir(out_dir)
        claim_out_dir(out_dir, args)
    loaded = []

    def model():  # loaded once, after the first input opened (its errors come first)
        if not loaded:
            loaded.append(load_model(args.checkpoint, args.config, args.seed, args.precision, args.random_weights))
        return loaded[0]

    job = (
        None
        if len(jobs) == 1 and count == 1 and not args.input_list and not args.distributed
        else {"inputs": len(jobs), "process_index": index, "process_count": count}
    )
    summaries = []
    for path, out_dir in mine:
        summaries.append(run(args, path, out_dir, exports=exports, model=model, job=job))
        if summaries[-1]["interrupted"]:
            break
    return summaries


def run(
    args: argparse.Namespace,
    path: Optional[str] = None,
    out_dir: Optional[pathlib.Path] = None,
    *,
    exports: Optional[tuple] = None,
    model=None,
    job: Optional[dict] = None,
    view=None,
) -> dict:
    """Streams one input into ``out_dir`` and writes its outputs; returns the summary.

    Without ``exports`` (the checked settings) it runs ``args`` as a one-input invocation
    (``path`` and ``out_dir`` from ``args``). ``model``: a callable giving ``load_model``'s result
    (default: load it here); ``job``: recorded as the summary's ``"job"`` (a run over a list);
    ``view``: an open :class:`~xsv_jax.io.view.LiveView` to feed (left open; else ``--view``'s own).
    """
    import jax

    from xsv_jax import images as image_utils

    if exports is None:
        exports = check_settings(args)
        ((path, out_dir),) = list_inputs(args)[:1]
    out_dir = pathlib.Path(args.out) if out_dir is None else out_dir
    check_out_dir(out_dir)
    claim_out_dir(out_dir, args)
    cache = cache_from_args(args)
    size = args.size or (DEFAULT_SIZE_CHECKPOINT if args.checkpoint else DEFAULT_SIZE_DEMO)
    max_frames = args.max_frames
    if path is None and args.camera is None and max_frames is None:
        max_frames = DEFAULT_SCENE_FRAMES
    console = Console.from_args(args)
    if path is not None:
        check_input_kind(path)
    if args.camera is not None:
        check_camera(args.camera)
    source = open_source(
        path,
        size,
        camera=args.camera,
        start=args.start,
        stride=args.stride,
        max_frames=max_frames,
        frame_cap=None if args.no_frame_cap else image_utils.DEFAULT_FRAME_CAP,
    )
    folder_files = None
    if source.kind == "image_folder":
        folder_files = [p.name for p in image_utils.list_image_files(source.path)]
    params, config, model_info = (
        load_model(args.checkpoint, args.config, args.seed, args.precision, args.random_weights)
        if model is None
        else model()
    )
    n_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
    console.info(
        f"{PROG}: streaming {source.kind}{' ' + safe_files.printable(source.path) if source.path else ''}"
        + (f" ({source.length} frames at most)" if source.length is not None else " (until its end or Ctrl-C)")
    )
    if model_info["random"]:
        console.result(RANDOM_WARNING)
    console.info(
        f"model: {model_info['weights']} ({n_params / 1e6:.1f} M params); cache {cache.policy}, max_tokens "
        f"{cache.max_tokens}, quant {cache.quant}"
    )
    from xsv_jax.cli import COMPILE_CACHE

    console.debug(
        f"compilation cache: {COMPILE_CACHE.dir if COMPILE_CACHE.enabled else 'off'}; settings: "
        + ", ".join(f"{k}={v}" for k, v in sorted(vars(args).items()) if v not in (None, False, []))
    )

    own_view = view is None
    view = open_view(args) if own_view else view
    try:
        state_extra = {"args": {k: v for k, v in vars(args).items() if k != "resume"}, "input": path}
        return _stream_and_write(
            args,
            params,
            config,
            cache,
            source,
            out_dir,
            exports,
            folder_files,
            max_frames,
            model_info,
            n_params,
            view,
            job,
            state_extra=state_extra,
        )
    finally:
        if view is not None and own_view:
            view.close()


def _stream_and_write(
    args,
    params,
    config,
    cache,
    source,
    out_dir,
    exports,
    folder_files,
    max_frames,
    model_info,
    n_params,
    view,
    job,
    state_extra=None,
) -> dict:
    """The stream and the outputs of :func:`run`, feeding ``view`` (a LiveView or None) as it goes;
    ``job`` (or None) is recorded as the summary's ``"job"``."""
    import xsv_jax
    from xsv_jax.cli import COMPILE_CACHE

    per_step = resolve_frames_per_step(args, source)
    console = Console.from_args(args)
    res = stream_to_store(
        params,
        config,
        cache,
        source,
        out_dir,
        chunk_frames=args.chunk_frames,
        frames_per_step=per_step,
        progress=not args.no_progress and console.progress,
        on_frame=None if view is None else view_feeder(view),
        on_chunk=lambda arrays: console.debug(
            f"{PROG}: wrote frames {int(arrays['frame_index'][0])}..{int(arrays['frame_index'][-1])}"
        ),
        keep=parse_keep(args.keep),
        compress=args.compress,
        state_every=state_every(args, cache),
        state_extra=state_extra,
        resume=bool(args.resume),
    )
    s, (h, w), latency, state = res["frames"], res["image_hw"], res["latency_ms"], res["state"]
    if res["interrupted"]:
        print(f"{PROG}: interrupted after {s} frames; writing the outputs of those", file=sys.stderr)
    if res["resumed_from"]:
        console.info(
            f"{PROG}: resumed after frame {res['resumed_from']} of the store; {s - res['resumed_from']} "
            f"frames streamed now"
        )
    timings = timing_summary(latency, per_step)
    console.info(
        f"{s} frames of {h}x{w}, {config.tokens_per_frame((h, w))} tokens per frame, {per_step} a step; "
        f"first {'frame' if per_step == 1 else 'step'} {timings['first_frame_s']:.2f} s (includes the jit compile)"
        + (
            f"; then {timings['steady_ms_mean']:.1f} ms per frame ({timings['steady_fps']:.1f} fps)"
            if timings["steady_ms_mean"] is not None
            else ""
        )
    )
    console.info(xsv_jax.memory_summary(state))
    in_use = cache_bytes_in_use(state)
    console.info(
        f"  in use after {s} frames: {format_bytes(in_use['total'])} ({res['cache_len_last']} global tokens per layer)"
    )
    outputs = write_outputs(out_dir, exports, args, (h, w), folder_files)
    summary = {
        "input": source.info(),
        "frames": s,
        "interrupted": res["interrupted"],
        "image_hw": [h, w],
        "start": args.start,
        "stride": args.stride,
        "max_frames": max_frames,
        "model": dict(model_info, num_params=n_params),
        "tokens_per_frame": config.tokens_per_frame((h, w)),
        "cache": {
            "policy": cache.policy,
            "max_tokens": cache.max_tokens,
            "pool_size": cache.pool_size,
            "quant": cache.quant,
            "bits": cache.bits,
            "group_size": cache.group_size,
        },
        "timings": timings,
        "cache_bytes_allocated": xsv_jax.cache_nbytes(state),
        "cache_bytes_in_use": in_use,
        "cache_len_last": res["cache_len_last"],
        "compile_cache": COMPILE_CACHE.snapshot(),
        **outputs,
    }
    if job is not None:
        summary["job"] = dict(job)
    summary["files"]["summary"] = "summary.json"
    if view is not None:
        summary["view"] = {"url": view.url, "frames": len(view.frames), "points_per_frame": view.points_per_frame}
    if res["resumed_from"]:
        summary["resumed_from"] = res["resumed_from"]
    if state_every(args, cache) and (out_dir / STATE_FILE).exists():
        summary["files"]["state"] = STATE_FILE
    stored = read_manifest(out_dir / "frames")["keys"]
    if source.ground_truth is not None and {"depth", "world_points"} <= set(stored):
        summary["ground_truth"] = ground_truth_errors(out_dir / "frames", s, source.ground_truth)
        console.result(
            format_accuracy(summary["ground_truth"]) + (" -- of RANDOM weights" if model_info["random"] else "")
        )
    text = json.dumps(summary, indent=1)
    safe_files.atomic_write(out_dir / "summary.json", lambda f: f.write(text), mode="w")
    console.result(
        f"wrote {safe_files.printable(out_dir)}: {', '.join(summary['files'].values())} "
        f"({summary['point_cloud']['points']} points)"
    )
    if summary.get("refused"):
        raise UsageError(next(iter(summary["refused"].values())))
    if view is not None and not args.view_exit and not res["interrupted"]:
        console.result(f"{PROG}: the live view stays up at {view.url}; Ctrl-C to quit")
        wait_for_interrupt()
    return summary


def wait_for_interrupt() -> None:
    """Returns at Ctrl-C (the live view serves meanwhile)."""
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass


# ----------------------------------------------------------------------------- live view


def check_view_args(args) -> None:
    """Raises UsageError for bad ``--view-*`` settings (checked before any work)."""
    if not 0 <= args.view_port <= 65535:
        raise UsageError(f"--view-port must be in [0, 65535], got {args.view_port}")
    if args.view_points < 1:
        raise UsageError(f"--view-points must be >= 1, got {args.view_points}")
    if args.view:
        try:
            import viser  # noqa: F401
        except ImportError as err:
            raise UsageError("--view needs viser: pip install viser (the view extra)") from err


def open_view(args):
    """The :class:`~xsv_jax.io.view.LiveView` of ``--view`` (its address printed), or None."""
    if not args.view:
        return None
    from xsv_jax.io.view import LiveView

    try:
        view = LiveView(
            args.view_host,
            args.view_port,
            points_per_frame=args.view_points,
            conf_percentile=args.conf_percentile,
            seed=args.seed,
        )
    except OSError as err:
        raise UsageError(f"--view: cannot serve on {args.view_host}:{args.view_port}: {_one_line(err)}") from err
    Console.from_args(args).result(f"live view: {view.url}")
    warn_if_public(args.view_host, view.url)
    return view


def warn_if_public(host: str, url: str) -> None:
    """Warns when ``--view-host`` serves on every interface, with the address others reach."""
    if host not in ("0.0.0.0", "::", ""):
        return
    import socket
    import urllib.parse

    name = socket.gethostname()
    try:
        address = socket.gethostbyname(name)
    except OSError:
        address = name
    port = urllib.parse.urlsplit(url).port
    warnings.warn(
        f"--view-host {host or '0.0.0.0'} serves the live view on every network interface: "
        f"anyone who can reach this machine can watch it at http://{address}:{port} "
        f"(use 127.0.0.1, the default, to keep it local)"
    )


def view_feeder(view):
    """``on_frame`` for :func:`stream_to_store`: each valid frame's points and camera to ``view``."""

    def feed(row):
        if not bool(row["frame_valid"]):
            return
        extr, intr = cameras(row["pose_enc"][None], row["images"].shape[:2])
        view.add_frame(
            row["world_points"], row["world_points_conf"], row["images"], extr[0], intr[0], int(row["frame_index"])
        )

    return feed


def check_input_kind(path: str) -> None:
    """Raises UsageError for an input file that is neither an image nor a video by its suffix
    (a folder is checked when it is listed; a missing path when it is opened)."""
    from xsv_jax.images import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS

    p = pathlib.Path(path)
    if not p.is_file():
        return
    known = tuple(dict.fromkeys((*IMAGE_EXTENSIONS, ".gif", ".apng", *VIDEO_EXTENSIONS)))
    if p.suffix.lower() not in known:
        raise UsageError(
            f"{p} is not an image or a video (its suffix {p.suffix or '(none)'!r} is none of {' '.join(known)})"
        )


def check_camera(device: int) -> None:
    """Raises UsageError for a capture device that cannot exist, before OpenCV is asked (on
    Linux: no ``/dev/videoN``), and keeps OpenCV's own log to errors (its warnings about a
    device that does not open would come before the one-line error)."""
    if device < 0:
        raise UsageError(f"--camera must be >= 0, got {device}")
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")  # read when cv2 is imported
    if sys.platform.startswith("linux") and not os.path.exists(f"/dev/video{device}"):
        raise UsageError(f"cannot open capture device {device}: there is no /dev/video{device}")
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # imported before: set it now
    except (ImportError, AttributeError):
        pass


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one ``xsv-stream: warning: ...`` line on stderr (no source location)."""
    print(f"{PROG}: warning: {_one_line(message)}", file=sys.stderr)


def main(argv=None) -> int:
    """Entry point of ``xsv-stream``; returns the exit code (0 ok, 2 user error, 130 interrupted)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse: --help (0) or a usage error (2, one line: cli.ArgumentParser)
        return int(exit_.code or 0)
    console = Console.from_args(args)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            if not console.warnings:
                warnings.simplefilter("ignore")
            if args.resume:
                args = resume_args(args, parser)
            enable_compile_cache(not args.no_compile_cache)
            console.configure_jax()
            summaries = run_all(args)
    except UsageError as err:
        print(f"{PROG}: error: {safe_files.printable(str(err))}", file=sys.stderr)
        return 2
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError, ValueError, ImportError) as err:
        print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before the stream started, or while writing the final outputs
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    return 130 if any(s["interrupted"] for s in summaries) else 0


if __name__ == "__main__":
    sys.exit(main())
