"""Streaming inference: a video through the model a chunk of frames at a time.

``core``: the stream's state, its one chunk step and the compiled programs of every entry point
(its names are re-exported here: ``xsv_jax.stream.stream_scan`` is ``xsv_jax.stream.core.stream_scan``).
``hostmem``: host memory handed
back to the system between long runs.
"""

from xsv_jax.stream.core import (
    PER_FRAME_KEYS,
    SCAN_CHUNK,
    CachePass,
    CompiledChunk,
    CompiledScan,
    CompiledStep,
    StreamState,
    cache_bytes_in_use,
    cache_nbytes,
    check_chunk,
    chunk_frames,
    chunk_step,
    clear_programs,
    compile_chunk,
    compile_scan,
    compile_step,
    compiled_programs,
    format_bytes,
    init_state,
    memory_summary,
    scan_frames,
    stream_chunk,
    stream_scan,
    stream_step,
)

__all__ = [
    "CachePass",
    "CompiledChunk",
    "CompiledScan",
    "CompiledStep",
    "PER_FRAME_KEYS",
    "SCAN_CHUNK",
    "StreamState",
    "cache_bytes_in_use",
    "cache_nbytes",
    "check_chunk",
    "chunk_frames",
    "chunk_step",
    "clear_programs",
    "compile_chunk",
    "compile_scan",
    "compile_step",
    "compiled_programs",
    "format_bytes",
    "init_state",
    "memory_summary",
    "scan_frames",
    "stream_chunk",
    "stream_scan",
    "stream_step",
]
