"""The float32 kernels of one streaming step, timed alone in XLA:CPU (xsv_jax) and in torch.

Usage (from the repository root with the project's Python; torch lives in a separate
environment given by ``--torch-python``)::

    python benchmarks/kernels.py --torch-python TORCHENV/bin/python --rounds 3 --json kernels.json

Each kernel runs at the released model's shapes for 112 x 112 frames (69 tokens, 16 heads of
64, width 1 024; the camera trunk 2 048 wide), in a process of each framework pinned to
``--threads`` CPUs, the two alternating round by round:

* ``gemm_*``: the four dense layers of a DINO / frame / global block at M = 69 rows, kernels
  stored [out, in] (both sides' layout; xsv_jax contracts both operands' last axis).
  GEMMs and camera layers cycle through 8 weight sets, so that their weights come from DRAM
  as in a step.
* ``attention_69``: a DINO / frame block's attention (69 queries, 69 keys): xsv_jax's
  ``attention.dot_product_attention``, torch's ``F.scaled_dot_product_attention`` (the
  reference's fused path).
* ``attention_345`` / ``attention_2760``: a global block's attention over the cache and the
  current frame's keys, 276 + 69 (a pruned cache at budget 276) and 2 691 + 69 (the unbounded
  cache at frame 40): xsv_jax's ``attention.prefix_attention`` over the cache buffer with the
  current keys apart, torch's SDPA over the concatenated keys (as the reference attends).
* ``camera_layer``: one camera-trunk layer's four matrix-vector products (one token, 54 M
  weights).

It prints per kernel the median time of each side, the rate (GFLOP/s, or GB/s for the
weight-bound camera layer) and the ratio torch / xsv_jax (above 1: xsv_jax faster), then the
sums per frame of a pruned step and an unbounded step at frame 40 (how many of each kernel a
step runs: 72 blocks' GEMMs, 48 DINO / frame attentions, 24 global attentions, 16 camera
layers). ``--worker jax|torch`` runs one side alone and prints its JSON (``--quick``: one
timing at small shapes, for the tests).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common

SCHEMA = "xsv-kernels/1"

TOKENS, HEADS, HEAD_DIM, WIDTH, CAMERA_WIDTH = 69, 16, 64, 1024, 2048
# Each call takes the next of this many weight sets (at least 128 MB of GEMM weights, 860 MB
# of camera layers): weights come from DRAM, as in a step, where every block has its own.
WEIGHTS_CYCLED = 8


def kernel_shapes(quick: bool) -> dict:
    """name -> shape parameters. ``quick``: the same kernels at a small size."""
    n, h, d, c, cc = (TOKENS, HEADS, HEAD_DIM, WIDTH, CAMERA_WIDTH) if not quick else (9, 2, 16, 64, 64)
    past = (276, 2691) if not quick else (27, 54)
    cycled = WEIGHTS_CYCLED if not quick else 2
    return {
        "gemm_qkv": {"kind": "gemm", "m": n, "k": c, "n": 3 * c, "cycled": cycled},
        "gemm_proj": {"kind": "gemm", "m": n, "k": c, "n": c, "cycled": cycled},
        "gemm_fc1": {"kind": "gemm", "m": n, "k": c, "n": 4 * c, "cycled": cycled},
        "gemm_fc2": {"kind": "gemm", "m": n, "k": 4 * c, "n": c, "cycled": cycled},
        f"attention_{n}": {"kind": "attention", "queries": n, "past": 0, "heads": h, "head_dim": d},
        f"attention_{past[0] + n}": {"kind": "attention", "queries": n, "past": past[0], "heads": h, "head_dim": d},
        f"attention_{past[1] + n}": {"kind": "attention", "queries": n, "past": past[1], "heads": h, "head_dim": d},
        "camera_layer": {"kind": "camera_layer", "width": cc, "cycled": cycled},
    }


# How many of each kernel one step of the released model runs at 112 x 112 (name -> count).
PER_FRAME = {
    "prune": {
        "gemm_qkv": 72,
        "gemm_proj": 72,
        "gemm_fc1": 72,
        "gemm_fc2": 72,
        "attention_69": 48,
        "attention_345": 24,
        "camera_layer": 16,
    },
    "unbounded_frame_40": {
        "gemm_qkv": 72,
        "gemm_proj": 72,
        "gemm_fc1": 72,
        "gemm_fc2": 72,
        "attention_69": 48,
        "attention_2760": 24,
        "camera_layer": 16,
    },
}


def amount(spec: dict) -> tuple[float, str]:
    """The work of one call: (GFLOP, "GFLOP/s") or, weight-bound, (GB of weights, "GB/s")."""
    if spec["kind"] == "gemm":
        return 2 * spec["m"] * spec["k"] * spec["n"] / 1e9, "GFLOP/s"
    if spec["kind"] == "attention":
        keys = spec["past"] + spec["queries"]
        return 4 * spec["heads"] * spec["queries"] * keys * spec["head_dim"] / 1e9, "GFLOP/s"
    w = spec["width"]
    return 4 * (3 * w * w + w * w + 2 * 4 * w * w) / 1e9, "GB/s"


def _median_ms(call, sync, reps: int, min_s: float) -> float:
    for _ in range(3):
        sync(call())
    times, start = [], time.perf_counter()
    while len(times) < reps or (time.perf_counter() - start < min_s and len(times) < 200):
        t0 = time.perf_counter()
        sync(call())
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def _jax_kernels(shapes: dict):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from xsv_jax.kvcache import attention

    rng = np.random.default_rng(0)

    def arr(*shape):
        return jnp.asarray(rng.standard_normal(shape, np.float32) * 0.1)

    def linear(x, w):  # w [out, in], as the model stores it
        return jax.lax.dot_general(x, w, (((x.ndim - 1,), (1,)), ((), ())))

    for name, s in shapes.items():
        if s["kind"] == "gemm":
            x, ws = arr(s["m"], s["k"]), [arr(s["n"], s["k"]) for _ in range(s["cycled"])]
            f, turn = jax.jit(linear), itertools.count()
            yield name, (lambda f=f, x=x, ws=ws, turn=turn: f(x, ws[next(turn) % len(ws)]))
        elif s["kind"] == "attention":
            q, k_cur, v_cur = (arr(1, s["heads"], s["queries"], s["head_dim"]) for _ in range(3))
            if not s["past"]:
                f = jax.jit(attention.dot_product_attention)
                yield name, (lambda f=f, q=q, k=k_cur, v=v_cur: f(q, k, v))
            else:
                k, v = (arr(1, s["heads"], s["past"], s["head_dim"]) for _ in range(2))
                f = jax.jit(lambda q, k, v, n, kc, vc: attention.prefix_attention(q, k, v, n, current=(kc, vc)))
                valid = jnp.int32(s["past"])
                yield name, (lambda f=f, a=(q, k, v, valid, k_cur, v_cur): f(*a))
        else:
            w = s["width"]
            weights = [(arr(3 * w, w), arr(w, w), arr(4 * w, w), arr(w, 4 * w)) for _ in range(s["cycled"])]
            x = arr(1, w)

            @jax.jit
            def layer(x, qkv, proj, fc1, fc2):
                y = linear(linear(x, qkv)[:, :w], proj)
                return linear(linear(y, fc1), fc2)

            turn = itertools.count()
            yield name, (lambda x=x, turn=turn: layer(x, *weights[next(turn) % len(weights)]))


def _torch_kernels(shapes: dict):
    import torch
    import torch.nn.functional as F

    torch.manual_seed(0)

    def arr(*shape):
        return torch.randn(*shape) * 0.1

    for name, s in shapes.items():
        if s["kind"] == "gemm":
            x, ws = arr(s["m"], s["k"]), [arr(s["n"], s["k"]) for _ in range(s["cycled"])]
            turn = itertools.count()
            yield name, (lambda x=x, ws=ws, turn=turn: F.linear(x, ws[next(turn) % len(ws)]))
        elif s["kind"] == "attention":
            q = arr(1, s["heads"], s["queries"], s["head_dim"])
            k, v = (arr(1, s["heads"], s["past"] + s["queries"], s["head_dim"]) for _ in range(2))
            yield name, (lambda q=q, k=k, v=v: F.scaled_dot_product_attention(q, k, v))
        else:
            w = s["width"]
            weights = [(arr(3 * w, w), arr(w, w), arr(4 * w, w), arr(w, 4 * w)) for _ in range(s["cycled"])]
            x = arr(1, w)
            turn = itertools.count()

            def layer(x=x, turn=turn):
                qkv, proj, fc1, fc2 = weights[next(turn) % len(weights)]
                return F.linear(F.linear(F.linear(F.linear(x, qkv)[:, :w], proj), fc1), fc2)

            yield name, layer


def worker(impl: str, threads: int, quick: bool) -> dict:
    """Times every kernel in this process (``impl`` "jax" or "torch")."""
    cpus = _common.pin_threads(threads)
    shapes = kernel_shapes(quick)
    reps, min_s = (1, 0.0) if quick else (20, 0.5)
    if impl == "jax":
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
        import jax

        kernels, sync, version = _jax_kernels(shapes), jax.block_until_ready, jax.__version__
    else:
        import torch

        torch.set_num_threads(max(1, len(cpus)))
        torch.set_grad_enabled(False)
        kernels, sync, version = _torch_kernels(shapes), (lambda y: y), torch.__version__
    out = {}
    for name, call in kernels:
        ms = _median_ms(call, sync, reps, min_s)
        work, unit = amount(shapes[name])
        out[name] = {"ms": ms, "amount": work, "rate": work / (ms / 1e3), "unit": unit}
    return {"schema": SCHEMA, "impl": impl, "threads": len(cpus), "version": version, "kernels": out}


def _run_worker(python: str, impl: str, args) -> dict:
    cmd = [python, str(pathlib.Path(__file__).resolve()), "--worker", impl, "--threads", str(args.threads)]
    env = _common.xsv_env() if impl == "jax" else None
    print("  $ " + " ".join(cmd), flush=True)
    done = subprocess.run(cmd, check=True, env=env, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def summarize(rounds: list[dict], per_frame: dict = PER_FRAME) -> dict:
    """Per kernel and side the median over rounds, the ratio torch / xsv_jax, and the sums per
    step of ``per_frame`` (step -> kernel -> calls)."""
    kernels = {}
    for name in rounds[0]["jax"]["kernels"]:
        row = {}
        for impl in ("jax", "torch"):
            if impl in rounds[0]:
                row[impl + "_ms"] = statistics.median(r[impl]["kernels"][name]["ms"] for r in rounds)
        first = rounds[0]["jax"]["kernels"][name]
        row.update(amount=first["amount"], unit=first["unit"])
        for impl in ("jax", "torch"):
            if impl + "_ms" in row:
                row[impl + "_rate"] = row["amount"] / (row[impl + "_ms"] / 1e3)
        if "torch_ms" in row:
            row["torch_over_jax"] = row["torch_ms"] / row["jax_ms"]
        kernels[name] = row
    sums = {}
    for step, counts in per_frame.items():
        if all(name in kernels for name in counts):
            sums[step] = {
                impl: sum(kernels[n][impl + "_ms"] * c for n, c in counts.items()) / 1e3
                for impl in ("jax", "torch")
                if impl + "_ms" in kernels[next(iter(counts))]
            }
    return {"kernels": kernels, "per_frame_s": sums}


def format_table(summary: dict) -> str:
    head = f"{'kernel':<16}{'amount':>14}{'xsv_jax ms':>12}{'rate':>9}{'torch ms':>10}{'rate':>9}{'torch/ours':>12}"
    lines = [head, "-" * len(head)]
    for name, r in summary["kernels"].items():
        unit = "GB" if r["unit"] == "GB/s" else "GFLOP"
        torch_ms = (
            f"{r['torch_ms']:>10.3f}{r['torch_rate']:>9.1f}{r['torch_over_jax']:>12.2f}" if "torch_ms" in r else ""
        )
        lines.append(f"{name:<16}{r['amount']:>8.4f} {unit:<5}{r['jax_ms']:>12.3f}{r['jax_rate']:>9.1f}{torch_ms}")
    lines.append("")
    lines.append(
        "per frame (s, these kernels only): "
        + "; ".join(
            f"{step}: " + ", ".join(f"{impl} {s:.3f}" for impl, s in sides.items())
            for step, sides in summary["per_frame_s"].items()
        )
    )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--torch-python", help="Python of an environment with torch (omit: xsv_jax alone)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json", help="write the rounds and the summary here")
    p.add_argument("--worker", choices=("jax", "torch"), help=argparse.SUPPRESS)
    p.add_argument("--quick", action="store_true", help="with --worker: small shapes, one timing each")
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.threads, args.quick)))
        return 0
    rounds = []
    for i in range(args.rounds):
        order = ["jax", "torch"] if i % 2 == 0 else ["torch", "jax"]
        pythons = {"jax": sys.executable, "torch": args.torch_python}
        rounds.append({impl: _run_worker(pythons[impl], impl, args) for impl in order if pythons[impl]})
    summary = summarize(rounds)
    print(format_table(summary))
    if args.json:
        result = {
            "schema": SCHEMA,
            "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count()},
            "threads": args.threads,
            "rounds": rounds,
            **summary,
        }
        pathlib.Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
