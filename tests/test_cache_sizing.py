"""Caches sized by what they hold ("Capacities" in ``xsv_jax.kvcache.cache``).

A stream of known length (``init_state(max_frames=)``; ``stream_scan`` always) sizes each cache
of a policy that keeps everything until its budget is full (``xstream``, ``sliding_window``,
``sink_window``) that it would never fill by what it will hold (the camera trunk's
``iterations * max_frames`` slots instead of the token budget): the same outputs as the
budget-sized stream within 1e-5 relative (fp32: the in-place and the two-part attention sum in
another order; a quantized cache quantizes the same valid slots), a frame past ``max_frames``
gives NaN outputs, and the policies that evict by budgets of their own keep their capacity.
"""

import jax
import numpy as np
import pytest

import xsv_jax
from conftest import rel_err
from xsv_jax.kvcache.cache import CacheConfig

HW = (28, 42)  # a 2x3 patch grid: N = 11 tokens a frame
FLOAT_KEYS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def _sizes(state) -> tuple[int, int]:
    return state.global_kv[0].store, state.camera_kv[0].store


@pytest.fixture(scope="module")
def model():
    config = xsv_jax.ModelConfig.tiny(width=64, depth=2)
    params = xsv_jax.random_params(config, seed=0)
    video = jax.random.uniform(jax.random.PRNGKey(3), (4, *HW, 3))
    return config, params, video


@pytest.mark.parametrize(
    "cache",
    [CacheConfig(policy="xstream", max_tokens=64, quant=None), CacheConfig(policy="sink_window", max_tokens=48)],
    ids=["xstream_float", "sink_window_int4"],
)
def test_a_known_length_sizes_the_caches_by_what_they_hold(model, cache):
    config, params, video = model
    n, iters, frames = config.tokens_per_frame(HW), config.camera_head.num_iterations, 3
    budget = xsv_jax.init_state(config, cache, image_hw=HW)
    sized = xsv_jax.init_state(config, cache, image_hw=HW, max_frames=frames)
    assert _sizes(budget) == (cache.capacity(n).store, cache.capacity(1).store)
    assert _sizes(sized) == (frames * n, frames * iters)  # 33 <= 48, 64 tokens; 12 camera slots
    assert xsv_jax.cache_nbytes(sized)["total"] < xsv_jax.cache_nbytes(budget)["total"]
    outs = {}
    for name, state in (("budget", budget), ("sized", sized)):
        rows = []
        for t in range(frames):
            state, out = xsv_jax.stream_step(params, state, video[t], config=config, cache=cache)
            rows.append(jax.tree.map(np.asarray, out))
        outs[name] = rows
    for t in range(frames):
        assert int(outs["sized"][t]["cache_len"]) == int(outs["budget"][t]["cache_len"]) == (t + 1) * n
        for k in FLOAT_KEYS:
            err = rel_err(outs["sized"][t][k], outs["budget"][t][k])
            assert err <= 1e-5, f"frame {t}: {k} differs by {err:.2e} relative (bound 1e-5)"
    state, out = xsv_jax.stream_step(params, state, video[frames], config=config, cache=cache)
    assert all(bool(np.isnan(np.asarray(out[k])).all()) for k in FLOAT_KEYS), "a frame past max_frames"


def test_stream_scan_sizes_by_its_video_and_eviction_policies_keep_their_budgets(model):
    config, params, video = model
    n, iters = config.tokens_per_frame(HW), config.camera_head.num_iterations
    cache = CacheConfig(policy="xstream", max_tokens=64, quant=None)
    scan = jax.eval_shape(
        lambda v: xsv_jax.stream_scan(params, v, config=config, cache=cache, return_state=True), video
    )
    assert _sizes(scan[1]) == (4 * n, 4 * iters)  # one chunk of 4 frames
    small = cache.replace(max_tokens=2 * n)  # a budget the video fills: the global caches keep it
    scan = jax.eval_shape(
        lambda v: xsv_jax.stream_scan(params, v, config=config, cache=small, return_state=True), video
    )
    assert _sizes(scan[1]) == (2 * n, 4 * iters)
    for policy in ("infinite", "ovggt"):
        evicting = CacheConfig(policy=policy, max_tokens=64)
        budget = jax.eval_shape(lambda c=evicting: xsv_jax.init_state(config, c, image_hw=HW))
        known = jax.eval_shape(lambda c=evicting: xsv_jax.init_state(config, c, image_hw=HW, max_frames=2))
        assert _sizes(known) == _sizes(budget), policy


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "3"])
def test_max_frames_must_be_a_positive_int(model, bad):
    config, _, _ = model
    with pytest.raises(ValueError, match="max_frames must be None or an int >= 1"):
        xsv_jax.init_state(config, CacheConfig(), image_hw=HW, max_frames=bad)


def test_max_frames_may_be_a_numpy_int(model):
    config, _, _ = model
    state = jax.eval_shape(lambda: xsv_jax.init_state(config, CacheConfig(), image_hw=HW, max_frames=np.int64(3)))
    assert state.camera_kv[0].store == 3 * config.camera_head.num_iterations
