"""``xsv-train``: train a model from ground truth on procedural scenes (``docs/training.md``).

Usage::

    xsv-train CONFIG [--output-dir DIR] [--no-progress] [-q | -v] [--no-compile-cache]
    xsv-train CONFIG --export MODEL_DIR [--step N]

``CONFIG`` is a TOML (or JSON) file of the keys of :func:`xsv_jax.training.parse_config`
(``examples/train_small.toml``). The run writes ``config.json``, ``metrics.jsonl``,
``curves.png`` and ``checkpoints/`` under its ``output_dir``; started again with the same
command after a kill it resumes from its last checkpoint and continues as the uninterrupted
run would have. A bad config, a config that differs from the one the run started with, or an
unreadable checkpoint is one line on stderr and exit code 2; Ctrl-C stops the run (exit 130),
the same command resumes it.

With ``--export MODEL_DIR`` nothing is trained: the run's newest checkpoint (or that of
``--step N``) is written as a model directory (``config.json``, ``params.safetensors``,
``training.json``; :func:`xsv_jax.training.export_model`) that ``xsv-stream --checkpoint
MODEL_DIR`` and :func:`xsv_jax.load_pretrained` read.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Optional, Sequence

from xsv_jax.cli import (
    ArgumentParser,
    Console,
    add_compile_cache_args,
    add_verbosity_args,
    enable_compile_cache,
    escaped_message,
)

__all__ = ["PROG", "build_parser", "main"]

PROG = "xsv-train"


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    p = ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("config", help="the run's config file (.toml, or JSON)")
    p.add_argument("--output-dir", help="the run's folder (default: the config's output_dir)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--export",
        metavar="MODEL_DIR",
        help="train nothing: write the run's newest checkpoint (or --step's) as a model directory",
    )
    p.add_argument("--step", type=int, help="with --export: the checkpoint's step (default: the newest)")
    add_verbosity_args(p)
    add_compile_cache_args(p)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Train (or resume) one run; print the last evaluation as JSON. Exit 2 on a config or
    resume error, 130 on Ctrl-C."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # --help (0) or a one-line argument error (2)
        return int(exit_.code or 0)
    console = Console.from_args(args)
    from xsv_jax import training

    try:
        cfg = training.load_config(args.config, output_dir=args.output_dir)
    except training.TrainError as err:
        print(f"{PROG}: error: {escaped_message(err)}", file=sys.stderr)
        return 2
    if args.step is not None and not args.export:
        print(f"{PROG}: error: --step goes with --export", file=sys.stderr)
        return 2
    enable_compile_cache(not args.no_compile_cache)
    console.configure_jax()
    if args.export:
        try:
            info = training.export_model(cfg.output_dir, args.export, step=args.step)
        except training.TrainError as err:
            print(f"{PROG}: error: {escaped_message(err)}", file=sys.stderr)
            return 2
        console.result(
            f"wrote {args.export}: the model of step {info['step']} ({info['num_params'] / 1e6:.2f} M params)"
        )
        return 0
    console.debug(f"config: {json.dumps(cfg.to_dict())}")
    last = {"step": 0}

    def on_step(step, record):
        last["step"] = step

    try:
        result = training.run(
            cfg, progress=console.progress and not args.no_progress, on_step=on_step, log=console.info
        )
    except training.TrainError as err:
        print(f"{PROG}: error: {escaped_message(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"{PROG}: interrupted after step {last['step']}; run the same command to resume from the last checkpoint",
            file=sys.stderr,
        )
        return 130
    if result["curves"] is False and console.warnings:
        print(
            f"{PROG}: matplotlib is not installed: no {training.CURVES_FILE} (pip install matplotlib)", file=sys.stderr
        )
    if result["seconds_per_step"] is not None:
        console.info(
            f"{result['step'] - (result['resumed_from'] or 0)} steps: first {result['first_step_seconds']:.2f} s "
            f"(compilation included), then {result['seconds_per_step']:.3f} s/step"
        )
    evals = [r for r in result["records"] if r.get("split") == "eval"]
    if evals:
        print(json.dumps(evals[-1], indent=1))  # the result itself: always
    console.result(f"wrote {cfg.output_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
