"""Command-line programs (``xsv-stream``, ``xsv-bench``, ``xsv-eval``) and the helpers they share.

:func:`cache_config` builds a :class:`~xsv_jax.CacheConfig` from command-line style values
(:func:`parse_policy_options` reads ``--policy-option NAME=VALUE``);
:func:`add_distributed_args` and :func:`join_distributed` are the one way ``xsv-stream`` and
``xsv-eval`` join a ``jax.distributed`` job (``--distributed [--coordinator HOST:PORT
--num-processes N --process-id I]``, ``docs/distributed.md``);
:class:`ArgumentParser` makes every argument error one line (exit code 2), :class:`Console` and
:func:`add_verbosity_args` are ``-q/-v``, :func:`enable_compile_cache` turns on JAX's persistent
compilation cache (``--no-compile-cache`` turns it off); the model helpers the programs use
(``ModelConfig.tiny``, ``xsv_jax.random_params``, ``xsv_jax.cache_bytes_in_use``,
``xsv_jax.format_bytes``) are part of the library's API.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
from typing import Optional

__all__ = [
    "ArgumentParser",
    "COMPILE_CACHE",
    "Console",
    "add_compile_cache_args",
    "add_distributed_args",
    "add_verbosity_args",
    "cache_config",
    "compile_cache_dir",
    "enable_compile_cache",
    "escaped_message",
    "join_distributed",
    "one_line",
    "parse_policy_options",
]


def cache_config(
    policy: str = "xstream",
    max_tokens: int = 2048,
    pool_size: int = 16,
    quant: Optional[str] = "auto",
    bits: int = 4,
    group_size: int = 64,
    budget_cap: Optional[float] = None,
    policy_options: tuple = (),
):
    """A :class:`~xsv_jax.CacheConfig`; ``quant`` may also be ``"none"`` (no quantization).
    ``policy_options`` as :func:`parse_policy_options` gives them. Raises ``ValueError`` (one
    line) for settings the config refuses."""
    from xsv_jax.kvcache.cache import CacheConfig

    if isinstance(quant, str) and quant.lower() == "none":
        quant = None
    return CacheConfig(
        policy=policy,
        max_tokens=max_tokens,
        pool_size=pool_size,
        quant=quant,
        bits=bits,
        group_size=group_size,
        scale_dtype="float32",
        budget_cap=budget_cap,
        policy_options=tuple(policy_options),
    )


def parse_policy_options(items) -> tuple:
    """``--policy-option NAME=VALUE`` items -> ``((name, value), ...)`` for
    ``CacheConfig(policy_options=...)``. A value is read as a Python literal (``250``, ``0.5``,
    ``None``, ``True``) and otherwise kept as text (``coverage``); the policy checks the names and
    values. Raises ``ValueError`` for an item without ``=`` or a name given twice."""
    import ast

    options = {}
    for item in items or ():
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"--policy-option expects NAME=VALUE, got {item!r}")
        if name in options:
            raise ValueError(f"--policy-option {name} given twice")
        try:
            options[name] = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            options[name] = text.strip()
    return tuple(options.items())


def add_distributed_args(parser, what: str) -> None:
    """Adds ``--distributed``, ``--coordinator``, ``--num-processes`` and ``--process-id`` to
    ``parser``; ``what`` says what each process takes its share of (for the help text)."""
    d = parser.add_argument_group("several processes (jax.distributed; docs/distributed.md)")
    d.add_argument(
        "--distributed",
        action="store_true",
        help=f"join a jax.distributed job and run this process's share of the {what}",
    )
    d.add_argument(
        "--coordinator", metavar="HOST:PORT", help="address of process 0 (default: from the cluster environment)"
    )
    d.add_argument(
        "--num-processes", type=int, metavar="N", help="processes in the job (default: from the environment)"
    )
    d.add_argument(
        "--process-id", type=int, metavar="I", help="this process's index, 0 .. N-1 (default: from the environment)"
    )


def check_distributed_args(args) -> None:
    """Raises ``ValueError`` (a one-line message naming the flag) for inconsistent
    ``--distributed`` flags; checks only, joins nothing."""
    given = [
        f"--{name.replace('_', '-')}"
        for name in ("coordinator", "num_processes", "process_id")
        if getattr(args, name) is not None
    ]
    if not args.distributed:
        if given:
            raise ValueError(f"{', '.join(given)} need --distributed")
        return
    n, i = args.num_processes, args.process_id
    if n is not None and n < 1:
        raise ValueError(f"--num-processes must be >= 1, got {n}")
    if i is not None and i < 0:
        raise ValueError(f"--process-id must be >= 0, got {i}")
    if n is not None and i is not None and i >= n:
        raise ValueError(f"--process-id {i} is out of range for --num-processes {n} (0 .. {n - 1})")
    if args.coordinator is not None:
        host, _, port = args.coordinator.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"--coordinator must be HOST:PORT, got {args.coordinator!r}")
        if (n is None or i is None) and n != 1:
            raise ValueError("--coordinator needs --num-processes and --process-id")


def join_distributed(args) -> tuple[int, int]:
    """``(process index, process count)`` of this run: ``(0, 1)`` without ``--distributed``;
    with it, joins the job (:func:`xsv_jax.parallel.distributed.initialize`, before any other JAX call)
    first.

    Raises ``ValueError`` with a one-line message for bad flags or a job that cannot be joined.
    """
    check_distributed_args(args)
    if not args.distributed:
        return 0, 1
    import jax

    from xsv_jax.parallel.distributed import initialize

    try:
        initialize(args.coordinator, args.num_processes, args.process_id)
    except Exception as err:
        text = str(err).strip().splitlines()
        raise ValueError(f"cannot join the jax.distributed job: {text[0] if text else type(err).__name__}") from err
    return jax.process_index(), jax.process_count()


# ----------------------------------------------------------------------------- shared by every CLI


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose argument errors are one line on stderr,
    ``PROG: error: MESSAGE``, with exit code 2; the usage is printed only by ``--help``."""

    def error(self, message: str):
        self.exit(
            2,
            f"{self.prog}: error: {message.strip().splitlines()[0] if message.strip() else 'bad arguments'}"
            f" (--help for usage)\n",
        )


def add_verbosity_args(parser) -> None:
    """Adds ``-q/--quiet`` and ``-v/--verbose`` (each may be repeated); see :class:`Console`."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument(
        "-q",
        "--quiet",
        action="count",
        default=0,
        help="less output: -q prints only the result line, warnings and errors (no progress bar); -qq only errors",
    )
    g.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="more output: -v adds the settings, the compilation cache and per-chunk progress; "
        "-vv also JAX's log of every compilation",
    )


class Console:
    """What a CLI prints, by verbosity level ``verbose - quiet`` (``-q`` -1, ``-qq`` -2, ``-v`` 1):

    * :meth:`result` (level >= -1): the one line that says what was written;
    * :meth:`info` (level >= 0, the default): progress messages, the random-model warning;
    * :meth:`debug` (level >= 1): settings, the compilation cache, per-chunk progress;
    * warnings are shown at level >= -1; the progress bar at level >= 0; errors always.
    """

    def __init__(self, level: int = 0, stream=None):
        self.level = int(level)
        self._stream = stream

    @classmethod
    def from_args(cls, args) -> "Console":
        """The console of parsed arguments with :func:`add_verbosity_args`'s flags."""
        return cls(getattr(args, "verbose", 0) - getattr(args, "quiet", 0))

    def _print(self, message: str) -> None:
        print(message, file=self._stream if self._stream is not None else sys.stdout, flush=True)

    def result(self, message: str) -> None:
        """The run's outcome (shown unless ``-qq``)."""
        if self.level >= -1:
            self._print(message)

    def info(self, message: str) -> None:
        """A normal message (hidden by ``-q``)."""
        if self.level >= 0:
            self._print(message)

    def debug(self, message: str) -> None:
        """A detail (shown with ``-v``)."""
        if self.level >= 1:
            self._print(message)

    @property
    def progress(self) -> bool:
        """Whether a progress bar is shown."""
        return self.level >= 0

    @property
    def warnings(self) -> bool:
        """Whether warnings are shown."""
        return self.level >= -1

    def configure_jax(self) -> None:
        """``-vv``: JAX logs every compilation (``jax_log_compiles``)."""
        if self.level >= 2:
            import jax

            jax.config.update("jax_log_compiles", True)


#: the compilation cache's folder under ``$XSV_CACHE`` (default ``~/.cache/xsv_jax``)
COMPILE_CACHE_SUBDIR = "jax_compilation_cache"


def add_compile_cache_args(parser) -> None:
    """Adds ``--no-compile-cache`` (see :func:`enable_compile_cache`)."""
    parser.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not read or write the persistent JAX compilation cache (default: "
        f"$XSV_CACHE/{COMPILE_CACHE_SUBDIR}, or $JAX_COMPILATION_CACHE_DIR when set)",
    )


def compile_cache_dir() -> pathlib.Path:
    """The CLIs' persistent compilation cache: ``$JAX_COMPILATION_CACHE_DIR`` when set, else
    ``$XSV_CACHE/jax_compilation_cache`` (``XSV_CACHE`` defaults to ``~/.cache/xsv_jax``)."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return pathlib.Path(os.environ["JAX_COMPILATION_CACHE_DIR"]).expanduser()
    from xsv_jax.loading.hub import cache_root

    return cache_root() / COMPILE_CACHE_SUBDIR


class CompileCacheStats:
    """Counts the persistent cache's hits and misses of this process (JAX's monitoring events)."""

    _EVENTS = {"/jax/compilation_cache/cache_hits": "hits", "/jax/compilation_cache/cache_misses": "misses"}

    def __init__(self):
        self.hits = 0
        self.misses = 0
        self.enabled = False
        self.dir: Optional[str] = None
        self._registered = False

    def register(self) -> None:
        if self._registered:
            return
        import jax

        def listen(event, **_):
            name = self._EVENTS.get(event)
            if name is not None:
                setattr(self, name, getattr(self, name) + 1)

        jax.monitoring.register_event_listener(listen)
        self._registered = True

    def snapshot(self) -> dict:
        """``{"enabled", "dir", "hits", "misses"}`` (JSON-able)."""
        return {"enabled": self.enabled, "dir": self.dir, "hits": self.hits, "misses": self.misses}


COMPILE_CACHE = CompileCacheStats()


def enable_compile_cache(enabled: bool = True) -> dict:
    """Turns on JAX's persistent compilation cache for this process (the CLIs call it first).

    The folder is :func:`compile_cache_dir`; every program is cached, however small or quick to
    compile (``jax_persistent_cache_min_compile_time_secs`` and
    ``jax_persistent_cache_min_entry_size_bytes`` 0), so a second run of the same shapes reads
    its programs back instead of compiling them. A cache folder already configured in this
    process (``jax.config.jax_compilation_cache_dir``) is kept. ``enabled=False`` turns JAX's
    persistent cache off (``jax_enable_compilation_cache``), whatever folder is configured.
    Returns :data:`COMPILE_CACHE`'s snapshot (hits and misses are counted from here on).
    """
    import jax

    COMPILE_CACHE.register()
    if not enabled:
        jax.config.update("jax_enable_compilation_cache", False)
        COMPILE_CACHE.enabled, COMPILE_CACHE.dir = False, None
        return COMPILE_CACHE.snapshot()
    configured = jax.config.jax_compilation_cache_dir
    path = pathlib.Path(configured) if configured else compile_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        COMPILE_CACHE.enabled, COMPILE_CACHE.dir = False, None  # an unwritable cache: compile as before
        return COMPILE_CACHE.snapshot()
    if not configured:
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    COMPILE_CACHE.enabled, COMPILE_CACHE.dir = True, str(path)
    return COMPILE_CACHE.snapshot()


def one_line(err: BaseException) -> str:
    """The first line of an exception's message (its type's name if it has none)."""
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def escaped_message(err: BaseException) -> str:
    """An exception's whole message on one line, every control character escaped (newlines too,
    so a path holding one is shown whole): nothing from the data can forge a line or send an
    escape sequence to the terminal. Its type's name if it has no message."""
    from xsv_jax.io.safe_files import printable

    return printable(str(err).strip()) or type(err).__name__
