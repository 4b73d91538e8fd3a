"""``xsv-stream`` at one frame a call against several (``--frames-per-step``), same frames.

Runs the main job in a fresh process per run, alternating the settings round by round, on
the built-in scene (or the input given after ``--``), and prints per run the steady-state time
per frame, the first call (with the compile) and the peak RSS, then the median of each setting
and its speed-up over the first. ``--released`` streams a random model of the released
architecture (``ModelConfig()``, 1.2 B params; the weights do not change the time).

    python benchmarks/frames_per_step.py --released --size 112 --frames 16 --rounds 2 \\
        --json fps.json -- --max-tokens 276
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common


def run_once(per_step: int, args, out: pathlib.Path, config: str | None) -> dict:
    """One ``xsv-stream`` run in a fresh process; its timings and peak RSS."""
    argv = [
        "--max-frames",
        str(args.frames),
        "--size",
        str(args.size),
        "--out",
        str(out),
        "--no-progress",
        "--frames-per-step",
        str(per_step),
        "--export",
        "ply",
        *(["--config", config] if config else []),
        *args.extra,
    ]
    peak = _common.run_xsv_stream(argv)
    timings = json.loads((out / "summary.json").read_text())["timings"]
    return {
        "frames_per_step": per_step,
        "peak_rss_gib": peak / 2**30,
        "steady_s_per_frame": timings["steady_ms_mean"] / 1e3,
        "first_call_s": timings["first_frame_s"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--per-step", type=int, nargs="+", default=[1, 4], help="settings to compare (default 1 4)")
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--size", type=int, default=112)
    p.add_argument("--rounds", type=int, default=2, help="runs of each setting, alternating")
    p.add_argument("--released", action="store_true", help="a random model of the released architecture")
    p.add_argument("--json", help="write the runs and medians here")
    p.add_argument("extra", nargs="*", help="more xsv-stream options (after --)")
    args = p.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        config = None
        if args.released:
            from xsv_jax import ModelConfig

            config = f"{tmp}/released.json"
            pathlib.Path(config).write_text(ModelConfig().to_json())
        for r in range(args.rounds):
            for per_step in args.per_step:
                res = dict(run_once(per_step, args, pathlib.Path(tmp) / f"r{r}_{per_step}", config), round=r)
                runs.append(res)
                print(
                    f"round {r}  {per_step} a call: {res['steady_s_per_frame']:.3f} s/frame, first call "
                    f"{res['first_call_s']:.1f} s, peak RSS {res['peak_rss_gib']:.2f} GiB",
                    flush=True,
                )
    medians = {
        n: statistics.median(x["steady_s_per_frame"] for x in runs if x["frames_per_step"] == n) for n in args.per_step
    }
    base = medians[args.per_step[0]]
    print(f"\n{'frames a call':>13}  {'s/frame':>8}  {'speed-up':>8}")
    for n, t in medians.items():
        print(f"{n:>13}  {t:>8.3f}  {base / t:>8.2f}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps({"runs": runs, "median_s_per_frame": medians}, indent=1))


if __name__ == "__main__":
    main()
