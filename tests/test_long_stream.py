"""A 500-frame stream of the tiny model through the main job's writer: constant state, finite
outputs, and a store holding every frame."""

import jax
import numpy as np
import pytest

import xsv_jax
from xsv_jax.cli import cache_config
from xsv_jax.cli import stream as cli
from xsv_jax.io import open_source
from xsv_jax.io.store import iter_chunks, read_manifest

pytestmark = pytest.mark.slow  # the slow tier: the 500-frame stream (make test-all)

FRAMES = 500


def _layout(state):
    return [(x.shape, x.dtype) for x in jax.tree.leaves(state)]


def test_500_frames(tmp_path, monkeypatch):
    config = xsv_jax.ModelConfig.tiny().replace(track_head=None)
    params = xsv_jax.random_params(config, 0)
    cache = cache_config("xstream", max_tokens=64)
    layouts, real = [], xsv_jax.compile_step

    def compile_recording(*args, **kw):  # the main job compiles its step ahead of time
        compiled = real(*args, **kw)

        def step(params, state, frame):
            state, out = compiled(params, state, frame)
            layouts.append(_layout(state))
            return state, out

        return step

    monkeypatch.setattr(xsv_jax, "compile_step", compile_recording)
    source = open_source(None, 42, max_frames=FRAMES)  # 42 x 42 frames of the endless built-in scene
    res = cli.stream_to_store(params, config, cache, source, tmp_path, chunk_frames=32, progress=False)
    assert res["frames"] == FRAMES and not res["interrupted"]
    assert len(layouts) == FRAMES and all(lay == layouts[0] for lay in layouts)
    assert _layout(res["state"]) == layouts[0]
    manifest = read_manifest(tmp_path / "frames")
    assert manifest["complete"] and manifest["frames"] == FRAMES
    index, cache_len = [], []
    for chunk in iter_chunks(tmp_path / "frames"):
        index.append(chunk["frame_index"])
        cache_len.append(chunk["cache_len"])
        for key in cli.OUTPUT_KEYS + ("extrinsic", "intrinsic"):
            if key != "intrinsic":  # random weights can predict an infinite focal length
                assert np.isfinite(chunk[key]).all(), key
        assert chunk["frame_valid"].all()
    np.testing.assert_array_equal(np.concatenate(index), np.arange(FRAMES))
    cache_len = np.concatenate(cache_len)
    full = int(np.argmax(cache_len == cache_len.max()))
    assert full < 10 and (cache_len[full:] == 64).all()  # 14 tokens a frame fill the 64-token budget
    assert len(open(tmp_path / "trajectory.txt").read().splitlines()) == FRAMES + 1
