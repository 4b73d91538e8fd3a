"""What a bounded cache costs per step, by component, at the released model's shapes.

Usage (from the repository root with the project's Python)::

    python benchmarks/cache_ops.py --size 112 112 --max-tokens 2048 --json cache_ops.json

One global layer's cache (16 heads of 64) and one camera-trunk layer's (16 heads of 128, one
token a call) are filled to a length, then timed alone in XLA:CPU, each piece jitted on its
own (median of repeated calls):

* ``layer_step``: the layer's whole cached attention (:meth:`LayerCache.attend`: attention,
  then the policy's selection and the stored K/V);
* ``attention``: attention alone over the same valid keys (what an unbounded cache's step
  costs: the floor a bounded one is held to);
* the pieces a bounded step adds: ``scores`` (head means and pooled query-key products),
  ``top_k`` (the kept slots), ``gathers`` (K and V at the kept slots), ``quantize`` (K and V of
  the work buffer, quantized caches), ``dequantize`` (the stored past, quantized caches) and
  ``append`` (the call written at the valid length: the commit while the budget has room).

Fills: ``room`` (5 frames stored, the budget not full: a policy that keeps everything until full
appends) and ``full`` (the budget full: every step selects). Per frame a step runs 24 global
layers and 16 camera-trunk calls (4 layers, 4 iterations); the table gives each component per
layer and per frame, and ``overhead`` = ``layer_step - attention`` per frame. The model's own
step is timed by ``xsv-bench`` and ``benchmarks/side_by_side.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

SCHEMA = "xsv-cache-ops/1"
#: (policy name in this table, CacheConfig fields)
POLICIES = {
    "xstream_prune": {"policy": "xstream", "quant": None},
    "xstream_int4": {"policy": "xstream", "quant": "KCVT"},
    "sliding_window": {"policy": "sliding_window", "quant": None},
}
COMPONENTS = ("layer_step", "attention", "scores", "top_k", "gathers", "quantize", "dequantize", "append")


def _median_ms(fn, *args, reps: int = 15) -> float:
    import jax

    for _ in range(3):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def _median_ms_donated(fn, carry, *args, reps: int = 15) -> float:
    """:func:`_median_ms` of ``carry = fn(carry, *args)``, ``carry`` donated (updated in place, as
    the stream's state is in a step)."""
    import jax

    times = []
    for i in range(reps + 3):
        t0 = time.perf_counter()
        carry = jax.block_until_ready(fn(carry, *args))
        if i >= 3:
            times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def _filled(cache, heads: int, head_dim: int, n: int, calls: int, seed: int = 0):
    """A layer's cache of ``n`` tokens a call after ``calls`` calls of random K/V, and the next
    call's ``(q, k, v)`` ``[1, heads, n, head_dim]``."""
    import jax
    import jax.numpy as jnp

    from xsv_jax.kvcache.cache import init_kv_cache

    layer = init_kv_cache(cache, layers=1, batch=1, heads=heads, head_dim=head_dim, tokens_per_call=n)[0]
    attend = jax.jit(lambda c, q, k, v: c.attend(q, k, v)[1])
    key = jax.random.PRNGKey(seed)

    def call():
        nonlocal key
        key, *ks = jax.random.split(key, 4)
        return tuple(jax.random.normal(k, (1, heads, n, head_dim), jnp.float32) for k in ks)

    for _ in range(calls):
        layer = attend(layer, *call())
    return layer, call()


def _copy(tree):
    import jax

    return jax.tree.map(lambda x: x.copy(), tree)


def time_layer(cache, heads: int, head_dim: int, n: int, calls: int) -> dict:
    """Per-component milliseconds of one layer's step after ``calls`` calls (see the module doc)."""
    import jax

    from xsv_jax.kvcache import attention, prune
    from xsv_jax.kvcache import cache as cache_mod

    layer, (q, k_new, v_new) = _filled(cache, heads, head_dim, n, calls)
    spec = layer.spec
    out = {"length": int(layer.length), "store": spec.cap.store}
    k_work, v_work, total = jax.jit(lambda c, k, v: c.extend(k, v))(layer, k_new, v_new)

    def step(carry, q, k, v):  # the layer's step at the same fill every time (its length kept)
        c, _ = carry
        out, new = c.attend(q, k, v)
        return new.replace(length=c.length), out

    out["layer_step"] = _median_ms_donated(
        jax.jit(step, donate_argnums=0), (_copy(layer), jax.numpy.zeros_like(q)), q, k_new, v_new
    )
    out["attention"] = _median_ms(jax.jit(attention.prefix_attention), q, k_work, v_work, total)

    def scores(q, k_work, total):
        return prune.xstream_scores_from_mean(q, prune.head_mean(k_work), total, n, cache.pool_size)

    out["scores"] = _median_ms(jax.jit(scores), q, k_work, total)
    s = jax.jit(scores)(q, k_work, total)
    store = spec.cap.store
    out["top_k"] = _median_ms(jax.jit(lambda s: prune.keep_indices(s, store)), s)
    idx = prune.keep_indices(s, store)
    qz = spec.quantizer
    if qz is None:
        gathers = jax.jit(
            lambda c, kn, vn, i: (
                cache_mod._gather_parts(c.k, kn, i, c.length),
                cache_mod._gather_parts(c.v, vn, i, c.length),
            )
        )
        out["gathers"] = _median_ms(gathers, layer, k_new, v_new, idx)
        out["quantize"] = out["dequantize"] = 0.0
    else:
        quantize = jax.jit(lambda k, v, t: (qz.quantize(k, t, "k", return_values=True), qz.quantize(v, t, "v")))
        out["quantize"] = _median_ms(quantize, k_work, v_work, total)
        k_s, v_s = qz.quantize(k_work, total, "k"), qz.quantize(v_work, total, "v")
        out["gathers"] = _median_ms(jax.jit(lambda a, b, i: (a.gather(i), b.gather(i))), k_s, v_s, idx)
        deq = jax.jit(lambda c, kn: (c.k.dequantize(kn.dtype), c.v.dequantize(kn.dtype)))
        out["dequantize"] = _median_ms(deq, layer, k_new)
    if qz is None:

        def append(c, kn, vn):
            return c.replace(k=cache_mod._write(c.k, kn, c.length, 2), v=cache_mod._write(c.v, vn, c.length, 2))

        out["append"] = _median_ms_donated(jax.jit(append, donate_argnums=0), _copy(layer), k_new, v_new)
    else:
        out["append"] = 0.0  # a quantized step re-quantizes its work buffer: no separate commit
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, nargs=2, default=(112, 112), metavar=("H", "W"))
    ap.add_argument("--max-tokens", type=int, default=2048)
    ap.add_argument("--pool-size", type=int, default=16)
    ap.add_argument("--policies", nargs="+", choices=tuple(POLICIES), default=["xstream_prune", "xstream_int4"])
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--quick", action="store_true", help="the tiny model at 28 x 28, budget 64 (for the tests)")
    args = ap.parse_args(argv)

    import jax

    import xsv_jax
    from xsv_jax.kvcache.cache import CacheConfig

    config = xsv_jax.ModelConfig.tiny() if args.quick else xsv_jax.ModelConfig()
    hw = (28, 28) if args.quick else tuple(args.size)
    if args.quick:
        args.max_tokens = 64
    n = config.tokens_per_frame(hw)
    agg, cam = config.aggregator, config.camera_head
    global_calls, camera_calls = agg.depth, cam.trunk_depth * cam.num_iterations  # a frame's
    store = max(args.max_tokens, 2 * n)  # the global and the camera layers' budget (xstream)
    fills = {"room": (5, 5 * cam.num_iterations), "full": (-(-store // n) + 1, store + 1)}  # calls
    result = {
        "schema": SCHEMA,
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count()},
        "jax": jax.__version__,
        "image_hw": list(hw),
        "tokens_per_frame": n,
        "max_tokens": args.max_tokens,
        "rows": [],
    }
    header = f"{'policy':<15}{'fill':<6}{'family':<8}{'slots':>11}" + "".join(f"{c:>11}" for c in COMPONENTS)
    print(f"ms per layer call (per frame: x{global_calls} global, x{camera_calls} camera)")
    print(header)
    for name in args.policies:
        cache = CacheConfig(max_tokens=args.max_tokens, pool_size=args.pool_size, **POLICIES[name])
        for fill, length in fills.items():
            row = {"policy": name, "fill": fill}
            for family, heads, head_dim, per_call, calls, filled in (
                ("global", agg.num_heads, agg.head_dim, n, global_calls, length[0]),
                ("camera", cam.num_heads, cam.head_dim, 1, camera_calls, length[1]),
            ):
                t = time_layer(cache, heads, head_dim, per_call, filled)
                row[family] = {**t, "calls_per_frame": calls}
                slots = f"{t['length']}/{t['store']}"
                print(f"{name:<15}{fill:<6}{family:<8}{slots:>11}" + "".join(f"{t[c]:>11.3f}" for c in COMPONENTS))
            per_frame = {c: row["global"][c] * global_calls + row["camera"][c] * camera_calls for c in COMPONENTS}
            per_frame["overhead"] = per_frame["layer_step"] - per_frame["attention"]
            row["per_frame_ms"] = per_frame
            result["rows"].append(row)
    print()
    print("per frame, ms")
    print(f"{'policy':<15}{'fill':<6}" + "".join(f"{c:>12}" for c in (*COMPONENTS[2:], "overhead")))
    for row in result["rows"]:
        pf = row["per_frame_ms"]
        print(
            f"{row['policy']:<15}{row['fill']:<6}" + "".join(f"{pf[c]:>12.1f}" for c in (*COMPONENTS[2:], "overhead"))
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
