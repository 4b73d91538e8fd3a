"""Attention over a cache's valid prefix (``attention.prefix_attention``): what the cached blocks run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import count_calls, jaxpr_eqns
from xsv_jax.kvcache import attention

B, H, N, D, L = 1, 2, 5, 16, 200


def _inputs(seed=0):
    kq, kk, kv = jax.random.split(jax.random.PRNGKey(seed), 3)
    q = jax.random.normal(kq, (B, H, N, D))
    k = jax.random.normal(kk, (B, H, L, D))
    v = jax.random.normal(kv, (B, H, L, D))
    return q, k, v


def _reference(q, k, v, valid_len):
    return attention.dot_product_attention(q, k[:, :, :valid_len], v[:, :, :valid_len])


@pytest.mark.parametrize("block", [32, 48, 256])  # spans and blocks (the last one overlapping), one block
@pytest.mark.parametrize("valid_len", [1, 31, 32, 33, 128, 150, 160, 200])  # 128, 160: no keys after whole blocks
def test_prefix_attention_equals_attention_over_the_valid_keys(block, valid_len):
    q, k, v = _inputs()
    # garbage past the valid length, NaN included, must not reach the output
    k = k.at[:, :, valid_len:].set(jnp.nan)
    v = v.at[:, :, valid_len:].set(jnp.nan)
    out = jax.jit(attention.prefix_attention, static_argnames="block")(q, k, v, jnp.int32(valid_len), block=block)
    ref = _reference(q, k, v, valid_len)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=2e-6, atol=2e-6)


def _key_lengths_of_products(jaxpr) -> set:
    """Key lengths of the score products ``q kᵀ`` (dot_general over ``[B, h, N, D] x [B, h, L, D]``)
    anywhere in ``jaxpr``, loop bodies included."""
    return {
        eqn.invars[1].aval.shape[2]
        for eqn in jaxpr_eqns(jaxpr)
        if eqn.primitive.name == "dot_general" and eqn.invars[1].aval.shape[-1] == D
    }


def test_prefix_attention_takes_a_long_prefix_a_span_at_a_time():
    """Whole spans of ``span_blocks * block`` valid keys go in one product each (fewer, larger
    products than block by block); the rest block by block."""
    q, k, v = _inputs(3)

    def f(span_blocks):
        return jax.make_jaxpr(
            lambda q, k, v, t: attention.prefix_attention(q, k, v, t, block=32, span_blocks=span_blocks)
        )(q, k, v, jnp.int32(150)).jaxpr

    assert _key_lengths_of_products(f(4)) == {32, 128}
    assert _key_lengths_of_products(f(1)) == {32}
    out = jax.jit(lambda q, k, v, t: attention.prefix_attention(q, k, v, t, block=32, span_blocks=4))(
        q, k, v, jnp.int32(150)
    )
    np.testing.assert_allclose(np.asarray(out), np.asarray(_reference(q, k, v, 150)), rtol=2e-6, atol=2e-6)


def test_prefix_attention_compiles_once_for_every_valid_length(monkeypatch):
    q, k, v = _inputs(1)
    traces = count_calls(monkeypatch, attention, "dot_product_attention")  # not used on the block path
    f = jax.jit(lambda q, k, v, t: attention.prefix_attention(q, k, v, t, block=32))
    outs = [f(q, k, v, jnp.int32(t)) for t in (10, 64, 200)]
    assert f._cache_size() == 1 and traces["n"] == 0
    np.testing.assert_allclose(np.asarray(outs[0]), np.asarray(_reference(q, k, v, 10)), rtol=2e-6, atol=2e-6)


@pytest.mark.parametrize("block", [32, 256])  # the block loop, one masked pass
@pytest.mark.parametrize("valid_len", [0, 1, 33, 200])
def test_prefix_attention_with_current_keys_equals_attention_over_both(block, valid_len):
    q, k, v = _inputs(2)
    k_cur, v_cur = k[:, :, :N] + 1.0, v[:, :, :N] - 1.0
    k = k.at[:, :, valid_len:].set(jnp.nan)
    v = v.at[:, :, valid_len:].set(jnp.nan)
    f = jax.jit(attention.prefix_attention, static_argnames="block")
    out = f(q, k, v, jnp.int32(valid_len), block=block, current=(k_cur, v_cur))
    ref = attention.dot_product_attention(
        q, jnp.concatenate([k[:, :, :valid_len], k_cur], 2), jnp.concatenate([v[:, :, :valid_len], v_cur], 2)
    )
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=2e-6, atol=2e-6)


def _layer_cache(policy, store_tokens, n, fill, seed):
    """A float bounded LayerCache after ``fill`` random calls of ``n`` tokens (and its spec)."""
    from xsv_jax.kvcache.cache import CacheConfig, init_kv_cache

    cfg = CacheConfig(policy=policy, max_tokens=store_tokens, quant=None, record_ids=True, pool_size=2)
    layer = init_kv_cache(cfg, layers=1, batch=B, heads=H, head_dim=D, tokens_per_call=n)[0]
    key = jax.random.PRNGKey(seed)
    for call in range(fill):
        key, kq, kk, kv = jax.random.split(key, 4)
        q, k, v = (jax.random.normal(x, (B, H, n, D)) for x in (kq, kk, kv))
        ids = jnp.broadcast_to(call * n + jnp.arange(n, dtype=jnp.int32), (B, n))
        k_work, v_work, _ = layer.extend(k, v)
        layer = layer.compress(q, k_work, v_work, ids)
    return layer


@pytest.mark.parametrize("policy", ["xstream", "sliding_window", "sink_window"])
@pytest.mark.parametrize("fill", [0, 1, 3, 7])  # empty, filling, full, long past the budget
def test_attend_in_parts_equals_the_work_buffer_path(policy, fill):
    """Float bounded caches attend without materialising the work buffer: the same kept slots
    and stored bits as extend + prefix_attention + compress, the output to float rounding."""
    n = 6
    layer = _layer_cache(policy, 4 * n, n, fill, seed=fill)
    assert layer.attends_in_parts
    kq, kk, kv = jax.random.split(jax.random.PRNGKey(100 + fill), 3)
    q, k, v = (jax.random.normal(x, (B, H, n, D)) for x in (kq, kk, kv))
    ids = jnp.broadcast_to(fill * n + jnp.arange(n, dtype=jnp.int32), (B, n))
    out, parts = jax.jit(lambda c, q, k, v, i: c.attend(q, k, v, i))(layer, q, k, v, ids)
    k_work, v_work, total = layer.extend(k, v)
    ref_out = attention.prefix_attention(q, k_work, v_work, total)
    ref = layer.compress(q, k_work, v_work, ids)
    valid = int(ref.length)
    assert int(parts.length) == valid
    np.testing.assert_array_equal(np.asarray(parts.ids)[:, :valid], np.asarray(ref.ids)[:, :valid])
    np.testing.assert_array_equal(np.asarray(parts.k)[:, :, :valid], np.asarray(ref.k)[:, :, :valid])
    np.testing.assert_array_equal(np.asarray(parts.v)[:, :, :valid], np.asarray(ref.v)[:, :, :valid])
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref_out), rtol=2e-6, atol=2e-6)


def test_computed_after_returns_x_and_keeps_the_dependency_through_xla():
    """``computed_after(x, dep)`` is ``x`` for any ``dep`` (NaN and inf included), and XLA keeps
    ``dep`` as an input of the result's computation (it does not fold ``0 * y`` for floats), so
    the scheduler cannot run the work on ``x`` before ``dep`` exists."""
    x = jnp.asarray([[[[1.5, -2.0, jnp.nan, jnp.inf], [0.0, 3.0, -jnp.inf, 7.0]]]])  # [1, 1, 2, 4]
    dep = jnp.asarray([[[[jnp.nan, jnp.inf, -jnp.inf, 1.0]]]])  # [1, 1, 1, 4]
    for d in (dep, jnp.full_like(dep, jnp.inf), jnp.full_like(dep, -jnp.inf), jnp.ones_like(dep)):
        np.testing.assert_array_equal(np.asarray(jax.jit(attention.computed_after)(x, d)), np.asarray(x))
    hlo = jax.jit(attention.computed_after).lower(x, dep).compile().as_text()
    entry = hlo[hlo.index("ENTRY") :]
    dep_param = next(line.split("=")[0].strip().lstrip("%") for line in entry.splitlines() if "parameter(1)" in line)
    assert any(
        f"%{dep_param}" in line.split("=", 1)[1]
        for line in entry.splitlines()
        if "=" in line and "parameter(" not in line
    ), entry
