"""Scaling over devices: data-parallel throughput and model-parallel per-device cache bytes.

For each device count it starts a fresh process (``XLA_FLAGS=--xla_force_host_platform_device_count=N``
on the CPU backend, unless ``--backend`` names an accelerator whose devices are used as they
are), builds a ``data = N`` mesh, streams ``--per-device`` videos per device through
``stream_scan`` and reports frames per second summed over the streams (compilation excluded,
median of ``--repeats`` runs). Then, on the largest mesh, it places one stream's caches on
``model = 1, 2, 4, ...`` and reports the bytes the first device holds.

    python benchmarks/scaling.py [--devices 1 2 4 8] [--width 256] [--json scaling.json]

Forced host devices share the machine's cores, so on a small CPU the throughput column shows
the overhead of the sharded program rather than a speed-up; on a multi-accelerator machine
(``--backend gpu``) it is the real scaling.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r"""
import json, statistics, sys, time
import jax, numpy as np
import xsv_jax
from xsv_jax.parallel import sharding

a = json.loads(sys.argv[1])
config = xsv_jax.ModelConfig.tiny(width=a["width"], depth=a["depth"], camera_heads=max(a["width"] // 64, 1))
cache = xsv_jax.CacheConfig(policy=a["policy"], max_tokens=a["max_tokens"])
params = xsv_jax.random_params(config, seed=0)
n = jax.device_count()
batch = a["per_device"] * n
video = np.random.default_rng(0).random((batch, a["frames"], a["size"], a["size"], 3), dtype=np.float32)
mesh = xsv_jax.make_mesh(data=n, model=1)
run = lambda: jax.block_until_ready(xsv_jax.stream_scan(params, video, config=config, cache=cache, mesh=mesh))
t0 = time.perf_counter(); run(); compile_s = time.perf_counter() - t0
times = []
for _ in range(a["repeats"]):
    t0 = time.perf_counter(); run(); times.append(time.perf_counter() - t0)
med = statistics.median(times)
row = {"devices": n, "streams": batch, "frames": a["frames"], "median_s": med, "first_run_s": compile_s,
       "frames_per_s": batch * a["frames"] / med}
cache_rows = []
if a["model_bytes"]:
    m = 1
    while m <= n and (a["width"] // 64) % m == 0:
        st = xsv_jax.init_state(config, cache, image_hw=(a["size"], a["size"]), batch=1,
                                max_frames=a["frames"], mesh=xsv_jax.make_mesh(data=1, model=m))
        kv = [(l.k, l.v) for l in st.global_kv + st.camera_kv]
        cache_rows.append({"model": m, "cache_bytes": xsv_jax.cache_nbytes(st)["total"],
                           "per_device_bytes": sharding.per_device_nbytes((st.global_kv, st.camera_kv)),
                           "per_device_kv_bytes": sum(sharding.per_device_nbytes(x) for x in jax.tree.leaves(kv))})
        m *= 2
print("RESULT " + json.dumps({"throughput": row, "cache": cache_rows, "device_kind": jax.devices()[0].device_kind}))
"""


def run_child(devices: int, args, model_bytes: bool) -> dict:
    env = dict(os.environ)
    if args.backend == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    else:
        env["JAX_PLATFORMS"] = args.backend
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(i) for i in range(devices))
    spec = {
        k: getattr(args, k)
        for k in ("width", "depth", "policy", "max_tokens", "per_device", "frames", "size", "repeats")
    }
    spec["model_bytes"] = model_bytes
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(spec)], env=env, capture_output=True, text=True)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
    if line is None:
        raise RuntimeError(f"{devices}-device run failed:\n{proc.stderr[-3000:]}")
    return json.loads(line[len("RESULT ") :])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--backend", default="cpu", help="cpu (forced host devices) or an accelerator platform")
    p.add_argument("--width", type=int, default=256, help="tiny model width (heads of 64)")
    p.add_argument("--depth", type=int, default=2)
    p.add_argument("--policy", default="xstream")
    p.add_argument("--max-tokens", dest="max_tokens", type=int, default=64)
    p.add_argument("--per-device", dest="per_device", type=int, default=1, help="streams per device")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--size", type=int, default=56, help="square frame side (a multiple of 14)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", default="scaling.json", help="where to write the results")
    args = p.parse_args()

    rows, cache_rows, kind = [], [], None
    for n in args.devices:
        res = run_child(n, args, model_bytes=n == max(args.devices))
        rows.append(res["throughput"])
        cache_rows = res["cache"] or cache_rows
        kind = res["device_kind"]
        r = res["throughput"]
        print(
            f"{n} devices: {r['streams']} streams, {r['frames_per_s']:.2f} frames/s "
            f"(median {r['median_s']:.3f} s, first run {r['first_run_s']:.1f} s)",
            flush=True,
        )
    base = rows[0]["frames_per_s"]
    print(
        f"\ndata parallel ({kind}, {args.per_device} stream(s) per device, {args.frames} frames of "
        f"{args.size}x{args.size}, policy {args.policy}):"
    )
    print(f"{'devices':>8} {'streams':>8} {'frames/s':>10} {'speed-up':>9}")
    for r in rows:
        print(f"{r['devices']:>8} {r['streams']:>8} {r['frames_per_s']:>10.2f} {r['frames_per_s'] / base:>9.2f}")
    print("\nmodel parallel, one stream's caches:")
    print(f"{'model':>6} {'cache B':>10} {'per device B':>13} {'K/V per device B':>17}")
    for c in cache_rows:
        print(f"{c['model']:>6} {c['cache_bytes']:>10} {c['per_device_bytes']:>13} {c['per_device_kv_bytes']:>17}")
    with open(args.json, "w") as f:
        json.dump(
            {"args": vars(args), "device_kind": kind, "data_parallel": rows, "model_parallel_cache": cache_rows},
            f,
            indent=1,
        )
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
