"""Times xsv_jax's streaming step on the same weights and frames as the reference runner.

::

    python _xsv_runner.py --weights W.pth --frames F.npy --policy P --out RUN.json \
        [--threads 2] [--max-tokens T] [--pool-size 16]
    python _xsv_runner.py --tiny --frames-count 2 --size 28 28 --policy P --out RUN.json   # smoke mode

The weights are loaded with ``xsv_jax.load_pretrained`` (the track head skipped: the
reference runs it only with query points). The step is compiled ahead of time
(:func:`xsv_jax.compile_step`) and called once on a throwaway state, then
``release_host_memory(clear_jax_caches=True)`` hands the compiler's freed memory and JAX's
caches back (as ``xsv-stream`` does); the measured stream starts from an empty state
and every step is timed up to ``jax.block_until_ready``; its peak RSS is read after the last
step. Per-component times come from the model's pieces jitted on their own (see
:func:`component_fns`) afterwards, at the final state (the unbounded cache is full then: the
components' cache write is clamped, and they attend its whole capacity).
``--tiny`` uses the built-in tiny architecture with random weights and the synthetic scene.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common

COMPONENT_REPEATS = 3


def policy_cache(policy: str, max_tokens: int, pool_size: int):
    """The :class:`xsv_jax.CacheConfig` matching a reference run of ``policy``."""
    import xsv_jax

    settings = {
        "unbounded": dict(policy="unbounded", quant=None),
        "xstream_prune": dict(policy="xstream", quant=None),
        "xstream_int4": dict(policy="xstream", quant="KCVT"),
    }
    return xsv_jax.CacheConfig(max_tokens=max_tokens, pool_size=pool_size, **settings[policy])


def component_fns(params, config, cache, state, frame):
    """Component name -> a zero-argument callable running that piece of one streaming step.

    This is the one place that reaches into xsv_jax's internals (module and function names
    may change); each piece is jitted on its own with its params passed as arguments, and
    fed inputs of the right shape taken from ``state`` and ``frame`` ([B, H, W, 3]).
    """
    import jax
    import jax.numpy as jnp

    from xsv_jax.model.aggregator import aggregator_block, embed_frames, frame_positions, layers_needed
    from xsv_jax.model.heads.camera import camera_stream
    from xsv_jax.model.layers import apply_block, layer_names, rope_tables
    from xsv_jax.model.network import dense_heads

    b, h, w, _ = frame.shape
    agg = config.aggregator
    n = config.tokens_per_frame((h, w))
    block = aggregator_block(agg)
    pos = rope_tables(frame_positions(config, (h, w)), agg.embed_dim // agg.num_heads, agg.rope_freq)
    kv = state.global_kv

    embed = jax.jit(lambda p, x: embed_frames(p, x[:, None], config, first_frame=False))
    tokens = embed(params["aggregator"], frame)  # [B, 1, N, C]
    x = tokens[:, 0]

    @jax.jit
    def frame_blocks(p, x):
        for name in layer_names("frame_blocks", agg.depth):
            x, _ = apply_block(block, p[name], x, pos)
        return x

    ids = None
    if kv[0].ids is not None:
        ids = jnp.broadcast_to(state.frame * n + jnp.arange(n, dtype=jnp.int32), (b, n))

    @jax.jit
    def global_blocks(p, x, kv):
        kv = list(kv)
        for i, name in enumerate(layer_names("global_blocks", agg.depth)):
            x, kv[i] = apply_block(block, p[name], x, pos, None, kv[i], ids)
        return x, tuple(kv)

    both = jnp.concatenate([tokens, tokens], axis=-1)  # [B, 1, N, 2C]
    inter = {i: both for i in layers_needed(config)}
    camera = jax.jit(lambda p, t, ckv, f: camera_stream(p, t, config.camera_head, ckv, f))
    depth_cfg, point_cfg = config.replace(point_head=None), config.replace(depth_head=None)
    depth = jax.jit(lambda p, i: dense_heads(p, i, depth_cfg, (h, w)))
    point = jax.jit(lambda p, i: dense_heads(p, i, point_cfg, (h, w)))
    return {
        "patch_embed": lambda: embed(params["aggregator"], frame),
        "frame_blocks": lambda: frame_blocks(params["aggregator"], x),
        "global_blocks": lambda: global_blocks(params["aggregator"], x, kv),
        "camera_head": lambda: camera(params["camera_head"], both[:, :, 0], state.camera_kv, state.frame),
        "depth_head": lambda: depth({"depth_head": params["depth_head"]}, inter),
        "point_head": lambda: point({"point_head": params["point_head"]}, inter),
    }


def time_components(fns: dict, repeats: int = COMPONENT_REPEATS) -> tuple[dict, list[str]]:
    """Median seconds of each component after a compiling call; failures are reported, not raised."""
    import jax

    times, errors = {}, []
    for name, fn in fns.items():
        try:
            jax.block_until_ready(fn())
            samples = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fn())
                samples.append(time.perf_counter() - t0)
            times[name] = statistics.median(samples)
        except Exception as err:  # a renamed internal must not cost the whole benchmark
            errors.append(f"{name}: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}")
    return times, errors


def time_scan(params, config, cache, video, chunk: int) -> tuple[float, dict]:
    """Seconds per frame of ``xsv_jax.stream_scan`` over the whole video (``chunk`` frames at a
    time), compiled ahead of time, one timed run; and its outputs ``{name: [S, ...]}``."""
    import jax

    import xsv_jax

    v = jax.device_put(video[None])
    scan = xsv_jax.compile_scan(params, v, config=config, cache=cache, chunk=chunk)
    t0 = time.perf_counter()
    out = jax.block_until_ready(scan(params, v))
    seconds = (time.perf_counter() - t0) / video.shape[0]
    return seconds, saved_outputs(out)


def saved_outputs(out: dict) -> dict:
    """The outputs ``--outputs`` saves (``_common.OUTPUTS``) of the first stream of a batch,
    ``depth`` without its channel axis (as the reference runner saves them)."""
    import numpy as np

    return {
        "pose_enc": np.asarray(out["pose_enc"][0]),
        "depth": np.asarray(out["depth"][0, ..., 0]),
        "world_points": np.asarray(out["world_points"][0]),
    }


def _load(args):
    import numpy as np

    import xsv_jax

    if args.tiny:
        from xsv_jax.scene import synthetic_scene

        config = xsv_jax.ModelConfig.tiny()
        params = xsv_jax.random_params(config, 0)
        if args.precision != "float32":
            params = xsv_jax.model.precision.cast_matmul_weights(params, args.precision)
        video = synthetic_scene(args.frames_count, tuple(args.size), seed=0)["images"]
        return params, config, video
    matmul_dtype = None if args.precision == "float32" else args.precision
    params, config = xsv_jax.load_pretrained(args.weights, skip=("track_head",), matmul_dtype=matmul_dtype)
    return params, config, np.load(args.frames)


def run(args) -> dict:
    cpus = _common.pin_threads(args.threads)
    import jax
    import numpy as np

    import xsv_jax

    t0 = time.perf_counter()
    params, config, video = _load(args)
    jax.block_until_ready(params)
    load_s = time.perf_counter() - t0
    s, h, w, _ = video.shape
    n = config.tokens_per_frame((h, w))
    max_tokens = args.max_tokens or 4 * n
    cache = policy_cache(args.policy, max_tokens, args.pool_size)
    max_frames = s  # the stream's length, as the reference's caches hold what they hold (init_state)
    frames = [jax.device_put(np.ascontiguousarray(video[i][None])) for i in range(s)]

    def fresh():
        return xsv_jax.init_state(config, cache, image_hw=(h, w), max_frames=max_frames)

    t0 = time.perf_counter()
    step = xsv_jax.compile_step(params, fresh(), frames[0], config=config, cache=cache)
    jax.block_until_ready(step(params, fresh(), frames[0]))
    first_call = time.perf_counter() - t0
    step_temp = step.compiled.memory_analysis().temp_size_in_bytes  # XLA's temporaries of one step
    xsv_jax.stream.hostmem.release_host_memory(clear_jax_caches=True)

    _common.reset_peak_rss()
    state, latency, cpu = fresh(), [], []
    saved = {k: [] for k in _common.OUTPUTS}
    for frame in frames:
        t0, c0 = time.perf_counter(), time.process_time()
        state, out = step(params, state, frame)
        jax.block_until_ready(out)
        latency.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if args.outputs:  # after the clock: a copy to the host
            for k, v in saved_outputs(out).items():
                saved[k].append(v)
    stream_peak = _common.hwm_rss_bytes()
    if args.outputs:
        _common.save_outputs(args.outputs, saved)
    cache_len = int(out["cache_len"])

    components, errors = {}, []
    if not args.no_components:
        try:
            fns = component_fns(params, config, cache, state, frames[-1])
        except Exception as err:
            fns, errors = {}, [f"setup: {type(err).__name__}: {err}"]
        components, more = time_components(fns)
        errors += more
    peak_before_scan = _common.peak_rss_bytes()
    scan = scan_peak = None
    if args.scan_chunk:
        _common.reset_peak_rss()
        scan, scan_out = time_scan(params, config, cache, video, args.scan_chunk)
        scan_peak = _common.hwm_rss_bytes()
        if args.outputs:
            _common.save_outputs(args.outputs, {k: list(v) for k, v in scan_out.items()}, prefix="scan_")
    note = "each piece jitted alone, at the final state; median of 3 calls"
    if errors:
        note += "; failed: " + "; ".join(errors)
    first10, last10 = _common.first_last(latency)
    dev = jax.devices()[0]
    return {
        "schema": _common.RUN_SCHEMA,
        "impl": "xsv_jax",
        "policy": args.policy,
        "frames": s,
        "image_hw": [h, w],
        "tokens_per_frame": n,
        "threads": args.threads,
        "cpus": cpus,
        "max_tokens": None if args.policy == "unbounded" else max_tokens,
        "pool_size": None if args.policy == "unbounded" else args.pool_size,
        "model": "tiny" if args.tiny else "weights",
        "precision": args.precision,
        "device": getattr(dev, "device_kind", str(dev)),
        "latency_s": latency,
        "first10_median_s": first10,
        "last10_median_s": last10,
        "cpu_s": cpu,
        "last10_cpu_median_s": _common.first_last(cpu)[1],
        "components_s": components,
        "components_note": note,
        "scan_chunk": args.scan_chunk or None,
        "scan_s_per_frame": scan,
        "scan_peak_rss_bytes": scan_peak,
        "peak_rss_bytes": peak_before_scan,
        "stream_peak_rss_bytes": stream_peak,
        "step_temp_bytes": step_temp,
        "load_s": load_s,
        "compile_s": max(first_call - (last10 or 0.0), 0.0),
        "cache_len": cache_len,
        "versions": {
            "jax": jax.__version__,
            "xsv_jax": xsv_jax.__version__,
            "python": platform.python_version(),
            "backend": jax.default_backend(),
        },
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", help="the .pth the reference runner also loads")
    p.add_argument("--frames", help="[S, H, W, 3] float32 .npy in [0, 1]")
    p.add_argument("--tiny", action="store_true", help="smoke mode: tiny random model, synthetic frames")
    p.add_argument("--frames-count", type=int, default=2, help="--tiny: number of frames")
    p.add_argument("--size", type=int, nargs=2, default=(28, 28), metavar=("H", "W"), help="--tiny: frame size")
    p.add_argument("--policy", required=True, choices=_common.POLICIES)
    p.add_argument("--out", required=True)
    p.add_argument(
        "--outputs",
        help="also save the per-frame pose, depth and points of the stream "
        "(and, with --scan-chunk, of the scan: keys scan_*) here (.npz)",
    )
    p.add_argument("--threads", type=int)
    p.add_argument("--max-tokens", type=int, help="bounded budget (default: 4 frames' tokens)")
    p.add_argument("--pool-size", type=int, default=16)
    p.add_argument("--no-components", action="store_true", help="skip the per-component timings")
    p.add_argument(
        "--scan-chunk",
        type=int,
        default=0,
        help="also time stream_scan over the whole video in chunks of this many frames (0: no)",
    )
    p.add_argument(
        "--precision",
        choices=("float32", "bfloat16"),
        default="float32",
        help="bfloat16: dense-layer weights in bfloat16 (xsv_jax.model.precision)",
    )
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if not args.tiny and not (args.weights and args.frames):
        raise SystemExit("--weights and --frames are required (or --tiny)")
    result = run(args)
    pathlib.Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
