"""Times the PyTorch reference's streaming inference (runs inside a torch environment).

Two commands::

    python _reference_runner.py make-weights --reference CHECKOUT --out W.pth [--seed 0]
    python _reference_runner.py run --reference CHECKOUT --weights W.pth --frames F.npy \
        --policy P --out RUN.json [--threads 2] [--max-tokens T] [--pool-size 16] [--device cpu]

``CHECKOUT`` is a checkout of StreamVGGT or XStreamVGGT (a folder holding
``src/streamvggt``); it is imported from there at run time. The XStreamVGGT budget is set
through its own environment variables (``KV_CACHE_SIZE``, ``KV_POOL_SIZE``,
``KV_PRUNE_MODE``, ``KV_QUANT_MODE``), read when the model is built.

``run`` streams the frames through ``model.inference`` (the reference's streaming loop with its
KV cache) under ``torch.no_grad``. Per-frame latency is the time between the loop asking for
consecutive frames (the frames are handed over by an iterator that records when each is
taken); per-component times come from forward pre-/post-hooks on the reference's modules.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pathlib
import platform
import sys
import time
import types

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common


def _import_reference(checkout: str):
    """``StreamVGGT`` from a checkout, with a stand-in for the one ``transformers`` import.

    ``models/streamvggt.py`` imports ``transformers.file_utils.ModelOutput`` only as the base
    class of its output dataclass; when transformers is absent a plain class takes its place.
    """
    src = pathlib.Path(checkout) / "src"
    if not (src / "streamvggt").is_dir():
        raise FileNotFoundError(f"{checkout} is not a StreamVGGT / XStreamVGGT checkout (no src/streamvggt)")
    sys.path.insert(0, str(src))
    try:
        import transformers.file_utils  # noqa: F401
    except ImportError:

        class ModelOutput:  # the dataclass subclass only needs a base class
            pass

        pkg = types.ModuleType("transformers")
        sub = types.ModuleType("transformers.file_utils")
        sub.ModelOutput = ModelOutput
        pkg.file_utils = sub
        sys.modules.setdefault("transformers", pkg)
        sys.modules.setdefault("transformers.file_utils", sub)
    from streamvggt.models.streamvggt import StreamVGGT

    return StreamVGGT


def make_weights(args) -> None:
    """``StreamVGGT()`` default init with ``torch.manual_seed(seed)``, saved as a state_dict."""
    import torch

    StreamVGGT = _import_reference(args.reference)
    torch.manual_seed(args.seed)
    model = StreamVGGT()
    out = pathlib.Path(args.out)
    tmp = out.with_suffix(out.suffix + ".part")
    torch.save(model.state_dict(), tmp)
    tmp.rename(out)
    print(f"wrote {out} ({sum(p.numel() for p in model.parameters())} params)")


def _set_policy_env(policy: str, max_tokens: int, pool_size: int) -> None:
    """XStreamVGGT reads its cache settings from the environment when ``Attention`` is built."""
    os.environ["KV_CACHE_SIZE"] = str(max_tokens)
    os.environ["KV_POOL_SIZE"] = str(pool_size)
    os.environ["KV_PRUNE_MODE"] = "XStreamVGGT"
    os.environ["KV_QUANT_MODE"] = "KCVT"
    os.environ.setdefault("USE_XFORMERS", "0")


class _Clock:
    """Wall time, synchronising the device first when it is a GPU."""

    def __init__(self, torch, device):
        self.sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def __call__(self) -> float:
        self.sync()
        return time.perf_counter()


class _FrameFeed:
    """An iterable of frame dicts that records when ``model.inference`` takes each one."""

    def __init__(self, frames, clock):
        self.frames, self.clock, self.taken, self.cpu = frames, clock, [], []

    def __iter__(self):
        for f in self.frames:
            self.taken.append(self.clock())
            self.cpu.append(time.process_time())
            yield f


def _component_modules(model) -> dict:
    """Component name -> the reference modules whose forward time it sums."""
    agg = model.aggregator
    return {
        "patch_embed": [agg.patch_embed],
        "frame_blocks": list(agg.frame_blocks),
        "global_blocks": list(agg.global_blocks),
        "camera_head": [model.camera_head],
        "depth_head": [model.depth_head],
        "point_head": [model.point_head],
    }


def _attach_timers(model, clock, totals: dict) -> list:
    """Forward hooks adding each component's time into ``totals[name]`` (the current frame)."""
    handles = []
    for name, modules in _component_modules(model).items():
        for m in modules:

            def pre(_mod, _inp, _name=name, _m=m):
                _m._bench_t0 = clock()

            def post(_mod, _inp, _out, _name=name, _m=m):
                totals[_name] = totals.get(_name, 0.0) + clock() - _m._bench_t0

            handles += [m.register_forward_pre_hook(pre), m.register_forward_hook(post)]
    return handles


def run(args) -> dict:
    cpus = _common.pin_threads(args.threads)
    _set_policy_env(args.policy, args.max_tokens, args.pool_size)
    import numpy as np
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    clock = _Clock(torch, device)
    StreamVGGT = _import_reference(args.reference)

    t0 = time.perf_counter()
    model = StreamVGGT()
    state = torch.load(args.weights, map_location="cpu", weights_only=True, mmap=True)
    model.load_state_dict(state, strict=True)
    del state
    model = model.to(device).eval()
    load_s = time.perf_counter() - t0

    video = np.load(args.frames)  # [S, H, W, 3] in [0, 1]
    s, h, w, _ = video.shape
    frames = [
        {"img": torch.from_numpy(np.ascontiguousarray(video[i].transpose(2, 0, 1)))[None].to(device)} for i in range(s)
    ]

    per_frame: list[dict] = []
    totals: dict = {}
    handles = _attach_timers(model, clock, totals)
    feed = _FrameFeed(frames, clock)

    def new_frame_hook(*_):
        totals.clear()

    # reset per-frame component totals when the aggregator starts a frame (before its children)
    handles.append(model.aggregator.register_forward_pre_hook(new_frame_hook))
    handles.append(model.point_head.register_forward_hook(lambda *_: per_frame.append(dict(totals))))

    _common.reset_peak_rss()
    autocast = (
        torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        if args.precision == "bfloat16"
        else contextlib.nullcontext()
    )
    with torch.no_grad(), autocast, open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        result = model.inference(feed)  # the quantizing branch prints per layer: silenced
        end, end_cpu = clock(), time.process_time()
    stream_peak = _common.hwm_rss_bytes()
    for hnd in handles:
        hnd.remove()

    if args.outputs:
        _common.save_outputs(
            args.outputs,
            {
                "pose_enc": [r["camera_pose"][0].float().cpu().numpy() for r in result.ress],
                "depth": [r["depth"][0, ..., 0].float().cpu().numpy() for r in result.ress],
                "world_points": [r["pts3d_in_other_view"][0].float().cpu().numpy() for r in result.ress],
            },
        )
    stamps = feed.taken + [end]
    latency = [b - a for a, b in zip(stamps[:-1], stamps[1:])]
    cpu_stamps = feed.cpu + [end_cpu]
    cpu = [b - a for a, b in zip(cpu_stamps[:-1], cpu_stamps[1:])]
    first10, last10 = _common.first_last(latency)
    tail = per_frame[-10:]
    components = {k: _common.median_of([f.get(k, 0.0) for f in tail]) for k in _common.COMPONENTS}
    tokens = (h // 14) * (w // 14) + 5
    return {
        "schema": _common.RUN_SCHEMA,
        "impl": "reference",
        "policy": args.policy,
        "frames": s,
        "image_hw": [h, w],
        "tokens_per_frame": tokens,
        "threads": args.threads,
        "cpus": cpus,
        "max_tokens": None if args.policy == "unbounded" else args.max_tokens,
        "pool_size": None if args.policy == "unbounded" else args.pool_size,
        "reference": str(args.reference),
        "device": str(device),
        "precision": args.precision,
        "latency_s": latency,
        "first10_median_s": first10,
        "last10_median_s": last10,
        "cpu_s": cpu,
        "last10_cpu_median_s": _common.first_last(cpu)[1],
        "components_s": components,
        "components_note": "forward hooks on the reference modules; median over the last 10 frames",
        "peak_rss_bytes": _common.peak_rss_bytes(),
        "stream_peak_rss_bytes": stream_peak,
        "load_s": load_s,
        "compile_s": None,
        "versions": {
            "torch": torch.__version__,
            "python": platform.python_version(),
            "torch_threads": torch.get_num_threads(),
        },
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    mw = sub.add_parser("make-weights", help="save StreamVGGT() default-initialised weights")
    mw.add_argument("--reference", required=True)
    mw.add_argument("--out", required=True)
    mw.add_argument("--seed", type=int, default=0)
    r = sub.add_parser("run", help="stream frames through model.inference and time it")
    r.add_argument("--reference", required=True)
    r.add_argument("--weights", required=True)
    r.add_argument("--frames", required=True)
    r.add_argument("--policy", required=True, choices=_common.POLICIES)
    r.add_argument("--out", required=True)
    r.add_argument("--outputs", help="also save the per-frame pose, depth and points here (.npz)")
    r.add_argument("--threads", type=int)
    r.add_argument("--max-tokens", type=int, default=2048)
    r.add_argument("--pool-size", type=int, default=16)
    r.add_argument("--device", default="cpu")
    r.add_argument(
        "--precision",
        choices=("float32", "bfloat16"),
        default="float32",
        help="bfloat16: run under torch.autocast(dtype=torch.bfloat16)",
    )
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "make-weights":
        make_weights(args)
        return 0
    result = run(args)
    pathlib.Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
