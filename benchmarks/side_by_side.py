"""Side-by-side streaming benchmark: the PyTorch reference against xsv_jax.

Usage (run from the repository root with the project's Python; torch lives in a separate
environment given by ``--torch-python``)::

    python benchmarks/side_by_side.py --torch-python TORCHENV/bin/python \
        --streamvggt REF/StreamVGGT --xstream REF/XStreamVGGT-main --xstream-quant REF/XStreamVGGT-pq

Policies and the reference checkout each one runs (a policy runs when its checkout is given):

* ``unbounded``: StreamVGGT (``--streamvggt``), the concatenating cache; xsv_jax
  ``CacheConfig(policy="unbounded")``.
* ``xstream_prune``: XStreamVGGT branch ``main`` (``--xstream``), top-k pruning at
  ``--max-tokens`` / ``--pool-size``; xsv_jax ``policy="xstream", quant=None``.
* ``xstream_int4``: XStreamVGGT branch ``prune_and_quantize`` (``--xstream-quant``), pruning +
  INT4 KCVT; xsv_jax ``policy="xstream", quant="KCVT"``.

The driver makes the weights once (the reference's ``StreamVGGT()`` default init under
``torch.manual_seed(seed)``, saved as one ``.pth`` that both sides load) and the frames once
(xsv_jax's synthetic scene, saved as ``.npy``), then, per policy, runs the reference and
xsv_jax one after the other, each in its own process pinned to ``--threads`` CPUs. It prints a
table and writes JSON (``--json``). Reruns reuse the weights and frames in ``--workdir``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time
from typing import Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common

HERE = pathlib.Path(__file__).resolve().parent
CHECKOUT_ARG = {"unbounded": "streamvggt", "xstream_prune": "xstream", "xstream_int4": "xstream_quant"}
SHORT = {
    "patch_embed": "dino",
    "frame_blocks": "frame",
    "global_blocks": "global",
    "camera_head": "camera",
    "depth_head": "depth",
    "point_head": "point",
}


def make_frames(path: pathlib.Path, frames: int, image_hw) -> None:
    """The synthetic scene's first ``frames`` frames, ``[S, H, W, 3]`` float32 in [0, 1]."""
    import numpy as np

    from xsv_jax.scene import synthetic_scene

    np.save(path, synthetic_scene(frames, tuple(image_hw), seed=0)["images"])


def _run(cmd: list[str], env: Optional[dict] = None) -> float:
    print("  $ " + " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env)
    return time.perf_counter() - t0


def _run_stem(args, policy: str, impl: str) -> str:
    tag = "" if args.precision == "float32" else f"_{args.precision}"
    return f"run_{policy}_{impl}_{args.frames}f_{args.size[0]}x{args.size[1]}{tag}"


def run_pair(
    args, policy: str, checkout: str, weights: pathlib.Path, frames: pathlib.Path, max_tokens: int, round_: int
) -> dict:
    """The reference run, then the xsv_jax run, of one policy; returns both run dicts."""
    common = [
        "--policy",
        policy,
        "--threads",
        str(args.threads),
        "--max-tokens",
        str(max_tokens),
        "--pool-size",
        str(args.pool_size),
    ]
    out = {}
    work = pathlib.Path(args.workdir)
    ref_stem, ours_stem = (f"{_run_stem(args, policy, impl)}_{round_}" for impl in ("reference", "xsv_jax"))
    _run(
        [
            args.torch_python,
            str(HERE / "_reference_runner.py"),
            "run",
            "--reference",
            checkout,
            "--weights",
            str(weights),
            "--frames",
            str(frames),
            "--out",
            str(work / f"{ref_stem}.json"),
            "--outputs",
            str(work / f"{ref_stem}.npz"),
            "--device",
            args.device,
            "--precision",
            args.precision,
        ]
        + common
    )
    out["reference"] = json.loads((work / f"{ref_stem}.json").read_text())
    extra = ["--no-components"] if args.no_components else []
    extra += ["--scan-chunk", str(args.scan_chunk)]
    extra += ["--precision", args.precision]
    (work / f"{ours_stem}.npz").unlink(missing_ok=True)
    _run(
        [
            sys.executable,
            str(HERE / "_xsv_runner.py"),
            "--weights",
            str(weights),
            "--frames",
            str(frames),
            "--out",
            str(work / f"{ours_stem}.json"),
            "--outputs",
            str(work / f"{ours_stem}.npz"),
        ]
        + common
        + extra,
        env=_common.xsv_env(),
    )
    out["xsv_jax"] = json.loads((work / f"{ours_stem}.json").read_text())
    for run in out.values():
        _common.validate_run(run)
    out["agreement"] = agreement(work / f"{ref_stem}.npz", work / f"{ours_stem}.npz")
    return out


def agreement(ref_npz: pathlib.Path, ours_npz: pathlib.Path) -> dict:
    """Relative errors ``||a - b|| / ||b||`` of the runs' outputs over all frames, per output:
    xsv_jax's stream against the reference's, its scan against the reference's and against
    its own stream (where the scan ran)."""
    import numpy as np

    ref, ours = np.load(ref_npz), np.load(ours_npz)
    pairs = {"step_vs_reference": ("", ref), "scan_vs_reference": ("scan_", ref), "scan_vs_step": ("scan_", ours)}
    out = {}
    for name, (prefix, base) in pairs.items():
        if prefix + _common.OUTPUTS[0] in ours:
            out[name] = {k: _common.relative_error(ours[prefix + k], base[k]) for k in _common.OUTPUTS}
    return out


def format_agreement(result: dict) -> str:
    """One row per (policy, comparison): the relative error of each output."""
    head = f"{'policy':<14}{'comparison':<20}" + "".join(f"{k:>14}" for k in _common.OUTPUTS)
    lines = [head, "-" * len(head)]
    for policy, entry in result["policies"].items():
        for name, errs in entry.get("agreement", {}).items():
            lines.append(f"{policy:<14}{name:<20}" + "".join(f"{errs[k]:>14.2e}" for k in _common.OUTPUTS))
    return "\n".join(lines)


def _ratio(a: Optional[float], b: Optional[float]) -> Optional[float]:
    return a / b if a is not None and b else None


def _min10(run: dict) -> Optional[float]:
    """Fastest of the last 10 frames: the least disturbed by other load on a shared machine."""
    return min(run["latency_s"][-10:]) if run["latency_s"] else None


def _video_s(run: dict) -> Optional[float]:
    """Seconds per frame of the whole recorded video: xsv_jax's ``stream_scan`` where it was
    timed, the reference's mean step (its ``inference`` runs the video frame by frame)."""
    if run["impl"] == "xsv_jax":
        return run.get("scan_s_per_frame")
    return sum(run["latency_s"]) / len(run["latency_s"]) if run["latency_s"] else None


def compare(ref: dict, ours: dict) -> dict:
    """Ratios reference / xsv_jax (> 1: xsv_jax is faster or smaller)."""
    return {
        "first10": _ratio(ref["first10_median_s"], ours["first10_median_s"]),
        "last10": _ratio(ref["last10_median_s"], ours["last10_median_s"]),
        "last10_min": _ratio(_min10(ref), _min10(ours)),
        "last10_cpu": _ratio(ref.get("last10_cpu_median_s"), ours.get("last10_cpu_median_s")),
        "video": _ratio(_video_s(ref), _video_s(ours)),
        "peak_rss": _ratio(ref["peak_rss_bytes"], ours["peak_rss_bytes"]),
        "stream_peak_rss": _ratio(ref["stream_peak_rss_bytes"], ours["stream_peak_rss_bytes"]),
        "components": {k: _ratio(ref["components_s"].get(k), ours["components_s"].get(k)) for k in _common.COMPONENTS},
    }


def _gib(n: Optional[float]) -> str:
    return "-" if n is None else f"{n / 2**30:.2f}G"


def _num(x: Optional[float], fmt: str = ".3f") -> str:
    return "-" if x is None else format(x, fmt)


def format_table(result: dict) -> str:
    """One row per (policy, implementation) plus a ``ref/ours`` ratio row; seconds per frame.

    ``video``: seconds per frame of the whole video (xsv_jax: ``stream_scan`` in chunks,
    ``--scan-chunk``; the reference: its mean step). ``min10``: the fastest of the last 10 frames.
    ``cpu10``: median CPU seconds (all threads) per frame over the last 10 frames, which other load
    on the machine inflates much less than the wall-clock columns.
    """
    comps = "".join(f"{SHORT[k]:>8}" for k in _common.COMPONENTS)
    head = (
        f"{'policy':<14}{'impl':<10}{'first10':>9}{'last10':>9}{'min10':>8}{'cpu10':>8}{'video':>8}"
        f"{'peak RSS':>10}{'stream RSS':>11}{comps}"
    )
    lines = [head, "-" * len(head)]
    for policy, entry in result["policies"].items():
        for impl in ("reference", "xsv_jax"):
            r = entry[impl]
            c = "".join(f"{_num(r['components_s'].get(k)):>8}" for k in _common.COMPONENTS)
            lines.append(
                f"{policy:<14}{impl:<10}{_num(r['first10_median_s']):>9}{_num(r['last10_median_s']):>9}"
                f"{_num(_min10(r)):>8}"
                f"{_num(r.get('last10_cpu_median_s'), '.2f'):>8}{_num(_video_s(r)):>8}"
                f"{_gib(r['peak_rss_bytes']):>10}{_gib(r['stream_peak_rss_bytes']):>11}{c}"
            )
        q = entry["ratio_ref_over_ours"]
        c = "".join(f"{_num(q['components'].get(k), '.2f'):>8}" for k in _common.COMPONENTS)
        lines.append(
            f"{policy:<14}{'ref/ours':<10}{_num(q['first10'], '.2f'):>9}{_num(q['last10'], '.2f'):>9}"
            f"{_num(q.get('last10_min'), '.2f'):>8}"
            f"{_num(q.get('last10_cpu'), '.2f'):>8}{_num(q.get('video'), '.2f'):>8}"
            f"{_num(q['peak_rss'], '.2f'):>10}{_num(q['stream_peak_rss'], '.2f'):>11}{c}"
        )
    return "\n".join(lines)


def _merge_rounds(runs: list[dict]) -> dict:
    """Several rounds of one implementation: the round with the median last-10 time, plus all last-10s."""
    ordered = sorted(runs, key=lambda r: r["last10_median_s"])
    best = dict(ordered[len(ordered) // 2])
    best["last10_median_s_rounds"] = [r["last10_median_s"] for r in runs]
    return best


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Streams the same frames through the PyTorch reference and "
        "xsv_jax, in separate processes, on the same weights; prints a table, writes JSON."
    )
    p.add_argument(
        "--torch-python",
        default=os.environ.get("XSV_TORCH_PYTHON"),
        help="Python of an environment with torch, numpy, einops, huggingface_hub (default $XSV_TORCH_PYTHON)",
    )
    p.add_argument("--streamvggt", help="StreamVGGT checkout (runs the unbounded policy)")
    p.add_argument("--xstream", help="XStreamVGGT checkout, branch main (runs xstream_prune)")
    p.add_argument("--xstream-quant", help="XStreamVGGT checkout, branch prune_and_quantize (runs xstream_int4)")
    p.add_argument(
        "--policies", nargs="+", choices=_common.POLICIES, help="default: every policy whose checkout is given"
    )
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--size", type=int, nargs=2, default=(112, 112), metavar=("H", "W"))
    p.add_argument("--threads", type=int, default=2, help="CPUs each process is pinned to (default 2)")
    p.add_argument(
        "--max-tokens",
        type=int,
        help="bounded policies' budget (default 4 frames' tokens, so pruning selects middle tokens)",
    )
    p.add_argument("--pool-size", type=int, default=16)
    p.add_argument("--rounds", type=int, default=1, help="alternate reference / xsv_jax this many times per policy")
    p.add_argument("--seed", type=int, default=0, help="torch seed of the weights")
    p.add_argument("--device", default="cpu", help="torch device of the reference (cpu, cuda)")
    p.add_argument(
        "--precision",
        choices=("float32", "bfloat16"),
        default="float32",
        help="bfloat16: the reference under torch.autocast(dtype=bfloat16), xsv_jax with "
        "load_pretrained(matmul_dtype='bfloat16') (default float32 on both sides)",
    )
    p.add_argument("--no-components", action="store_true", help="skip xsv_jax's per-component timings")
    p.add_argument(
        "--scan-chunk",
        type=int,
        default=4,
        help="also time xsv_jax's stream_scan over the whole video in chunks of this many frames "
        "(the 'video' column; 0: skip)",
    )
    p.add_argument("--workdir", default="bench_results/side_by_side", help="weights, frames and per-run JSON")
    p.add_argument("--json", help="output JSON (default WORKDIR/side_by_side.json)")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: rebuild the table and JSON from the per-run JSON already in WORKDIR",
    )
    return p


def report_only(args) -> dict:
    """The table of the runs a previous (possibly interrupted) invocation left in ``--workdir``."""
    work = pathlib.Path(args.workdir)
    result = {"schema": _common.RESULT_SCHEMA, "command": " ".join(sys.argv), "policies": {}}
    for policy in args.policies or _common.POLICIES:
        runs = {impl: sorted(work.glob(f"{_run_stem(args, policy, impl)}_*.json")) for impl in ("reference", "xsv_jax")}
        if not all(runs.values()):
            continue
        merged = {impl: _merge_rounds([json.loads(f.read_text()) for f in files]) for impl, files in runs.items()}
        merged["ratio_ref_over_ours"] = compare(merged["reference"], merged["xsv_jax"])
        saved = [runs[impl][-1].with_suffix(".npz") for impl in ("reference", "xsv_jax")]
        if all(f.exists() for f in saved):
            merged["agreement"] = agreement(*saved)
        result["policies"][policy] = merged
    print(format_table(result))
    print("\noutputs, relative error ||a - b|| / ||b|| over all frames (same weights and frames)")
    print(format_agreement(result))
    out = pathlib.Path(args.json or work / "side_by_side.json")
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return result


def run(args) -> dict:
    if not args.torch_python:
        raise SystemExit("give --torch-python (or set XSV_TORCH_PYTHON): a Python with torch installed")
    checkouts = {p: getattr(args, CHECKOUT_ARG[p]) for p in _common.POLICIES}
    policies = args.policies or [p for p in _common.POLICIES if checkouts[p]]
    missing = [p for p in policies if not checkouts[p]]
    if not policies or missing:
        raise SystemExit(
            f"no reference checkout for {missing or 'any policy'}: give --streamvggt / --xstream / --xstream-quant"
        )
    h, w = args.size
    if args.frames < 1 or h % 14 or w % 14:
        raise SystemExit("--frames must be >= 1 and --size two multiples of 14")
    n = (h // 14) * (w // 14) + 5
    max_tokens = args.max_tokens or 4 * n
    work = pathlib.Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)

    t_start = time.perf_counter()
    weights = work / f"streamvggt_seed{args.seed}.pth"
    if not weights.exists():
        _run(
            [
                args.torch_python,
                str(HERE / "_reference_runner.py"),
                "make-weights",
                "--reference",
                checkouts[policies[0]],
                "--out",
                str(weights),
                "--seed",
                str(args.seed),
            ]
        )
    frames = work / f"frames_{args.frames}_{h}x{w}.npy"
    if not frames.exists():
        make_frames(frames, args.frames, (h, w))

    load_before = os.getloadavg()
    result = {
        "schema": _common.RESULT_SCHEMA,
        "command": " ".join(sys.argv),
        "protocol": {
            "frames": args.frames,
            "image_hw": [h, w],
            "tokens_per_frame": n,
            "threads": args.threads,
            "max_tokens": max_tokens,
            "pool_size": args.pool_size,
            "rounds": args.rounds,
            "precision": args.precision,
            "weights": f"StreamVGGT() default init, torch seed {args.seed}",
            "frames_source": "xsv_jax.scene.synthetic_scene(seed=0)",
            "summary": "median seconds per frame of frames 1-10 and of the last 10",
        },
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "loadavg_start": load_before},
        "policies": {},
    }
    for policy in policies:
        print(f"{policy}:", flush=True)
        rounds = [run_pair(args, policy, checkouts[policy], weights, frames, max_tokens, r) for r in range(args.rounds)]
        ref = _merge_rounds([r["reference"] for r in rounds])
        ours = _merge_rounds([r["xsv_jax"] for r in rounds])
        result["policies"][policy] = {
            "reference": ref,
            "xsv_jax": ours,
            "ratio_ref_over_ours": compare(ref, ours),
            "agreement": rounds[-1]["agreement"],
        }
    result["machine"]["loadavg_end"] = os.getloadavg()
    result["wall_s"] = time.perf_counter() - t_start
    print(
        f"\n{args.frames} frames of {h}x{w} ({n} tokens per frame), {args.threads} threads each, "
        f"bounded budget {max_tokens} / pool {args.pool_size}; seconds per frame (medians)"
    )
    print(format_table(result))
    print("\noutputs, relative error ||a - b|| / ||b|| over all frames (same weights and frames)")
    print(format_agreement(result))
    out = pathlib.Path(args.json or work / "side_by_side.json")
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out} ({result['wall_s'] / 60:.1f} min)")
    return result


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    report_only(args) if args.report_only else run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
