"""Host memory the process no longer uses, handed back to the operating system.

XLA:CPU's compiler and the checkpoint loader allocate and free many small objects (HLO, LLVM
IR, pickle buffers). glibc keeps freed small blocks in its heap for reuse, so the process's
resident memory stays at its high-water mark after a compile or a load although nothing uses
that memory. :func:`release_host_memory` asks glibc to return it (``malloc_trim(0)``); it
frees nothing that is in use.

:func:`xsv_jax.load_pretrained` calls it after loading, ``xsv-stream`` after its first
(compiling) step. Call it after your own first ``stream_step`` / ``stream_scan`` in a long
running process (``docs/benchmark.md`` has what it returns on the released model). With the step
compiled ahead of time (:func:`xsv_jax.compile_step`), ``release_host_memory(clear_jax_caches=
True)`` also drops what JAX keeps of the trace and the compile besides the program.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from typing import Optional

__all__ = ["release_host_memory", "resident_bytes"]


@functools.lru_cache(maxsize=1)
def _libc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none (macOS, musl, Windows)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def resident_bytes() -> Optional[int]:
    """The process's resident memory now (Linux ``VmRSS``), or None elsewhere."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def release_host_memory(clear_jax_caches: bool = False) -> int:
    """Returns freed heap memory to the OS; the bytes of resident memory that went back
    (0 where that cannot be measured or the C library has no ``malloc_trim``).

    ``clear_jax_caches`` first drops JAX's trace, lowering and compile caches
    (:func:`jax.clear_caches`): every ``jax.jit`` function, ``stream_step`` included, compiles
    again on its next call, but a :class:`xsv_jax.stream.CompiledStep` keeps its program
    (``xsv-stream`` does it after its first frame).
    """
    if clear_jax_caches:
        import gc

        import jax

        jax.clear_caches()
        gc.collect()
    trim = _libc_trim()
    if trim is None:
        return 0
    before = resident_bytes()
    trim(0)
    after = resident_bytes()
    return max(before - after, 0) if before is not None and after is not None else 0
