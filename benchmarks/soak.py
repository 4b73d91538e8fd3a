"""Long-stream soak: the tiny model on the endless synthetic scene through the main job's writer.

Streams ``--frames`` frames (default 10,000) and after every chunk records the host RSS, the
device memory in use (where the backend reports it), the chunk's median latency, the cache
length and whether every output was finite; prints a line per ``--report`` frames and a final
verdict: cache length constant after the budget fills, no NaN/Inf, latency and memory flat
(first tenth against last tenth).

    python benchmarks/soak.py [--frames 10000] [--size 42] [--max-tokens 256] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile

import numpy as np


def rss_mib() -> float:
    """Current resident set size in MiB (Linux /proc; else the peak so far)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * resource.getpagesize() / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def device_bytes() -> int | None:
    import jax

    stats = jax.devices()[0].memory_stats()
    return int(stats["bytes_in_use"]) if stats else None


def main() -> None:
    import xsv_jax
    from xsv_jax.cli import cache_config
    from xsv_jax.cli import stream as cli
    from xsv_jax.io import open_source

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=10_000)
    p.add_argument("--size", type=int, default=42, help="frame side (default 42: 42x42 frames)")
    p.add_argument("--max-tokens", type=int, default=256)
    p.add_argument("--chunk-frames", type=int, default=64)
    p.add_argument("--report", type=int, default=1000)
    p.add_argument("--json", help="write the per-chunk records here")
    args = p.parse_args()

    config = xsv_jax.ModelConfig.tiny().replace(track_head=None)
    params = xsv_jax.random_params(config, 0)
    cache = cache_config("xstream", max_tokens=args.max_tokens)
    records = []

    def on_chunk(arrays):
        finite = all(np.isfinite(arrays[k]).all() for k in cli.OUTPUT_KEYS)
        done = int(arrays["frame_index"][-1]) + 1
        records.append(
            {
                "frames": done,
                "rss_mib": rss_mib(),
                "device_bytes": device_bytes(),
                "latency_ms_median": float(np.median(arrays["latency_ms"])),
                "cache_len": int(arrays["cache_len"][-1]),
                "finite": bool(finite),
            }
        )
        if done % args.report < len(arrays["frame_index"]):
            r = records[-1]
            print(
                f"{done:>6} frames: RSS {r['rss_mib']:.1f} MiB, device {r['device_bytes']}, "
                f"{r['latency_ms_median']:.1f} ms/frame, cache_len {r['cache_len']}, finite {finite}",
                flush=True,
            )

    source = open_source(None, args.size, max_frames=args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        res = cli.stream_to_store(
            params,
            config,
            cache,
            source,
            __import__("pathlib").Path(tmp),
            chunk_frames=args.chunk_frames,
            progress=False,
            on_chunk=on_chunk,
        )
    tenth = max(1, len(records) // 10)
    head, tail = records[1 : 1 + tenth], records[-tenth:]  # the first chunk includes the compile

    def mean(rows, key):
        return float(np.mean([r[key] for r in rows]))

    verdict = {
        "frames": res["frames"],
        "cache_bytes_allocated": xsv_jax.cache_nbytes(res["state"])["total"],
        "cache_bytes_in_use_end": xsv_jax.cache_bytes_in_use(res["state"])["total"],
        "cache_len_constant_after_fill": len({r["cache_len"] for r in records[1:]}) == 1,
        "all_finite": all(r["finite"] for r in records),
        "latency_ms_first_tenth": mean(head, "latency_ms_median"),
        "latency_ms_last_tenth": mean(tail, "latency_ms_median"),
        "rss_mib_first_tenth": mean(head, "rss_mib"),
        "rss_mib_last_tenth": mean(tail, "rss_mib"),
        "device_bytes_first_last": [
            records[1]["device_bytes"] if len(records) > 1 else None,
            records[-1]["device_bytes"],
        ],
    }
    print(json.dumps(verdict, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"verdict": verdict, "records": records}, f)


if __name__ == "__main__":
    main()
