"""Handing freed heap memory back to the OS (``xsv_jax.stream.hostmem``)."""

import sys

import numpy as np
import pytest

from conftest import count_calls, load_json, tiny_path
from xsv_jax.stream import hostmem

glibc = pytest.mark.skipif(
    not sys.platform.startswith("linux") or hostmem._libc_trim() is None, reason="malloc_trim is glibc's (Linux)"
)


@glibc
def test_release_returns_freed_heap_blocks():
    # 96 KiB blocks come from the C heap (below glibc's mmap threshold); the last one stays
    # allocated at the heap's top, so freeing the others does not shrink the heap by itself
    blocks = [np.ones(96 * 1024 // 8) for _ in range(1500)]
    keep = blocks.pop()
    freed = sum(b.nbytes for b in blocks)
    del blocks
    before = hostmem.resident_bytes()
    released = hostmem.release_host_memory()
    after = hostmem.resident_bytes()
    assert released >= freed // 2, (released, freed)
    assert before - after >= freed // 2
    assert keep[0] == 1.0  # what is in use stays


def test_release_is_a_no_op_without_malloc_trim(monkeypatch):
    monkeypatch.setattr(hostmem, "_libc_trim", lambda: None)
    assert hostmem.release_host_memory() == 0


def test_load_pretrained_releases_the_readers_memory(monkeypatch):
    import xsv_jax
    from xsv_jax import ModelConfig

    calls = count_calls(monkeypatch, hostmem, "release_host_memory")
    config = ModelConfig.from_reference(load_json("config.json"))
    xsv_jax.load_pretrained(tiny_path("weights.pth"), config, skip=("track_head",))
    assert calls["n"] == 1
