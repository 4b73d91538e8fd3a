"""``xsv-bench``: per-frame latency, cache memory and FLOPs as a stream grows, per cache policy.

Usage::

    xsv-bench [--small] [--frames N] [--size H W] [--max-tokens T] [--policies P ...]
              [--report-frames F ...] [--resume] [--floor] [--json PATH]

For each policy -- every registered cache policy unquantized (``unbounded``: StreamVGGT;
``xstream_prune``: XStreamVGGT top-k pruning; ``sliding_window``; ``sink_window``;
``infinite``: InfiniteVGGT; ``ovggt``: OVGGT) and the packed INT4 KCVT runs
``xstream_int4``, ``infinite_int4`` and ``ovggt_int4`` -- the
synthetic scene is streamed frame by frame with ``stream_step``. The first call of each
policy (on a throwaway state) is timed as the compile step; the measured stream then starts
again from an empty state, every step timed with ``jax.block_until_ready``. Each frame's row
holds its latency, the cache's valid tokens and bytes in use (and allocated), the model FLOPs
(:func:`xsv_jax.model.flops.flops_per_frame` at the keys actually attended) and the achieved FLOP/s.

The default model is the released architecture (random weights, no track head) at 112 x 154;
``--small`` uses the built-in tiny model at 56 x 84 for quick runs. Prints a table and writes
JSON (default ``bench_results/bench.json``), rewritten after each policy; ``--resume`` keeps
every policy an earlier run of the same settings wrote there (asked for again or not) and runs
only the asked-for policies it lacks, so a long benchmark can be taken in pieces, one policy a
run. At the report frames (``--report-frames``, default 1, 2, 4, ... and N) the summary gives
each policy's latency (the median over the 11 frames around the report frame) and cache bytes,
their ratios to ``unbounded``'s, and the latency relative to the first report frame (a bounded
policy's flatness once its budget is full). ``--floor`` adds each step's floor at the report
frames: its matrix products alone at this host's measured rate (:mod:`xsv_jax.model.floor`).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time
from typing import Optional, Sequence

import numpy as np

from xsv_jax.cli import cache_config
from xsv_jax.kvcache.policies import policy_names
from xsv_jax.model.config import ModelConfig
from xsv_jax.model.network import random_params
from xsv_jax.stream import cache_bytes_in_use, format_bytes

__all__ = [
    "DEFAULT",
    "POLICIES",
    "SCHEMA",
    "SMALL",
    "bench_policy",
    "build_parser",
    "format_table",
    "machine_info",
    "main",
    "measure_floor",
    "policy_cache",
    "report_frames",
    "run",
    "run_benchmark",
    "summarize",
]

PROG = "xsv-bench"
SCHEMA = "xsv-bench/1"


#: The policies run again with packed INT4 KCVT storage (``<name>_int4``).
INT4_RUNS = ("xstream", "infinite", "ovggt")
#: Frames on each side of a report frame whose median latency the summary reports.
LATENCY_WINDOW = 5


def _benchmark_runs() -> dict[str, dict]:
    """Every registered cache policy unquantized (``xstream`` as ``xstream_prune``), plus
    ``xstream_int4``, ``infinite_int4`` and ``ovggt_int4`` (packed INT4 KCVT)."""
    runs = {("xstream_prune" if name == "xstream" else name): dict(policy=name, quant=None) for name in policy_names()}
    for name in INT4_RUNS:
        if name in policy_names():
            runs[f"{name}_int4"] = dict(policy=name, quant="KCVT")
    return runs


RUNS = _benchmark_runs()
POLICIES = tuple(RUNS)
DEFAULT = {"image_hw": (112, 154), "frames": 16}
SMALL = {"image_hw": (56, 84), "frames": 8}


def policy_cache(name: str, max_tokens: int, pool_size: int = 16):
    """The :class:`~xsv_jax.CacheConfig` of a benchmark policy name (see ``POLICIES``)."""
    if name not in RUNS:
        raise ValueError(f"unknown benchmark policy {name!r}; expected one of {POLICIES}")
    return cache_config(max_tokens=max_tokens, pool_size=pool_size, **RUNS[name])


def report_frames(n: int) -> list[int]:
    """1-based frames the table reports: 1, 2, 4, 8, ... and ``n``."""
    out, f = [], 1
    while f < n:
        out.append(f)
        f *= 2
    return out + [n]


def default_max_tokens(config, image_hw) -> int:
    """Twice a frame's tokens: the paper's budget (2048 at 1041 tokens per frame) relative to a frame."""
    return 2 * config.tokens_per_frame(image_hw)


def _step(params, state, frame, config, cache):
    import jax

    import xsv_jax

    t0 = time.perf_counter()
    state, out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
    out = jax.block_until_ready(out)
    return state, out, time.perf_counter() - t0


def bench_policy(params, config, cache, video: np.ndarray, *, progress: bool = False) -> dict:
    """Streams ``video`` [S,H,W,3] under ``cache``; returns the compile time and per-frame rows."""
    from tqdm import tqdm

    import xsv_jax
    from xsv_jax.model.flops import flops_per_frame, stream_keys

    s, h, w, _ = video.shape
    max_frames = None if cache.bounded else s
    fresh = lambda: xsv_jax.init_state(config, cache, image_hw=(h, w), max_frames=max_frames)  # noqa: E731
    _, _, first_call = _step(params, fresh(), video[0], config, cache)  # compile + one step
    state, n, prev_len, rows = fresh(), config.tokens_per_frame((h, w)), 0, []
    for t in tqdm(range(s), desc=cache.policy, unit="frame", disable=not progress, file=sys.stderr):
        state, out, dt = _step(params, state, video[t], config, cache)
        keys = prev_len + n  # the valid cache before this frame + its own tokens
        cam_keys = stream_keys(config, cache, (h, w), t)[1]
        prev_len = int(out["cache_len"])
        flops = flops_per_frame(config, (h, w), keys, cam_keys or None)["total"]
        rows.append(
            {
                "frame": t + 1,
                "latency_ms": 1e3 * dt,
                "cache_len": prev_len,
                "keys_attended": keys,
                "cache_bytes": cache_bytes_in_use(state)["total"],
                "cache_bytes_allocated": xsv_jax.cache_nbytes(state)["total"],
                "flops": flops,
                "flops_per_s": flops / dt,
            }
        )
    return {
        "cache": {
            "policy": cache.policy,
            "max_tokens": cache.max_tokens,
            "pool_size": cache.pool_size,
            "quant": cache.quant,
            "bits": cache.bits,
            "group_size": cache.group_size,
        },
        "first_call_s": first_call,
        "compile_s": max(first_call - rows[0]["latency_ms"] / 1e3, 0.0),
        "mean_latency_ms": float(np.mean([r["latency_ms"] for r in rows])),
        "mean_flops_per_s": float(np.mean([r["flops_per_s"] for r in rows])),
        "rows": rows,
    }


def machine_info() -> dict:
    """Where the benchmark ran."""
    import jax

    dev = jax.devices()[0]
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "python": platform.python_version(),
    }


def run_benchmark(
    config,
    params,
    *,
    image_hw: Sequence[int],
    frames: int,
    max_tokens: Optional[int] = None,
    policies: Sequence[str] = POLICIES,
    pool_size: int = 16,
    model_name: str = "custom",
    progress: bool = False,
    report: Optional[Sequence[int]] = None,
    previous: Optional[dict] = None,
    on_policy=None,
    floor: bool = False,
) -> dict:
    """Benchmarks ``policies`` on the synthetic scene; returns the JSON-able result.

    Args:
      config, params: the model.
      image_hw: frame size (multiples of 14).
      frames: N, the stream's length.
      max_tokens: the bounded policies' budget (default :func:`default_max_tokens`).
      policies: names from ``POLICIES``.
      model_name: recorded in the result.
      report: the 1-based frames the tables and the summary report (default
        :func:`report_frames`).
      previous: an earlier result of the same settings (:func:`compatible`): its policies are
        kept (first, in its order), and those of ``policies`` it holds are not run again.
      on_policy: called with the result after each policy (the CLI writes the JSON there).
      floor: time this host's matrix products of each policy's step at the report frames and
        add its floor (:func:`measure_floor`): right after the policy's stream, or (a policy of
        ``previous`` without one) after the runs. A floor ``previous`` holds is kept.

    Returns:
      ``{"schema", "machine", "model", "frames", "max_tokens", "pool_size", "report_frames",
      "policies": {name: {"cache", "first_call_s", "compile_s", "mean_latency_ms",
      "mean_flops_per_s", "rows": [{"frame", "latency_ms", "cache_len", "keys_attended",
      "cache_bytes", "cache_bytes_allocated", "flops", "flops_per_s"}, ...]}}, "floor",
      "summary"}`` (``floor``: ``{"policies": {name: measure_floor's result}}``, only with
      ``floor`` or from ``previous``; ``summary``: :func:`summarize`).
    """
    import jax

    from xsv_jax.scene import synthetic_scene

    image_hw = tuple(int(x) for x in image_hw)
    max_tokens = max_tokens or default_max_tokens(config, image_hw)
    report = sorted({int(f) for f in report}) if report else report_frames(frames)
    if report[0] < 1 or report[-1] > frames:
        raise ValueError(f"--report-frames must lie in [1, {frames}], got {report}")
    video = synthetic_scene(num_frames=frames, image_hw=image_hw)["images"]
    result = {
        "schema": SCHEMA,
        "machine": machine_info(),
        "model": {
            "name": model_name,
            "num_params": int(sum(np.prod(x.shape) for x in jax.tree.leaves(params))),
            "image_hw": list(image_hw),
            "tokens_per_frame": config.tokens_per_frame(image_hw),
            "weights": "random",
        },
        "frames": frames,
        "max_tokens": max_tokens,
        "pool_size": pool_size,
        "report_frames": report,
        "policies": {},
    }
    done = {} if previous is None else previous["policies"]
    result["policies"].update(done)  # every policy it holds, asked for again or not
    if previous is not None and previous.get("floor", {}).get("policies"):
        _floors(result).update(previous["floor"]["policies"])
    for name in (p for p in policies if p not in done):
        cache = policy_cache(name, max_tokens, pool_size)
        result["policies"][name] = bench_policy(params, config, cache, video, progress=progress)
        if floor:  # right after the stream: the host's speed drifts
            _floors(result)[name] = measure_floor(config, result, name, "after its stream", progress=progress)
        result["summary"] = summarize(result)
        if on_policy is not None:
            on_policy(result)
    for name in result["policies"]:  # kept policies without one: measured now
        if floor and name not in _floors(result):
            _floors(result)[name] = measure_floor(config, result, name, "later", progress=progress)
    result["summary"] = summarize(result)
    return result


def _floors(result: dict) -> dict:
    """``result["floor"]["policies"]`` (made empty when missing)."""
    return result.setdefault("floor", {"policies": {}})["policies"]


def _report_products(config, result: dict, name: str) -> dict:
    """Report frame (a string) -> the matrix products of policy ``name``'s step there."""
    from xsv_jax.model.floor import step_products
    from xsv_jax.model.flops import stream_keys

    image_hw = result["model"]["image_hw"]
    cache = policy_cache(name, result["max_tokens"], result["pool_size"])
    rows = result["policies"][name]["rows"]
    return {
        str(f): step_products(
            config, image_hw, rows[f - 1]["keys_attended"], stream_keys(config, cache, image_hw, f - 1)[1] or None
        )
        for f in result["report_frames"]
    }


def measure_floor(config, result: dict, name: str, when: str, *, progress: bool = False) -> dict:
    """Policy ``name``'s floor at the report frames (:mod:`xsv_jax.model.floor`): its step's
    matrix products timed alone on this host, float32 and with bfloat16 dense layers.

    Returns ``{"measured": when, "seconds": {dtype: [[batch, m, k, n, layout, spatial, s],
    ...]}, "ms": {frame: {"float32": ms, "bfloat16": ms}}}``.
    """
    from xsv_jax.model import floor

    per_frame = _report_products(config, result, name)
    every = [p for ps in per_frame.values() for p in ps]
    seconds = {}
    for dtype in ("float32", "bfloat16"):
        shapes = {p.shape for p in every if floor.product_dtype(p, dtype) == dtype}
        seconds[dtype] = floor.measure(shapes, dtype, progress=progress)
    return {
        "measured": when,
        "seconds": {dtype: [[*shape, s] for shape, s in by.items()] for dtype, by in seconds.items()},
        "ms": {f: {d: 1e3 * floor.floor_seconds(ps, seconds, d) for d in seconds} for f, ps in per_frame.items()},
    }


#: What two results must share for one to resume the other.
SETTINGS = ("schema", "frames", "max_tokens", "pool_size")
MODEL_SETTINGS = ("name", "num_params", "image_hw", "tokens_per_frame", "seed")


def compatible(previous: dict, result_settings: dict) -> Optional[str]:
    """None when ``previous`` (a result) was made with ``result_settings`` (the keys of
    :data:`SETTINGS`, and ``model`` with those of :data:`MODEL_SETTINGS`); else what differs."""
    for key in SETTINGS:
        if previous.get(key) != result_settings.get(key):
            return f"{key} {previous.get(key)!r} (now {result_settings.get(key)!r})"
    for key in MODEL_SETTINGS:
        if previous.get("model", {}).get(key) != result_settings["model"].get(key):
            return f"model {key} {previous.get('model', {}).get(key)!r} (now {result_settings['model'].get(key)!r})"
    return None


def _window_median(rows: list, frame: int) -> float:
    """Median latency (ms) of the frames within :data:`LATENCY_WINDOW` of ``frame`` (1-based)."""
    lo, hi = max(frame - 1 - LATENCY_WINDOW, 0), min(frame + LATENCY_WINDOW, len(rows))
    return float(np.median([r["latency_ms"] for r in rows[lo:hi]]))


def _trend(rows: list, lo: int, hi: int):
    """The least-squares line of latency (ms) against frame over frames ``lo..hi`` (1-based), as
    a function of the frame (constant when ``lo == hi``)."""
    frames = np.arange(lo, hi + 1, dtype=np.float64)
    latency = np.array([r["latency_ms"] for r in rows[lo - 1 : hi]], np.float64)
    if hi == lo:
        return lambda f: float(latency[0])
    slope, intercept = np.polyfit(frames, latency, 1)
    return lambda f: float(intercept + slope * f)


def summarize(result: dict) -> dict:
    """Per policy and report frame ``F``: ``latency_ms`` (the median of the frames within
    :data:`LATENCY_WINDOW` of ``F``), ``cache_bytes`` (in use after ``F``), their ratios to
    ``unbounded``'s (``unbounded_latency_ratio`` = unbounded / this, ``unbounded_cache_ratio``
    likewise; absent without an ``unbounded`` run) and ``latency_vs_first`` (this latency over
    the first report frame's), ``trend_vs_first`` (the least-squares line through every frame's
    latency from the first report frame to the last, at this frame over at the first: a
    flatness reading that a few minutes of a host's drift move less than an 11-frame median;
    1 at the first frame, and everywhere with one report frame); with a ``floor``
    (:func:`measure_floor`) also ``floor_ms``, ``floor_bf16_ms`` and ``over_floor`` (the latency
    over the float32 floor). Keys are the report frames as strings (JSON)."""
    report = result["report_frames"]
    out = {}
    for name, res in result["policies"].items():
        rows, per = res["rows"], {}
        first = _window_median(rows, report[0])
        line = _trend(rows, report[0], report[-1])
        for f in report:
            per[str(f)] = {
                "latency_ms": _window_median(rows, f),
                "cache_bytes": rows[f - 1]["cache_bytes"],
                "latency_vs_first": _window_median(rows, f) / first,
                "trend_vs_first": line(f) / line(report[0]),
            }
            floor = result.get("floor", {}).get("policies", {}).get(name, {}).get("ms", {}).get(str(f))
            if floor is not None:
                per[str(f)].update(
                    floor_ms=floor["float32"],
                    floor_bf16_ms=floor["bfloat16"],
                    over_floor=per[str(f)]["latency_ms"] / floor["float32"],
                )
        out[name] = per
    if "unbounded" in out:
        base = out["unbounded"]
        for per in out.values():
            for f, row in per.items():
                row["unbounded_latency_ratio"] = base[f]["latency_ms"] / row["latency_ms"]
                row["unbounded_cache_ratio"] = base[f]["cache_bytes"] / row["cache_bytes"]
    return out


def format_table(result: dict) -> str:
    """The printed tables: rows at the report frames, then one summary line per policy."""
    mib = lambda b: b / 2**20  # noqa: E731
    head = (
        f"{'policy':<15}{'frame':>6}{'latency ms':>12}{'cache tok':>11}{'in use MiB':>12}"
        f"{'alloc MiB':>11}{'GFLOP':>9}{'GFLOP/s':>9}"
    )
    lines = [head, "-" * len(head)]
    for name, res in result["policies"].items():
        for r in res["rows"]:
            if r["frame"] in result["report_frames"]:
                lines.append(
                    f"{name:<15}{r['frame']:>6}{r['latency_ms']:>12.1f}{r['cache_len']:>11}"
                    f"{mib(r['cache_bytes']):>12.2f}{mib(r['cache_bytes_allocated']):>11.2f}"
                    f"{r['flops'] / 1e9:>9.1f}{r['flops_per_s'] / 1e9:>9.1f}"
                )
    summary = result.get("summary") or summarize(result)
    head3 = (
        f"{'policy':<15}{'frame':>6}{'median ms':>11}{'vs frame ' + str(result['report_frames'][0]):>14}"
        f"{'trend vs it':>13}"
        f"{'unbounded/this ms':>19}{'unbounded/this bytes':>22}"
    )
    lines += ["", head3, "-" * len(head3)]
    for name, per in summary.items():
        for f, row in per.items():
            ratio = lambda key: f"{row[key]:.2f}" if key in row else "-"  # noqa: E731
            lines.append(
                f"{name:<15}{f:>6}{row['latency_ms']:>11.1f}{row['latency_vs_first']:>14.2f}"
                f"{row['trend_vs_first']:>13.2f}"
                f"{ratio('unbounded_latency_ratio'):>19}{ratio('unbounded_cache_ratio'):>22}"
            )
    if any("floor_ms" in row for per in summary.values() for row in per.values()):
        head4 = f"{'policy':<15}{'frame':>6}{'median ms':>11}{'floor ms':>10}{'this/floor':>12}{'bf16 floor ms':>15}"
        lines += ["", "floor: the step's matrix products alone at this host's rate (xsv_jax.model.floor)"]
        lines += [head4, "-" * len(head4)]
        for name, per in summary.items():
            when = result["floor"]["policies"].get(name, {}).get("measured", "")
            for f, row in per.items():
                if "floor_ms" in row:
                    lines.append(
                        f"{name:<15}{f:>6}{row['latency_ms']:>11.1f}{row['floor_ms']:>10.1f}"
                        f"{row['over_floor']:>12.2f}{row['floor_bf16_ms']:>15.1f}  floor measured {when}"
                    )
    head2 = f"{'policy':<15}{'compile s':>10}{'mean ms/frame':>15}{'final in use':>14}{'GFLOP/s':>9}"
    lines += ["", head2, "-" * len(head2)]
    for name, res in result["policies"].items():
        lines.append(
            f"{name:<15}{res['compile_s']:>10.1f}{res['mean_latency_ms']:>15.1f}"
            f"{format_bytes(res['rows'][-1]['cache_bytes']):>14}{res['mean_flops_per_s'] / 1e9:>9.1f}"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``xsv-bench``."""
    from xsv_jax.cli import ArgumentParser, add_compile_cache_args, add_verbosity_args

    p = ArgumentParser(
        prog=PROG,
        description=(
            "Per-frame latency, cache memory and FLOPs of the streaming model as the stream grows, for every "
            "cache policy (and XStreamVGGT, InfiniteVGGT and OVGGT with packed INT4). Random weights."
        ),
    )
    p.add_argument(
        "--small",
        action="store_true",
        help=f"tiny built-in model at {SMALL['image_hw'][0]}x{SMALL['image_hw'][1]}, {SMALL['frames']} frames (quick)",
    )
    p.add_argument("--config", help="architecture JSON (default: the released StreamVGGT architecture)")
    p.add_argument(
        "--frames", type=int, help=f"stream length N (default {DEFAULT['frames']}; --small {SMALL['frames']})"
    )
    p.add_argument(
        "--size",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        help=f"frame size (default {DEFAULT['image_hw'][0]} {DEFAULT['image_hw'][1]})",
    )
    p.add_argument("--max-tokens", type=int, help="budget of the bounded policies (default: 2 frames' tokens)")
    p.add_argument("--pool-size", type=int, default=16)
    p.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES))
    p.add_argument(
        "--report-frames",
        type=int,
        nargs="+",
        metavar="F",
        help="1-based frames the tables and the summary report (default 1, 2, 4, ... and N)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the policies that --json already holds from a run of the same settings; run the others",
    )
    p.add_argument("--json", default="bench_results/bench.json", help="output JSON (default bench_results/bench.json)")
    p.add_argument(
        "--floor",
        action="store_true",
        help="time this host's matrix products of each policy's step at the report frames (float32, bfloat16), "
        "right after its stream, and print each step's floor beside its latency (with --resume: also for the kept "
        "policies that have none)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    add_verbosity_args(p)
    add_compile_cache_args(p)
    return p


def _model(args):
    import xsv_jax

    if args.config:
        return xsv_jax.ModelConfig.from_json_file(args.config).replace(track_head=None), args.config
    if args.small:
        return ModelConfig.tiny(), "tiny"
    return xsv_jax.ModelConfig().replace(track_head=None), "released StreamVGGT architecture"


def run(args: argparse.Namespace) -> dict:
    """One ``xsv-bench`` invocation from parsed arguments; returns the result."""
    preset = SMALL if args.small else DEFAULT
    frames = args.frames or preset["frames"]
    image_hw = tuple(args.size) if args.size else preset["image_hw"]
    if frames < 1 or any(x <= 0 or x % 14 for x in image_hw):
        raise ValueError("--frames must be >= 1 and --size two positive multiples of 14")
    from xsv_jax.cli import COMPILE_CACHE, Console

    console = Console.from_args(args)
    config, name = _model(args)
    t0 = time.perf_counter()
    params = random_params(config, args.seed)
    console.info(
        f"{PROG}: {name}, random weights ({time.perf_counter() - t0:.1f} s to initialise); "
        f"{frames} frames of {image_hw[0]}x{image_hw[1]} ({config.tokens_per_frame(image_hw)} tokens per frame)"
    )
    path = pathlib.Path(args.json)
    max_tokens = args.max_tokens or default_max_tokens(config, image_hw)
    previous = _previous(path, args, config, params, name, image_hw, frames, max_tokens) if args.resume else None
    if previous is not None:
        kept = list(previous["policies"])
        todo = [p for p in args.policies if p not in previous["policies"]]
        console.info(
            f"{PROG}: resuming {path}: keeping {', '.join(kept) or 'none'}; running {', '.join(todo) or 'none'}"
        )
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(result):
        # a warm persistent cache turns compile_s into the time to read the program back
        result["compile_cache"] = COMPILE_CACHE.snapshot()
        result["model"]["seed"] = args.seed
        path.write_text(json.dumps(result, indent=1))

    result = run_benchmark(
        config,
        params,
        image_hw=image_hw,
        frames=frames,
        max_tokens=max_tokens,
        policies=args.policies,
        pool_size=args.pool_size,
        model_name=name,
        progress=not args.no_progress and console.progress,
        report=args.report_frames,
        previous=previous,
        on_policy=write,
        floor=args.floor,
    )
    write(result)
    console.info(f"bounded policies: max_tokens {result['max_tokens']}; device {result['machine']['device']}")
    console.result(format_table(result))
    console.result(f"wrote {path}")
    return result


def _previous(path: pathlib.Path, args, config, params, name, image_hw, frames, max_tokens) -> Optional[dict]:
    """The earlier result ``--resume`` continues (None when ``path`` does not exist); a clear
    error when it is unreadable or was made with other settings."""
    import jax

    if not path.exists():
        return None
    try:
        previous = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"--resume: cannot read {path}: {err}") from None
    if not isinstance(previous, dict) or not isinstance(previous.get("policies"), dict):
        raise ValueError(f"--resume: {path} is not an {PROG} result")
    now = {
        "schema": SCHEMA,
        "frames": frames,
        "max_tokens": max_tokens,
        "pool_size": args.pool_size,
        "model": {
            "name": name,
            "num_params": int(sum(np.prod(x.shape) for x in jax.tree.leaves(params))),
            "image_hw": list(image_hw),
            "tokens_per_frame": config.tokens_per_frame(image_hw),
            "seed": args.seed,
        },
    }
    differs = compatible(previous, now)
    if differs is not None:
        raise ValueError(f"--resume: {path} was made with other settings: {differs}")
    return previous


def main(argv=None) -> int:
    """Entry point of ``xsv-bench``; returns the exit code (0 ok, 2 bad arguments)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help (0) or a one-line argument error (2)
        return int(exit_.code or 0)
    from xsv_jax.cli import Console, enable_compile_cache

    enable_compile_cache(not args.no_compile_cache)
    Console.from_args(args).configure_jax()
    try:
        run(args)
    except (FileNotFoundError, ValueError) as err:
        print(f"{PROG}: error: {str(err).strip().splitlines()[0]}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
