"""Training, gradients through the stream: the cache semantics (pruning selection under
stop_gradient, packed INT4 storage as a constant, opt-in straight-through quantization).

Split from tests/test_train.py (its tiny model and training batch, from ``make_setup``) so
that the two modules can run on different test workers; the two stream gradient programs are
compiled once here and shared between tests.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import xsv_jax
from test_train import HW, make_setup, paths
from xsv_jax.kvcache import cache as kvcache
from xsv_jax.kvcache import quant


@pytest.fixture(scope="module")
def setup():
    return make_setup()


# ------------------------------------------------------------------------- gradients: stream
def _stream_value_and_grad(config, cache):
    """d/d(params, video) of the mean outputs of frames 1.. of a stream_scan (frame 0 excluded)."""

    def loss(params, video):
        out = xsv_jax.stream_scan(params, video, config=config, cache=cache)
        dense = {k: v for k, v in out.items() if k != "cache_len"}
        return sum(jnp.mean(v[1:]) for v in dense.values()), dense

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))


@pytest.fixture(scope="module")
def stream_setup(setup):
    config, teacher, _, batch = setup
    n = config.tokens_per_frame(HW)
    # 2-frame budget: the 3rd frame prunes (top-k), and both caches store INT4 KCVT
    cache = xsv_jax.CacheConfig(max_tokens=2 * n)
    assert cache.quantizes(config.aggregator.head_dim) and cache.quantizes(config.camera_head.head_dim)
    return config, teacher, batch["images"][0], cache


@pytest.fixture(scope="module")
def packed_stream(stream_setup):
    """``(loss, outputs), (d params, d video)`` through the packed INT4 cache."""
    config, params, video, cache = stream_setup
    return _stream_value_and_grad(config, cache)(params, video)


def test_stream_gradient_straight_through_reaches_earlier_frames(stream_setup, packed_stream):
    config, params, video, cache = stream_setup
    (loss, out), (g_params, g_video) = _stream_value_and_grad(config, cache.replace(straight_through=True))(
        params, video
    )
    chex.assert_tree_all_finite((loss, g_params, g_video))
    grads = paths(g_params)
    for name in (
        "aggregator/global_blocks_0/attn/qkv/kernel",
        "aggregator/frame_blocks_0/attn/qkv/kernel",
        "camera_head/trunk_0/attn/qkv/kernel",
        "depth_head/scratch/output_conv2_2/kernel",
        "point_head/norm/scale",
    ):
        assert np.any(np.asarray(grads[name])), name
    # frame 0 reaches frames 1, 2 only through its quantized cached K/V: the straight-through
    # storage gives it a gradient (the packed cache gives exactly none, next test)
    assert np.abs(np.asarray(g_video[0])).sum() > 0
    # ... while every forward value stays bit-identical to the packed INT4 cache (its outputs
    # from the packed gradient program: the same forward)
    (_, packed), _ = packed_stream
    assert set(packed) == set(out)
    for k, v in out.items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(packed[k]), err_msg=k)


def test_stream_gradient_packed_quantized_cache_is_constant(packed_stream):
    (loss, _), (g_params, g_video) = packed_stream
    chex.assert_tree_all_finite((loss, g_params, g_video))
    np.testing.assert_array_equal(np.asarray(g_video[0]), 0.0)
    assert np.abs(np.asarray(g_video[1:])).sum() > 0
    assert np.any(np.asarray(paths(g_params)["aggregator/global_blocks_0/attn/qkv/kernel"]))


# -------------------------------------------------------------- cache gradient semantics (unit)
N_NEW, D = 6, 64  # tokens per call, head_dim (64: the quantized width)


def _layer(cache, length, ids):
    """One layer's cache of the production layout (``cache.init_kv_cache``) at ``length``."""
    (layer,) = kvcache.init_kv_cache(cache, layers=1, batch=1, heads=1, head_dim=D, tokens_per_call=N_NEW)
    return layer.replace(length=length, ids=ids)


def _compress_inputs(cache, key=0):
    cap = cache.capacity(N_NEW)  # max_tokens 15 -> store 15, work 21
    length = jnp.asarray(cap.store, jnp.int32)  # a full past: T = 21 > store, prunes
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(key), 3)
    q = jax.random.normal(k1, (1, 1, N_NEW, D))
    k_work = jax.random.normal(k2, (1, 1, cap.work, D))
    v_work = jax.random.normal(k3, (1, 1, cap.work, D))
    ids = jnp.arange(cap.store, dtype=jnp.int32)[None]
    new_ids = cap.store + jnp.arange(N_NEW, dtype=jnp.int32)[None]
    return cap, length, q, k_work, v_work, ids, new_ids


def _next_past(cache, cap, length, q, k_work, v_work, ids, new_ids):
    """compress, then the next step's materialised past K (its first ``store`` work slots)."""
    upd = _layer(cache, length, ids).compress(q, k_work, v_work, new_ids)
    k_next, _, _ = upd.extend(jnp.zeros_like(q), jnp.zeros_like(q))
    return k_next[:, :, : cap.store], upd.ids


@pytest.mark.parametrize("quantized", [False, True], ids=["float", "straight_through"])
def test_prune_selection_is_stop_gradient_and_gather_passes_gradient(quantized):
    cache = xsv_jax.CacheConfig(
        max_tokens=15, quant="KCVT" if quantized else None, straight_through=quantized, record_ids=True
    )
    cap, length, q, k_work, v_work, ids, new_ids = _compress_inputs(cache)

    def next_past(q, k_work):
        return _next_past(cache, cap, length, q, k_work, v_work, ids, new_ids)

    _, kept = jax.jit(next_past)(q, k_work)  # (jitted: op by op, each primitive compiles apart)
    kept = np.asarray(kept[0])  # 15 of the 21 work slots
    assert len(set(kept.tolist())) == cap.store and set(range(N_NEW)) <= set(kept.tolist())
    cot = jax.random.normal(jax.random.PRNGKey(5), (1, 1, cap.store, D))

    def f(q, k_work):
        return jnp.sum(cot * next_past(q, k_work)[0])

    g_q, g_k = jax.jit(jax.grad(f, argnums=(0, 1)))(q, k_work)
    np.testing.assert_array_equal(np.asarray(g_q), 0.0)  # the selection: no gradient
    expected = np.zeros(k_work.shape, np.float32)
    expected[0, 0, kept] = np.asarray(cot[0, 0])  # identity on kept slots, 0 on dropped
    np.testing.assert_array_equal(np.asarray(g_k), expected)


def test_packed_quantized_cache_passes_no_gradient_straight_through_is_bit_equal():
    packed = xsv_jax.CacheConfig(max_tokens=15, record_ids=True)  # KCVT INT4, packed codes
    ste = packed.replace(straight_through=True)
    cap, length, q, k_work, v_work, ids, new_ids = _compress_inputs(packed, key=1)
    upd = _layer(packed, length, ids).compress(q, k_work, v_work, new_ids)
    assert isinstance(upd.k, quant.PerChannelQuant) and isinstance(upd.v, quant.PerTokenQuant)

    def f(cache, k_work):
        return _next_past(cache, cap, length, q, k_work, v_work, ids, new_ids)[0]

    # values: the float straight-through storage equals the dequantized packed codes bit for bit
    np.testing.assert_array_equal(np.asarray(f(ste, k_work)), np.asarray(f(packed, k_work)))
    v_ste = _layer(ste, length, ids).compress(q, k_work, v_work, new_ids).v
    np.testing.assert_array_equal(np.asarray(v_ste), np.asarray(quant.dequantize(upd.v)))
    # gradients: packed codes are a constant (exactly 0, also through the float scales)
    g = jax.grad(lambda k: jnp.sum(f(packed, k) ** 2))(k_work)
    np.testing.assert_array_equal(np.asarray(g), 0.0)
    assert np.abs(np.asarray(jax.grad(lambda k: jnp.sum(f(ste, k) ** 2))(k_work))).sum() > 0


def test_straight_through_state_is_float(setup):
    config = setup[0]
    cache = xsv_jax.CacheConfig(max_tokens=22, straight_through=True)
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    assert all(layer.k.dtype == jnp.float32 for layer in state.global_kv + state.camera_kv)
    packed = xsv_jax.init_state(config, cache.replace(straight_through=False), image_hw=HW)
    assert xsv_jax.cache_nbytes(state)["total"] > xsv_jax.cache_nbytes(packed)["total"]
