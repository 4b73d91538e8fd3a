"""Command-line programs (``xsv-stream``, ``xsv-bench``, ``xsv-eval``) and the helpers they share.

:func:`cache_config` builds a :class:`~xsv_jax.CacheConfig` from command-line style values;
:func:`add_distributed_args` and :func:`join_distributed` are the one way ``xsv-stream`` and
``xsv-eval`` join a ``jax.distributed`` job (``--distributed [--coordinator HOST:PORT
--num-processes N --process-id I]``, ``docs/distributed.md``);
the model helpers the programs use (``ModelConfig.tiny``, ``xsv_jax.random_params``,
``xsv_jax.cache_bytes_in_use``, ``xsv_jax.format_bytes``) are part of the library's API.
"""

from __future__ import annotations

from typing import Optional

__all__ = ["add_distributed_args", "cache_config", "join_distributed"]


def cache_config(policy: str = "xstream", max_tokens: int = 2048, pool_size: int = 16,
                 quant: Optional[str] = "auto", bits: int = 4, group_size: int = 64):
    """A :class:`~xsv_jax.CacheConfig`; ``quant`` may also be ``"none"`` (no quantization)."""
    from xsv_jax.cache import CacheConfig

    if isinstance(quant, str) and quant.lower() == "none":
        quant = None
    return CacheConfig(policy=policy, max_tokens=max_tokens, pool_size=pool_size, quant=quant,
                       bits=bits, group_size=group_size, scale_dtype="float32")


def add_distributed_args(parser, what: str) -> None:
    """Adds ``--distributed``, ``--coordinator``, ``--num-processes`` and ``--process-id`` to
    ``parser``; ``what`` says what each process takes its share of (for the help text)."""
    d = parser.add_argument_group("several processes (jax.distributed; docs/distributed.md)")
    d.add_argument("--distributed", action="store_true",
                   help=f"join a jax.distributed job and run this process's share of the {what}")
    d.add_argument("--coordinator", metavar="HOST:PORT",
                   help="address of process 0 (default: from the cluster environment)")
    d.add_argument("--num-processes", type=int, metavar="N",
                   help="processes in the job (default: from the environment)")
    d.add_argument("--process-id", type=int, metavar="I", help="this process's index, 0 .. N-1 "
                   "(default: from the environment)")


def check_distributed_args(args) -> None:
    """Raises ``ValueError`` (a one-line message naming the flag) for inconsistent
    ``--distributed`` flags; checks only, joins nothing."""
    given = [f"--{name.replace('_', '-')}" for name in ("coordinator", "num_processes", "process_id")
             if getattr(args, name) is not None]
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
    with it, joins the job (:func:`xsv_jax.distributed.initialize`, before any other JAX call)
    first.

    Raises ``ValueError`` with a one-line message for bad flags or a job that cannot be joined.
    """
    check_distributed_args(args)
    if not args.distributed:
        return 0, 1
    import jax

    from xsv_jax.distributed import initialize

    try:
        initialize(args.coordinator, args.num_processes, args.process_id)
    except Exception as err:  # noqa: BLE001 - no coordinator, a bad environment: one line for the user
        text = str(err).strip().splitlines()
        raise ValueError(f"cannot join the jax.distributed job: {text[0] if text else type(err).__name__}") from err
    return jax.process_index(), jax.process_count()
