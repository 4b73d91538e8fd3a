"""Cache policies as registered objects: ``sink_window`` (the worked example of adding one) and
the registry that ``CacheConfig`` and the command lines read."""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import xsv_jax
from xsv_jax.kvcache import policies
from xsv_jax.model.config import ModelConfig

HW = (28, 42)  # a 2x3 patch grid: N = 11 tokens per frame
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
        else:  # the sink (frame 0) + the last store - n tokens seen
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
    assert xsv_jax.CacheConfig(policy="sink_window").quant is None  # "auto": the policy's default
    assert xsv_jax.CacheConfig().quant == "KCVT"
    with pytest.raises(ValueError, match="unknown cache policy 'nope'; expected one of"):
        xsv_jax.CacheConfig(policy="nope")


def test_a_registered_policy_is_usable_by_name(model):
    """An extension is one class: register it and ``CacheConfig(policy=name)`` streams with it."""
    config, params, video = model

    @dataclasses.dataclass(frozen=True)
    class FirstFrames(policies.CachePolicy):  # keeps the oldest tokens only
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


@pytest.mark.parametrize("quant", [None, "KCVT"])
def test_a_policy_ranks_by_the_keys_it_is_handed(monkeypatch, quant):
    """A selecting policy that declares ``"keys"`` ranks by the work buffer's keys as stored
    (``SelectionStep.keys()``, dequantized when quantized): one class keeping the first call and
    the largest head-mean key norms keeps what NumPy says, on float storage (whose steps never
    build the work buffer otherwise) and on a packed cache."""
    from xsv_jax.kvcache import cache as kvcache
    from xsv_jax.kvcache import quant as quant_mod

    @dataclasses.dataclass(frozen=True)
    class KeyNorm(policies.CachePolicy):
        name: ClassVar[str] = "test_key_norm"
        signals: ClassVar[tuple] = ("keys",)

        def capacity(self, n, max_tokens, max_calls):
            return policies.Capacity(max(max_tokens, n), max(max_tokens, n) + n)

        def select(self, step):
            k = step.keys()
            j = jnp.arange(k.shape[2])
            norm = jnp.where(
                j < step.n, jnp.inf, jnp.where(j < step.total, jnp.linalg.norm(k, axis=-1).mean(1), -jnp.inf)
            )
            return jnp.sort(jax.lax.top_k(norm, step.store)[1], axis=-1).astype(jnp.int32)

    monkeypatch.setitem(policies.POLICIES, "test_key_norm", KeyNorm)
    n, h, d, store = 5, 2, 64, 12
    cfg = xsv_jax.CacheConfig(policy="test_key_norm", max_tokens=store, quant=quant, record_ids=True)
    (layer,) = kvcache.init_kv_cache(cfg, layers=1, batch=1, heads=h, head_dim=d, tokens_per_call=n)
    rng = np.random.default_rng(0)
    kept_k = np.zeros((h, 0, d), np.float32)
    kept_ids = np.zeros(0, np.int64)
    step = jax.jit(lambda layer, q, k, v, ids: layer.attend(q, k, v, ids))
    for f in range(6):
        q, k, v = (rng.standard_normal((1, h, n, d)).astype(np.float32) for _ in range(3))
        ids = np.arange(f * n, (f + 1) * n, dtype=np.int32)[None]
        _, layer = step(layer, q, k, v, ids)
        full_k = np.concatenate([kept_k, k[0]], 1)
        if quant is not None:  # what the cache ranks: the stored codes
            full_k = np.asarray(
                quant_mod.dequantize(
                    cfg.quantizer(d).quantize(
                        jnp.asarray(np.pad(full_k, ((0, 0), (0, store + n - full_k.shape[1]), (0, 0))))[None],
                        full_k.shape[1],
                        "k",
                    )
                )
            )[0, :, : full_k.shape[1]]
        full_ids = np.concatenate([kept_ids, ids[0]])
        norms = np.linalg.norm(full_k.astype(np.float64), axis=-1).mean(0)
        order = [i for i in np.argsort(-norms, kind="stable") if i >= n]
        keep = list(range(len(norms)))
        if len(norms) > store:
            keep = sorted(list(range(n)) + order[: store - n])
        kept_k, kept_ids = full_k[:, keep], full_ids[keep]
        length = int(layer.length)
        np.testing.assert_array_equal(np.asarray(layer.ids)[0, :length], kept_ids, err_msg=str(f))
