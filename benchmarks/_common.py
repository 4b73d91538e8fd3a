"""Helpers shared by the benchmark scripts: the side-by-side driver, both runners and the
``xsv-stream`` benchmarks (standard library only).

The reference runner runs in a torch environment without xsv_jax or JAX, so nothing here may
import either.
"""

from __future__ import annotations

import os
import pathlib
import resource
import statistics
import subprocess
import sys
from typing import Optional, Sequence

RUN_SCHEMA = "xsv-side-by-side-run/1"
RESULT_SCHEMA = "xsv-side-by-side/1"
POLICIES = ("unbounded", "xstream_prune", "xstream_int4")
COMPONENTS = ("patch_embed", "frame_blocks", "global_blocks", "camera_head", "depth_head", "point_head")
# keys every runner's JSON holds (see docs/benchmark.md)
RUN_KEYS = (
    "schema",
    "impl",
    "policy",
    "frames",
    "image_hw",
    "tokens_per_frame",
    "threads",
    "max_tokens",
    "pool_size",
    "latency_s",
    "first10_median_s",
    "last10_median_s",
    "components_s",
    "components_note",
    "peak_rss_bytes",
    "stream_peak_rss_bytes",
    "load_s",
    "compile_s",
    "versions",
)


def xsv_env() -> dict:
    """This environment with the repository root first on ``PYTHONPATH``, for an xsv_jax child
    process (the benchmarks run from a checkout, installed or not)."""
    root = str(pathlib.Path(__file__).resolve().parents[1])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def pin_threads(threads: Optional[int]) -> list[int]:
    """Restricts this process to the first ``threads`` CPUs it may run on; returns the CPU set.

    Call it before importing torch or JAX: XLA sizes its CPU thread pool from the affinity
    mask when it starts, and the affinity also caps any OpenMP pool.
    """
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if threads and allowed and threads < len(allowed):
        os.sched_setaffinity(0, allowed[:threads])
        allowed = allowed[:threads]
    return allowed


def peak_rss_bytes() -> int:
    """Peak resident set size of this process so far (``getrusage``; kB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def reset_peak_rss() -> bool:
    """Resets the kernel's peak-RSS counter (Linux ``clear_refs``), so a later reading covers
    only what follows; False where that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def hwm_rss_bytes() -> Optional[int]:
    """Peak RSS since the last :func:`reset_peak_rss` (``VmHWM``), or None off Linux."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def median_of(values: Sequence[float]) -> Optional[float]:
    return float(statistics.median(values)) if values else None


def first_last(latency: Sequence[float], k: int = 10) -> tuple[Optional[float], Optional[float]]:
    """Medians of the first ``k`` and of the last ``k`` frames."""
    return median_of(list(latency[:k])), median_of(list(latency[-k:]))


def validate_run(run: dict) -> None:
    """Raises ValueError unless ``run`` has the runner schema (keys, per-frame list, components)."""
    missing = [k for k in RUN_KEYS if k not in run]
    if missing:
        raise ValueError(f"run JSON lacks {missing}")
    if run["schema"] != RUN_SCHEMA:
        raise ValueError(f"unexpected schema {run['schema']!r}")
    if run["policy"] not in POLICIES:
        raise ValueError(f"unknown policy {run['policy']!r}")
    if len(run["latency_s"]) != run["frames"]:
        raise ValueError("latency_s must hold one entry per frame")
    unknown = [k for k in run["components_s"] if k not in COMPONENTS]
    if unknown:
        raise ValueError(f"unknown components {unknown}")


#: The outputs a run saves with ``--outputs`` (``[S, ...]`` float32 each), compared across runs.
OUTPUTS = ("pose_enc", "depth", "world_points")


def save_outputs(path, per_frame: dict, prefix: str = "") -> None:
    """``{name: [frame arrays]}`` -> one ``.npz`` (adding to what ``path`` holds, keys ``prefix + name``)."""
    import numpy as np

    path = pathlib.Path(path)
    held = dict(np.load(path)) if path.exists() and prefix else {}
    held.update({prefix + k: np.stack([np.asarray(x, np.float32) for x in v]) for k, v in per_frame.items()})
    np.savez(path, **held)


def relative_error(a, b) -> float:
    """``||a - b|| / ||b||`` over all elements (float64)."""
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


#: Runs ``xsv-stream`` in-process and prints its exit code and peak RSS as the last line.
_CLI_CHILD = """
import json, resource, sys
from xsv_jax.cli.stream import main
rc = main(sys.argv[1:])
print("RESULT " + json.dumps({"rc": rc, "peak_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def run_xsv_stream(argv: Sequence[str]) -> int:
    """``xsv-stream argv`` in a fresh process; its peak RSS in bytes (RuntimeError, with its
    stderr, when it fails)."""
    import json

    proc = subprocess.run([sys.executable, "-c", _CLI_CHILD, *argv], capture_output=True, text=True, check=False)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
    result = None if line is None else json.loads(line[len("RESULT ") :])
    if result is None or result["rc"] != 0:
        raise RuntimeError(f"xsv-stream {' '.join(argv)} failed:\n{proc.stderr[-2000:]}")
    return result["peak_rss_kib"] * 1024
