"""The storage-format protocol (xsv_jax.kvcache.formats): every registered format quantizes, gathers,
dequantizes, builds its empty form, counts its bytes and places its leaves as the protocol
says; the registry refuses a taken name; the modes, the cache and the sharding reach the
stored arrays through it."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jax.sharding import PartitionSpec as P

from xsv_jax.kvcache import formats, quant
from xsv_jax.kvcache.cache import CacheConfig, init_kv_cache
from xsv_jax.parallel import sharding

FORMATS = formats.format_names()
_SETTINGS = dict(
    derandomize=True,
    deadline=None,
    database=None,
    print_blob=True,
    max_examples=6,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@st.composite
def buffers(draw):
    """A small work buffer's shape and settings: every format accepts them (the group size
    divides the head dim, so per-token groups fit)."""
    cap = draw(st.sampled_from([5, 19, 40]))
    return dict(
        b=draw(st.sampled_from([1, 2])),
        h=draw(st.sampled_from([1, 2])),
        cap=cap,
        d=draw(st.sampled_from([32, 64])),
        group_size=draw(st.sampled_from([8, 16, 32])),
        bits=draw(st.sampled_from([2, 4])),
        valid=draw(st.integers(0, cap)),
        keep=draw(st.integers(1, cap)),
        seed=draw(st.integers(0, 2**16)),
    )


def _data(p: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(x [B, heads, Cap, D] with garbage (huge values, NaN) at slots >= valid, the same with
    zeros there, kept slots idx [B, keep])``. Valid values alternate in sign along tokens and
    channels, so every group of >= 2 consecutive tokens or channels holds 0 within its range
    (a group that does not is clamped by the reference's rule: tests/test_quant.py)."""
    rng = np.random.default_rng(p["seed"])
    b, h, cap, d = p["b"], p["h"], p["cap"], p["d"]
    sign = (-1.0) ** (np.arange(cap)[:, None] + np.arange(d))
    clean = (rng.uniform(0.1, 3.0, (b, h, cap, d)) * sign).astype(np.float32)
    valid = np.arange(cap)[:, None] < p["valid"]
    clean = np.where(valid, clean, np.float32(0))
    junk = (rng.standard_normal((b, h, cap, d)) * 1e4).astype(np.float32)
    junk[..., ::3, :] = np.nan
    dirty = np.where(valid, clean, junk)
    idx = np.stack([np.sort(rng.choice(cap, p["keep"], replace=False)) for _ in range(b)]).astype(np.int32)
    return dirty, clean, idx


@functools.partial(jax.jit, static_argnames=("name", "bits", "group_size", "scale_dtype"))
def _through(dirty, clean, valid, idx, *, name, bits, group_size, scale_dtype):
    fmt = formats.get_format(name)
    kw = dict(bits=bits, group_size=group_size, scale_dtype=jnp.dtype(scale_dtype))
    stored, values = fmt.quantize(dirty, valid, return_values=True, **kw)
    stored_clean = fmt.quantize(clean, valid, **kw)
    kept = stored.gather(idx)
    return (
        stored,
        values,
        stored.dequantize(jnp.float32),
        stored_clean.dequantize(jnp.float32),
        kept,
        kept.dequantize(jnp.float32),
    )


@pytest.mark.parametrize("name", FORMATS)
@settings(**_SETTINGS)
@given(p=buffers(), scale_dtype=st.sampled_from(["float32", "float16"]))
def test_every_format_round_trips_and_gathers(name, p, scale_dtype):
    """Quantize a buffer with garbage past its valid length: the valid slots dequantize as if
    the garbage were zeros, within half a step of ``bits`` bits over the data's range (and the
    scale's rounding when it is stored in float16); the
    values ``return_values`` gives are ``dequantize``'s bit for bit; gathering then
    dequantizing is dequantizing then gathering; the logical shapes follow."""
    dirty, clean, idx = _data(p)
    b, h, cap, d, n = p["b"], p["h"], p["cap"], p["d"], p["valid"]
    stored, values, deq, deq_clean, kept, kept_deq = _through(
        dirty, clean, jnp.int32(n), idx, name=name, bits=p["bits"], group_size=p["group_size"], scale_dtype=scale_dtype
    )
    assert isinstance(stored, formats.get_format(name)) and formats.is_stored(stored)
    assert stored.logical_shape() == formats.logical_shape(stored) == (b, h, cap, d)
    assert kept.logical_shape() == (b, h, p["keep"], d)
    deq, values = np.asarray(deq), np.asarray(values)
    np.testing.assert_array_equal(values, deq)
    np.testing.assert_array_equal(deq[:, :, :n], np.asarray(deq_clean)[:, :, :n])
    x = clean[:, :, :n]
    if n:
        span = max(float(x.max()), 0.0) - min(float(x.min()), 0.0)
        bound = 0.5 * span / ((1 << p["bits"]) - 1) * (1 + 1e-5)
        if scale_dtype == "float16":  # the scale's rounding, times up to 2^bits - 1 steps
            bound += span * 2.0**-10
        assert float(np.max(np.abs(deq[:, :, :n] - x))) <= bound
    want = np.stack([deq[i][:, idx[i]] for i in range(b)])
    np.testing.assert_array_equal(np.asarray(kept_deq), want)


@pytest.mark.parametrize("name", FORMATS)
@settings(**_SETTINGS)
@given(p=buffers(), store=st.integers(1, 40))
def test_every_format_counts_its_bytes_places_its_leaves_and_builds_its_empty_form(name, p, store):
    """``nbytes`` is its leaves' bytes (arrays and abstract shapes alike); ``partition_specs``
    gives every leaf a placement, batch and heads for a leaf ``[B, heads, ...]``, batch for
    ``[B, ...]``; ``empty`` has the structure, shapes and dtypes of a quantized buffer's kept
    slots (what every step stores)."""
    fmt = formats.get_format(name)
    b, h, cap, d = p["b"], p["h"], p["cap"] + store, p["d"]
    kw = dict(bits=p["bits"], group_size=p["group_size"], scale_dtype=jnp.float32)

    def step(x, idx):
        return fmt.quantize(x, jnp.int32(p["valid"]), **kw).gather(idx)

    abstract = jax.eval_shape(
        step, jax.ShapeDtypeStruct((b, h, cap, d), jnp.float32), jax.ShapeDtypeStruct((b, store), jnp.int32)
    )
    empty = jax.jit(lambda: fmt.empty(b, h, cap, store, d, jnp.float32, **kw))()
    assert jax.tree.structure(empty) == jax.tree.structure(abstract)
    for got, want in zip(jax.tree.leaves(empty), jax.tree.leaves(abstract)):
        assert (got.shape, got.dtype) == (want.shape, want.dtype)
    assert empty.logical_shape() == abstract.logical_shape() == (b, h, store, d)
    leaf_bytes = sum(leaf.nbytes for leaf in jax.tree.leaves(empty))
    assert empty.nbytes == abstract.nbytes == formats.tree_nbytes(empty) == formats.tree_nbytes(abstract) == leaf_bytes
    specs = empty.partition_specs()
    assert type(specs) is type(empty) and jax.tree.structure(specs) == jax.tree.structure(empty)
    for leaf, spec in zip(jax.tree.leaves(empty), jax.tree.leaves(specs)):
        assert spec in (formats.BATCH_HEADS, formats.BATCH), spec
        assert leaf.shape[: len(spec)] == ((b, h) if spec == formats.BATCH_HEADS else (b,))


def test_the_registry_refuses_a_taken_name_and_names_the_registered_ones():
    class Another(formats.StorageFormat):
        pass

    assert {"per_channel", "per_token"} <= set(FORMATS)
    with pytest.raises(ValueError, match="'per_channel' is already registered") as err:
        formats.register_format("per_channel")(Another)
    assert all(name in str(err.value) for name in FORMATS)
    with pytest.raises(ValueError, match="unknown storage format 'int3'") as err:
        formats.get_format("int3")
    assert all(name in str(err.value) for name in FORMATS)
    with pytest.raises(TypeError, match="StorageFormat"):
        formats.register_format("not_a_format")(dict)
    with pytest.raises(ValueError, match="unknown storage format"):
        quant.Quantizer(k_format="int3")
    assert formats.format_names() == FORMATS and formats.get_format("per_channel") is quant.PerChannelQuant


@pytest.mark.parametrize("mode", list(quant.QUANT_MODES))
def test_a_mode_is_a_pair_of_registered_formats(mode):
    k_name, v_name = quant.QUANT_MODES[mode]
    qz = CacheConfig(quant=mode).quantizer(64)
    assert (qz.k_format, qz.v_format) == (k_name, v_name)
    assert qz.storage("k") is formats.get_format(k_name) and qz.storage("v") is formats.get_format(v_name)


@pytest.mark.parametrize("mode", [None, *quant.QUANT_MODES])
def test_sharding_places_a_stored_cache_as_its_format_says(mode):
    """``state_specs``: a stored K/V's leaves as its format places them (codes and tables by
    batch and heads, group ids by batch), a float K/V by batch and heads, the ids by batch,
    the length replicated; an axis that does not divide its dimension is left out."""
    cache = CacheConfig(policy="xstream", max_tokens=24, pool_size=4, quant=mode, group_size=16, record_ids=True)
    kv = init_kv_cache(cache, layers=2, batch=2, heads=4, head_dim=64, tokens_per_call=11)
    for mesh, heads_axis in (({"data": 2, "model": 4}, "model"), ({"data": 2, "model": 3}, None)):
        specs = sharding.state_specs(kv, mesh)
        for layer, spec in zip(kv, specs):
            assert spec.ids == P("data") and spec.length == P()
            for stored, got in ((layer.k, spec.k), (layer.v, spec.v)):
                if mode is None:
                    assert got == (P("data", heads_axis) if heads_axis else P("data"))
                    continue
                assert type(got) is type(stored)
                want = jax.tree.map(
                    lambda leaf, s: sharding.fit_spec(leaf.shape, s, mesh), stored, stored.partition_specs()
                )
                assert got == want
                fields = {"codes": "heads", "scale": "heads", "zero": "heads", "group_id": "batch"}
                for field, kind in fields.items():
                    if hasattr(stored, field):
                        expected = P("data", heads_axis) if kind == "heads" and heads_axis else P("data")
                        assert getattr(got, field) == expected, (mode, field)
