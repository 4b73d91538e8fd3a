"""``xsv-convert CHECKPOINT OUT_DIR [--config ARCH.json]``: a PyTorch checkpoint -> Flax params.

Reads StreamVGGT's ``checkpoints.pth`` (or VGGT's ``model.pt`` / ``model.safetensors``; the
same key layout) without PyTorch and without executing anything from the file, maps every key
strictly, and writes ``OUT_DIR/params.safetensors``, ``OUT_DIR/config.json`` and
``OUT_DIR/report.json``. Any error exits non-zero with a one-line reason and leaves no
partial ``OUT_DIR``; so does SIGTERM or SIGHUP (exit status 128 + the signal number), and the
partial directory a SIGKILL leaves is removed by the next conversion into the same OUT_DIR.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    from xsv_jax.cli import ArgumentParser, add_verbosity_args
    from xsv_jax.model.heads import registry

    p = ArgumentParser(prog="xsv-convert", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="a .pth (torch.save state_dict) or .safetensors checkpoint")
    p.add_argument("out_dir", help="directory to create (must not exist or be empty)")
    p.add_argument(
        "--config",
        help="architecture JSON in the reference schema (constructor arguments per "
        "module, as the fixtures' config.json) or the project's own schema; "
        "default: the released StreamVGGT",
    )
    p.add_argument(
        "--skip",
        action="append",
        default=[],
        metavar="HEAD",
        help=f"leave out a head ({', '.join(registry.skippable())}); repeatable",
    )
    p.add_argument("--no-strict", action="store_true", help="load what matches and report the rest instead of failing")
    add_verbosity_args(p)  # -q (--quiet): no progress bar, no report on stdout; -v: the full report of an error
    return p


class _Terminated(BaseException):
    """Raised in the main thread by SIGTERM / SIGHUP, so that cleanup handlers run."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def _signals_raise():
    """Turn SIGTERM and SIGHUP into :class:`_Terminated` for the duration (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        raise _Terminated(signum)

    names = [n for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n)]
    previous = {n: signal.signal(getattr(signal, n), handler) for n in names}
    try:
        yield
    finally:
        for n, h in previous.items():
            signal.signal(getattr(signal, n), h)


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # --help (0) or a one-line argument error (2)
        return int(exit_.code or 0)
    try:
        with _signals_raise():
            from xsv_jax.loading.converted import convert_checkpoint
            from xsv_jax.model.config import ModelConfig

            config = ModelConfig.from_json_file(args.config) if args.config else ModelConfig()
            report = convert_checkpoint(
                args.checkpoint,
                args.out_dir,
                config,
                strict=not args.no_strict,
                skip=args.skip,
                progress=not args.quiet,
            )
    except _Terminated as e:
        print(f"xsv-convert: terminated by signal {e.signum}; no output written", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:
        print("xsv-convert: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # one-line reason; the full report is in the exception text
        from xsv_jax.cli.stream import config_hint
        from xsv_jax.io.safe_files import printable

        first = printable(str(e).splitlines()[0]) if str(e) else type(e).__name__
        print(f"xsv-convert: error: {first}{config_hint(e, args.config)}", file=sys.stderr)
        if "\n" in str(e) and args.verbose:  # the whole report (every missing / mis-shaped key) with -v
            print(str(e), file=sys.stderr)
        return 2
    if not args.quiet:
        summary = {
            "out_dir": args.out_dir,
            "keys_loaded": len(report["loaded"]),
            "num_params": report["num_params"],
            "skipped_keys": len(report["skipped"]),
            "missing": len(report["missing"]),
            "unexpected": len(report["unexpected"]),
            "mismatched": len(report["mismatched"]),
            "sha256": report["sha256"],
        }
        print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
