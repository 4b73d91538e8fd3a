"""Attention over a cache's valid prefix (``layers.prefix_attention``): what the cached blocks run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import count_calls
from xsv_jax import layers

B, H, N, D, L = 1, 2, 5, 16, 200


def _inputs(seed=0):
    kq, kk, kv = jax.random.split(jax.random.PRNGKey(seed), 3)
    q = jax.random.normal(kq, (B, H, N, D))
    k = jax.random.normal(kk, (B, H, L, D))
    v = jax.random.normal(kv, (B, H, L, D))
    return q, k, v


def _reference(q, k, v, valid_len):
    return layers.dot_product_attention(q, k[:, :, :valid_len], v[:, :, :valid_len])


@pytest.mark.parametrize("block", [32, 48, 256])       # several blocks (the last one overlapping), one block
@pytest.mark.parametrize("valid_len", [1, 31, 32, 33, 150, 200])
def test_prefix_attention_equals_attention_over_the_valid_keys(block, valid_len):
    q, k, v = _inputs()
    # garbage past the valid length, NaN included, must not reach the output
    k = k.at[:, :, valid_len:].set(jnp.nan)
    v = v.at[:, :, valid_len:].set(jnp.nan)
    out = jax.jit(layers.prefix_attention, static_argnames="block")(q, k, v, jnp.int32(valid_len), block=block)
    ref = _reference(q, k, v, valid_len)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=2e-6, atol=2e-6)


def test_prefix_attention_compiles_once_for_every_valid_length(monkeypatch):
    q, k, v = _inputs(1)
    traces = count_calls(monkeypatch, layers, "dot_product_attention")     # not used on the block path
    f = jax.jit(lambda q, k, v, t: layers.prefix_attention(q, k, v, t, block=32))
    outs = [f(q, k, v, jnp.int32(t)) for t in (10, 64, 200)]
    assert f._cache_size() == 1 and traces["n"] == 0
    np.testing.assert_allclose(np.asarray(outs[0]), np.asarray(_reference(q, k, v, 10)), rtol=2e-6, atol=2e-6)
