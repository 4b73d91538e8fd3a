"""Peak host memory of ``xsv-stream`` against the number of frames.

Runs the main job on the built-in synthetic scene with the random tiny model, once per frame
count, each in a fresh process, and prints the peak resident set size of each run (and the
ratio to the first). With streaming I/O the peak should not depend on the number of frames.

    python benchmarks/stream_memory.py --frames 100 2000 [--size 56] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common


def peak_rss(frames: int, size: int, out: str, extra: list) -> dict:
    """Runs ``xsv-stream --max-frames frames`` in a fresh process; returns its rc and peak RSS."""
    argv = ["--random-weights", "--max-frames", str(frames), "--size", str(size), "--out", out, "--no-progress", *extra]
    result = {"rc": 0, "peak_rss_mib": _common.run_xsv_stream(argv) / 2**20}
    summary = json.load(open(f"{out}/summary.json"))
    result.update(
        frames=summary["frames"],
        steady_ms_mean=summary["timings"]["steady_ms_mean"],
        points=summary["point_cloud"]["points"],
    )
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, nargs="+", default=[100, 2000])
    p.add_argument("--size", type=int, default=56, help="frame side (default 56: 56x56 frames)")
    p.add_argument("--out", help="output directory (default: a temporary one)")
    p.add_argument("extra", nargs="*", help="more xsv-stream options (after --)")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.frames:
            res = peak_rss(n, args.size, args.out or f"{tmp}/run{n}", args.extra)
            rows.append(res)
            print(
                f"{n:>6} frames: peak RSS {res['peak_rss_mib']:.1f} MiB, {res['steady_ms_mean']:.1f} ms/frame, "
                f"{res['points']} points",
                flush=True,
            )
    base = rows[0]["peak_rss_mib"]
    for r in rows[1:]:
        print(f"peak RSS at {r['frames']} frames / at {rows[0]['frames']}: {r['peak_rss_mib'] / base:.3f}")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
