"""Several processes (hosts) through ``jax.distributed``: each streams its share of the inputs.

Streams are independent, so the simplest multi-host layout is the exact one: every process
takes a contiguous block of the sequences (or of a batch of streams), runs them on its own
devices (optionally on a local mesh, :func:`xsv_jax.make_mesh` over ``jax.local_devices()``),
and the results are gathered afterwards. Launch and environment: ``docs/distributed.md``.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import jax


def initialize(
    coordinator_address: Optional[str] = None,
    num_processes: Optional[int] = None,
    process_id: Optional[int] = None,
    **kwargs,
) -> None:
    """``jax.distributed.initialize`` (arguments left None are read from the cluster
    environment: SLURM, Open MPI, TPU pods); call it first, before any other JAX call.

    A single process (``num_processes=1``) needs no coordinator and initializes nothing.
    """
    if num_processes == 1:
        return
    jax.distributed.initialize(
        coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id, **kwargs
    )


def share(n: int, index: Optional[int] = None, count: Optional[int] = None) -> slice:
    """The contiguous block of ``range(n)`` that process ``index`` of ``count`` handles
    (default: this process); the first ``n % count`` processes take one more."""
    index = jax.process_index() if index is None else index
    count = jax.process_count() if count is None else count
    base, extra = divmod(n, count)
    start = index * base + min(index, extra)
    return slice(start, start + base + (index < extra))


def my_items(items: Sequence) -> list:
    """This process's block of ``items`` (all of them in a single process)."""
    return list(items)[share(len(items))]


def gather(tree: Any) -> Any:
    """Every process's arrays concatenated along axis 0, in process order (on every process).

    The shares must have equal shapes (``n`` divisible by the process count); a single
    process gets its own arrays back as numpy.
    """
    from jax.experimental import multihost_utils

    if jax.process_count() == 1:
        return jax.tree.map(lambda x: jax.device_get(x), tree)
    return multihost_utils.process_allgather(tree, tiled=True)


def barrier(name: str) -> None:
    """Waits until every process reaches the barrier ``name`` (nothing in a single process)."""
    from jax.experimental import multihost_utils

    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


__all__ = ["barrier", "gather", "initialize", "my_items", "share"]
