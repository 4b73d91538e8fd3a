"""Cache policies as registered objects: ``sink_window`` (the worked example of adding one) and
the registry that ``CacheConfig`` and the command lines read."""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import xsv_jax
from xsv_jax import policies
from xsv_jax.config import ModelConfig

HW = (28, 42)       # a 2x3 patch grid: N = 11 tokens per frame
FRAMES = 7


@pytest.fixture(scope="module")
def model():
    config = ModelConfig.tiny(width=64, depth=2)
    params = xsv_jax.random_params(config, seed=0)
    video = jax.random.uniform(jax.random.PRNGKey(1), (FRAMES, *HW, 3))
    return config, params, video


def _kept_ids(config, params, video, cache):
    """Per frame: the stored token ids of every global layer, ``[layers, length]``."""
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    kept = []
    for frame in video:
        state, _ = xsv_jax.stream_step(params, state, frame, config=config)
        n = int(state.global_kv[0].length)
        kept.append(np.stack([np.asarray(layer.ids)[0, :n] for layer in state.global_kv]))
    return kept


def test_sink_window_keeps_first_frame_and_most_recent_tokens(model):
    config, params, video = model
    n = config.tokens_per_frame(HW)
    cache = xsv_jax.CacheConfig(policy="sink_window", max_tokens=3 * n + 4, record_ids=True)
    store = cache.capacity(n).store
    for s, ids in enumerate(_kept_ids(config, params, video, cache)):
        seen = (s + 1) * n
        if seen <= store:
            expected = np.arange(seen)
        else:                          # the sink (frame 0) + the last store - n tokens seen
            expected = np.concatenate([np.arange(n), np.arange(seen - (store - n), seen)])
        for layer_ids in ids:
            np.testing.assert_array_equal(layer_ids, expected, err_msg=f"frame {s}")


def test_sink_window_differs_from_sliding_window_and_keeps_outputs_finite(model):
    config, params, video = model
    n = config.tokens_per_frame(HW)
    sink = xsv_jax.CacheConfig(policy="sink_window", max_tokens=2 * n + 3)
    window = sink.replace(policy="sliding_window")
    out_sink = xsv_jax.stream_scan(params, video, config=config, cache=sink)
    out_window = xsv_jax.stream_scan(params, video, config=config, cache=window)
    assert all(np.isfinite(np.asarray(v)).all() for v in out_sink.values())
    np.testing.assert_array_equal(out_sink["cache_len"], np.minimum(np.arange(1, FRAMES + 1) * n, 2 * n + 3))
    # the two policies keep different tokens once the budget is full, and that shows
    assert not np.allclose(out_sink["depth"][-1], out_window["depth"][-1])


def test_registry_builds_policies_and_lists_them():
    assert {"xstream", "sliding_window", "unbounded", "sink_window"} <= set(policies.policy_names())
    assert xsv_jax.CacheConfig(pool_size=8).selector == policies.XStream(pool_size=8)
    assert xsv_jax.CacheConfig(policy="sink_window").quant is None          # "auto": the policy's default
    assert xsv_jax.CacheConfig().quant == "KCVT"
    with pytest.raises(ValueError, match="unknown cache policy 'nope'; expected one of"):
        xsv_jax.CacheConfig(policy="nope")


def test_a_registered_policy_is_usable_by_name(model):
    """An extension is one class: register it and ``CacheConfig(policy=name)`` streams with it."""
    config, params, video = model

    @dataclasses.dataclass(frozen=True)
    class FirstFrames(policies.CachePolicy):      # keeps the oldest tokens only
        name: ClassVar[str] = "test_first_frames"

        def capacity(self, n, max_tokens, max_calls):
            return policies.Capacity(max(max_tokens, 2 * n), max(max_tokens, 2 * n) + n)

        def select(self, step):
            return jnp.broadcast_to(jnp.arange(step.store, dtype=jnp.int32), (step.batch, step.store))

    policies.register_policy(FirstFrames)
    try:
        n = config.tokens_per_frame(HW)
        cache = xsv_jax.CacheConfig(policy="test_first_frames", max_tokens=2 * n, record_ids=True)
        ids = _kept_ids(config, params, video[:4], cache)
        np.testing.assert_array_equal(ids[-1][0], np.arange(2 * n))
    finally:
        del policies.POLICIES["test_first_frames"]
