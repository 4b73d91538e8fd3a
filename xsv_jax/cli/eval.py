"""``xsv-eval``: the paper's benchmarks, one command per table column.

Usage::

    xsv-eval {video-depth,mono-depth,pose,recon} --dataset NAME --root PATH
             [--checkpoint CKPT] [--cache-policy POLICY] [--max-tokens T] [--align scale]
             [--out DIR] [--oracle] [--distributed [--coordinator HOST:PORT
             --num-processes N --process-id I]]
    xsv-eval synthetic [--frames 300 1000] [--seeds 2] [--runs RUN ...] [--budgets 2 4 8]
             [--checkpoint CKPT | --random-weights] [--size 112] [--out DIR]

Streams each sequence of the benchmark under ``--root`` (layouts in
:mod:`xsv_jax.evaluation.datasets`) through the model with the chosen KV cache, one sequence
in memory at a time, and writes under ``--out`` (default ``eval_results/<task>/<dataset>``)
the reference's result file, ``per_sequence.json`` and ``table.md`` (see
:mod:`xsv_jax.evaluation.runner`). Without ``--checkpoint`` the shipped model runs
(:mod:`xsv_jax.weights`: trained on procedural scenes, not on real images; ``run.json`` and
``table.md`` name it); ``--random-weights`` runs a random tiny model (a check of the
pipeline, not a result: the program says so, and ``run.json`` / ``table.md`` record
it). ``--oracle`` uses the ground truth as the prediction, which
checks a data root: every metric comes out perfect. With ``--distributed`` each process of a
``jax.distributed`` job evaluates its contiguous block of the sequences and process 0 writes
the merged files (``docs/distributed.md``).

``xsv-eval synthetic`` needs no data: it renders held-out procedural scenes with exact ground
truth and streams each through the model once per cache run (``unbounded`` or
``POLICY@Nf``, a budget of N frames' tokens; default: :func:`xsv_jax.evaluation.synthetic.default_runs`),
then writes ``rows.jsonl`` (one line per run, length and scene, written as it comes),
``results.json`` (the means over the scenes, the model and the settings) and ``table.md``
(printed too): depth, pose and reconstruction accuracy with the cache bytes and s/frame of
each run (:mod:`xsv_jax.evaluation.synthetic`).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Optional, Sequence

from xsv_jax.cli import (
    ArgumentParser,
    Console,
    add_compile_cache_args,
    add_distributed_args,
    add_verbosity_args,
    cache_config,
    enable_compile_cache,
    escaped_message,
    join_distributed,
)
from xsv_jax.evaluation.datasets import BENCHMARKS
from xsv_jax.evaluation.metrics_depth import ALIGNMENTS
from xsv_jax.evaluation.runner import TASKS, model_predictor, oracle_predictor, run_benchmark
from xsv_jax.io.safe_files import printable
from xsv_jax.kvcache.policies import policy_names
from xsv_jax.kvcache.quant import QUANT_MODES

__all__ = ["PROG", "build_parser", "main"]

PROG = "xsv-eval"


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    p = ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("task", choices=sorted(TASKS) + ["synthetic"])
    p.add_argument("--dataset", choices=sorted(BENCHMARKS), help="the benchmark (not for synthetic)")
    p.add_argument("--root", help="the benchmark's data folder (not for synthetic)")
    p.add_argument("--out", help="output folder (default eval_results/<task>/<dataset>)")
    p.add_argument(
        "--checkpoint",
        help="converted directory or .pth / .safetensors (default: the shipped model, trained on procedural scenes)",
    )
    p.add_argument("--random-weights", action="store_true", help="a model of random weights (a pipeline check)")
    p.add_argument("--config", help="architecture JSON for a random model")
    p.add_argument("--align", default="scale", choices=ALIGNMENTS, help="video-depth alignment (default scale)")
    p.add_argument(
        "--size",
        type=int,
        help="long side of the eval images (default 518); synthetic: the side of its square frames "
        "(default: the shipped model's, 112)",
    )
    p.add_argument("--max-sequences", type=int, help="evaluate only the first n sequences")
    p.add_argument("--oracle", action="store_true", help="the ground truth as the prediction (checks a data root)")
    p.add_argument("--method", help="row name in table.md (default: the cache policy)")
    g = p.add_argument_group("KV cache (xsv_jax.CacheConfig)")
    g.add_argument("--cache-policy", default="xstream", choices=policy_names())
    g.add_argument("--max-tokens", type=int, default=2048)
    g.add_argument("--pool-size", type=int, default=16)
    g.add_argument("--quant", default="auto", choices=("auto", *QUANT_MODES, "none"))
    g = p.add_argument_group("synthetic (xsv_jax.evaluation.synthetic)")
    g.add_argument("--frames", type=int, nargs="+", help="sequence lengths (default 300 1000)")
    g.add_argument("--seeds", type=int, default=2, help="held-out scenes per length (default 2)")
    g.add_argument("--runs", nargs="+", help="unbounded or POLICY@Nf (default: every policy, see the docs)")
    g.add_argument("--budgets", type=int, nargs="+", help="the default runs' budgets in frames (default 2 4 8)")
    g.add_argument("--trajectory", default="revisit", help="the scenes' camera path (default revisit)")
    p.add_argument("--seed", type=int, default=0, help="random weights")
    p.add_argument("--no-progress", action="store_true")
    add_verbosity_args(p)
    add_compile_cache_args(p)
    add_distributed_args(p, "sequences")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run one benchmark; print the mean metrics as JSON. Exit 2 on a usage or data error."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # --help (0) or a one-line argument error (2)
        return int(exit_.code or 0)
    console = Console.from_args(args)
    if args.task == "synthetic":
        return _synthetic(args, console)
    missing = [flag for flag, value in (("--dataset", args.dataset), ("--root", args.root)) if value is None]
    if missing:
        print(f"{PROG}: error: {args.task} needs {' and '.join(missing)}", file=sys.stderr)
        return 2
    args.size = 518 if args.size is None else args.size
    for flag, value in (("--size", args.size), ("--max-sequences", args.max_sequences)):
        if flag == "--size" and (value <= 0 or value % 14):
            print(f"{PROG}: error: --size must be a positive multiple of 14, got {value}", file=sys.stderr)
            return 2
        if flag == "--max-sequences" and value is not None and value < 1:
            print(f"{PROG}: error: --max-sequences must be >= 1, got {value}", file=sys.stderr)
            return 2
    enable_compile_cache(not args.no_compile_cache)
    console.configure_jax()
    try:
        index, count = join_distributed(args)  # before any other JAX call
    except ValueError as err:
        print(f"{PROG}: error: {escaped_message(err)}", file=sys.stderr)
        return 2
    settings = {"align": args.align, "size": args.size, "max_sequences": args.max_sequences}
    if args.oracle:
        predict, method = oracle_predictor, "ground truth"
        run_info = {"model": {"weights": "ground truth (--oracle)", "random": False}, "settings": settings}
    else:
        loaded = _load_model(args, console)
        if loaded is None:
            return 2
        params, config, model_info = loaded
        cache = cache_config(args.cache_policy, args.max_tokens, args.pool_size, args.quant)
        predict, method = model_predictor(params, config, cache), args.cache_policy
        settings.update(
            cache_policy=cache.policy,
            max_tokens=cache.max_tokens,
            pool_size=cache.pool_size,
            quant=cache.quant,
            bits=cache.bits,
            group_size=cache.group_size,
        )
        run_info = {"model": model_info, "settings": settings}
    out = pathlib.Path(args.out or pathlib.Path("eval_results") / args.task / args.dataset)
    try:
        result = run_benchmark(
            args.task,
            args.dataset,
            args.root,
            out,
            predict,
            align=args.align,
            method=args.method or method,
            long_side=args.size,
            progress=not args.no_progress and console.progress,
            max_sequences=args.max_sequences,
            process_index=index,
            processes=count,
            run_info=run_info,
        )
    except (FileNotFoundError, ValueError) as err:
        print(f"{PROG}: error: {escaped_message(err)}", file=sys.stderr)
        return 2
    if count > 1:
        here = result["evaluated_here"]
        if console.level >= 0:
            print(
                f"{PROG}: process {index} of {count} evaluated {len(here)} of {len(result['per_sequence'])} "
                f"sequences: {printable(', '.join(here))}",
                file=sys.stderr,
            )
    if index != 0:
        return 0
    print(json.dumps(result["mean"], indent=1, ensure_ascii=False))  # the result itself: always
    if console.warnings:
        print(f"wrote {printable(out)}", file=sys.stderr)
    return 0


def _load_model(args, console) -> Optional[tuple]:
    """``(params, config, model_info)`` of ``--checkpoint`` / ``--random-weights`` / the shipped
    model (:func:`xsv_jax.cli.stream.load_model`), ``model_info`` with ``num_params`` and the
    random ``seed``; warns of random weights. None after printing a one-line error."""
    import jax
    import numpy as np

    from xsv_jax.cli.stream import RANDOM_WARNING, UsageError, load_model

    try:
        params, config, model_info = load_model(
            args.checkpoint, args.config, args.seed, random_weights=args.random_weights
        )
    except UsageError as err:
        print(f"{PROG}: error: {escaped_message(err)}", file=sys.stderr)
        return None
    if model_info["random"] and console.warnings:
        print(f"{PROG}: {RANDOM_WARNING.replace('this run shows', 'these metrics show')}", file=sys.stderr)
    model_info = dict(
        model_info,
        num_params=int(sum(np.prod(x.shape) for x in jax.tree.leaves(params))),
        seed=args.seed if model_info["random"] else None,
    )
    return params, config, model_info


def _synthetic_settings(args) -> tuple:
    """(runs, frames, size) of ``xsv-eval synthetic``'s arguments; raises ValueError in one line."""
    from xsv_jax import weights
    from xsv_jax.evaluation import synthetic
    from xsv_jax.scene import TRAJECTORIES

    for flag in ("dataset", "root", "oracle", "max_sequences"):
        if getattr(args, flag) not in (None, False):
            raise ValueError(f"synthetic takes no --{flag.replace('_', '-')}")
    if args.runs and args.budgets:
        raise ValueError("give --runs or --budgets, not both")
    if args.budgets and min(args.budgets) < 1:
        raise ValueError(f"--budgets must be >= 1 frame, got {args.budgets}")
    runs = (
        [synthetic.parse_run(r) for r in args.runs]
        if args.runs
        else synthetic.default_runs(tuple(args.budgets or synthetic.DEFAULT_BUDGETS))
    )
    frames = tuple(args.frames or synthetic.DEFAULT_FRAMES)
    if min(frames) < 2:
        raise ValueError(f"--frames must be >= 2, got {list(frames)}")
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    if args.trajectory not in TRAJECTORIES:
        raise ValueError(f"--trajectory must be one of {', '.join(TRAJECTORIES)}, got {args.trajectory!r}")
    trained = weights.builtin_image_hw()
    size = args.size if args.size is not None else (trained[1] if trained else 112)
    if size <= 0 or size % 14:
        raise ValueError(f"--size must be a positive multiple of 14, got {size}")
    return runs, frames, size


def _synthetic(args, console) -> int:
    """``xsv-eval synthetic`` (the module docstring)."""
    from xsv_jax.evaluation import synthetic

    try:
        runs, frames, size = _synthetic_settings(args)
    except ValueError as err:
        print(f"{PROG}: error: {escaped_message(err)}", file=sys.stderr)
        return 2
    enable_compile_cache(not args.no_compile_cache)
    console.configure_jax()
    loaded = _load_model(args, console)
    if loaded is None:
        return 2
    params, config, model_info = loaded
    out = pathlib.Path(args.out or pathlib.Path("eval_results") / "synthetic")
    out.mkdir(parents=True, exist_ok=True)
    settings = {
        "frames": list(frames),
        "seeds": list(range(synthetic.SEED_START, synthetic.SEED_START + args.seeds)),
        "image_hw": [size, size],
        "trajectory": args.trajectory,
        "runs": [r.name for r in runs],
        "tokens_per_frame": config.tokens_per_frame((size, size)),
    }
    rows_file = out / "rows.jsonl"
    rows_file.write_text("", encoding="utf-8")

    def on_row(row):
        with open(rows_file, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")

    rows = synthetic.evaluate_synthetic(
        params,
        config,
        runs,
        frames=frames,
        seeds=args.seeds,
        image_hw=(size, size),
        trajectory=args.trajectory,
        on_row=on_row,
        progress=not args.no_progress and console.progress,
    )
    means = synthetic.mean_rows(rows)
    table = synthetic.markdown_table(means)
    (out / "results.json").write_text(
        json.dumps({"model": model_info, "settings": settings, "mean": means}, indent=1) + "\n", encoding="utf-8"
    )
    header = f"model: {model_info['weights']}{' (RANDOM weights)' if model_info['random'] else ''}\n\n"
    (out / "table.md").write_text(header + table, encoding="utf-8")
    print(header + table)  # the result itself: always
    if console.warnings:
        print(f"wrote {printable(out)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
