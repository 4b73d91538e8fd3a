"""The same streaming step at two commits of this repository, side by side on one machine.

::

    python benchmarks/versions.py --before REV [--after REV] [--policies unbounded xstream_int4 ...] \
        [--frames 16] [--rounds 3] [--width 256] [--depth 4] [--size 112 112] [--threads 2] \
        [--out benchmarks/results/versions.json]

Each commit is checked out into a temporary ``git worktree`` and every measurement runs in a
process of its own with that tree first on ``PYTHONPATH`` (the library is not reinstalled).
The child uses the public API only (``ModelConfig.tiny``, ``random_params``, ``init_state``,
``stream_step``, ``stream_scan``, ``CacheConfig``), so any two commits that have it can be
compared. The processes alternate: round ``r`` runs every policy at ``before``, then at
``after``, so slow drift of the machine reaches both sides alike.

Per run: ``stream_step`` over ``--frames`` frames of random pixels (seed 0, the same frames and
weights at both commits), after one throwaway compile; the fastest step of the last half of the
frames (the cache is filling or full there; its median is recorded too), and ``stream_scan``
over the same frames (one compile, then the fastest of three timed calls, divided by the number
of frames). The fastest of several runs is the estimate least moved by other work on a shared
host (another process, a virtual machine's neighbours), which only ever adds time. The table
prints the median over rounds of each side and the ratio after / before.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

#: The cache of each policy name of the table.
POLICIES = {
    "unbounded": {"policy": "unbounded"},
    "xstream_prune": {"policy": "xstream", "quant": None},
    "xstream_int4": {"policy": "xstream", "quant": "KCVT"},
    "sliding": {"policy": "sliding", "quant": None},
    "infinite": {"policy": "infinite", "quant": None},
    "ovggt": {"policy": "ovggt", "quant": None},
}

CHILD = r"""
import json, statistics, sys, time
import numpy as np
import jax
import xsv_jax

a = json.loads(sys.argv[1])
config = xsv_jax.ModelConfig.tiny(width=a["width"], depth=a["depth"])
params = xsv_jax.random_params(config, seed=0)
cache = xsv_jax.CacheConfig(max_tokens=a["max_tokens"], pool_size=a["pool_size"], **a["cache"])
h, w = a["size"]
video = np.random.default_rng(0).random((a["frames"], h, w, 3), dtype=np.float32)

state = xsv_jax.init_state(config, cache, image_hw=(h, w), max_frames=None if cache.bounded else len(video))
jax.block_until_ready(xsv_jax.stream_step(params, state, video[0], config=config, cache=cache))   # compile
state = xsv_jax.init_state(config, cache, image_hw=(h, w), max_frames=None if cache.bounded else len(video))
steps = []
for frame in video:
    start = time.perf_counter()
    state, out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
    jax.block_until_ready(out)
    steps.append(time.perf_counter() - start)

jax.block_until_ready(xsv_jax.stream_scan(params, video, config=config, cache=cache))             # compile
scans = []
for _ in range(3):
    start = time.perf_counter()
    jax.block_until_ready(xsv_jax.stream_scan(params, video, config=config, cache=cache))
    scans.append((time.perf_counter() - start) / len(video))
late = steps[len(steps) // 2:]
print(json.dumps({"step_s": min(late), "step_median_s": statistics.median(late), "scan_s_per_frame": min(scans),
                  "cache_len": int(np.asarray(out["cache_len"]))}))
"""


def _git(*args: str, cwd: pathlib.Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def _run(tree: pathlib.Path, args: dict, threads: int) -> dict:
    """One measurement in a process of its own, on the first ``threads`` CPUs this one may use."""
    env = dict(os.environ, PYTHONPATH=str(tree), JAX_PLATFORMS="cpu")
    cpus = sorted(os.sched_getaffinity(0))[:threads]
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(args)],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        preexec_fn=lambda: os.sched_setaffinity(0, cpus),
    )
    if proc.returncode != 0:
        raise RuntimeError(f"the run at {tree} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--before", required=True, help="the earlier commit (any git revision)")
    parser.add_argument("--after", default="HEAD", help="the later commit (default HEAD)")
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=list(POLICIES))
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--depth", type=int, default=4)
    parser.add_argument("--size", type=int, nargs=2, default=(112, 112), metavar=("H", "W"))
    parser.add_argument("--max-tokens", type=int, default=1024)
    parser.add_argument("--pool-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "benchmarks" / "results" / "versions.json")
    a = parser.parse_args(argv)

    revs = {"before": _git("rev-parse", "--short", a.before), "after": _git("rev-parse", "--short", a.after)}
    child = {
        "width": a.width,
        "depth": a.depth,
        "size": a.size,
        "frames": a.frames,
        "max_tokens": a.max_tokens,
        "pool_size": a.pool_size,
    }
    results = {p: {"before": [], "after": []} for p in a.policies}
    with tempfile.TemporaryDirectory(prefix="xsv-versions-") as tmp:
        trees = {}
        for side, rev in revs.items():
            trees[side] = pathlib.Path(tmp) / side
            _git("worktree", "add", "--detach", str(trees[side]), rev)
        try:
            for r in range(a.rounds):
                for policy in a.policies:
                    for side in ("before", "after"):
                        run = _run(trees[side], dict(child, cache=POLICIES[policy]), a.threads)
                        results[policy][side].append(run)
                        print(
                            f"round {r + 1}/{a.rounds}  {policy:14s} {side:6s} {revs[side]}  "
                            f"step {run['step_s'] * 1e3:8.1f} ms  scan {run['scan_s_per_frame'] * 1e3:8.1f} ms/frame",
                            file=sys.stderr,
                            flush=True,
                        )
        finally:
            for tree in trees.values():
                _git("worktree", "remove", "--force", str(tree))

    rows = []
    for policy, sides in results.items():
        row = {"policy": policy}
        for key in ("step_s", "scan_s_per_frame"):
            b = statistics.median(run[key] for run in sides["before"])
            f = statistics.median(run[key] for run in sides["after"])
            row[key] = {"before": b, "after": f, "ratio": f / b}
        row["cache_len"] = {side: sides[side][-1]["cache_len"] for side in sides}
        rows.append(row)

    print(
        f"\n{revs['before']} -> {revs['after']}: ModelConfig.tiny(width={a.width}, depth={a.depth}), "
        f"{a.size[0]}x{a.size[1]}, {a.frames} frames, max_tokens {a.max_tokens}, {a.threads} threads, "
        f"median of {a.rounds} rounds; {platform.processor() or platform.machine()}"
    )
    print("| policy | step before (ms) | step after (ms) | ratio | scan before (ms/frame) | scan after | ratio |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        s, c = row["step_s"], row["scan_s_per_frame"]
        print(
            f"| {row['policy']} | {s['before'] * 1e3:.1f} | {s['after'] * 1e3:.1f} | x{s['ratio']:.3f} | "
            f"{c['before'] * 1e3:.1f} | {c['after'] * 1e3:.1f} | x{c['ratio']:.3f} |"
        )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(
        json.dumps(
            {
                "schema": "xsv-versions/1",
                "revisions": revs,
                "settings": child,
                "threads": a.threads,
                "rounds": a.rounds,
                "cpu": _cpu_name(),
                "rows": rows,
                "runs": results,
            },
            indent=1,
        )
    )
    print(f"wrote {a.out}")
    return 0


def _cpu_name() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


if __name__ == "__main__":
    sys.exit(main())
