"""KIVI-style quantization (xsv_jax.kvcache.quant): bit-exact against the reference's fake quantization."""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import load_json, load_npz, tiny_path
from xsv_jax.kvcache import quant
from xsv_jax.kvcache.cache import CacheConfig, init_kv_cache

MODES = ("KCVT", "KTVT", "KTVC", "KCVC")


@functools.partial(jax.jit, static_argnames=("axis", "bits", "group_size", "num_skip"))
def _fake_quant_jit(x, *, axis, bits=4, group_size=64, num_skip=0):
    return quant.fake_quant(x, axis=axis, bits=bits, group_size=group_size, num_skip=num_skip)


def _axis(per_channel: bool) -> int:
    return -2 if per_channel else -1


def _mode_formats(mode: str) -> tuple[str, str]:
    """(K's storage format, V's) for a mode string ``K?V?``."""
    return quant.QUANT_MODES[mode]


# ------------------------------------------------------------------------- fake quantization


@pytest.mark.parametrize("bits", [4, 2])
@pytest.mark.parametrize("name, per_channel", [("k_per_channel", True), ("v_per_token", False)])
def test_fake_quant_unit_bit_exact(bits, name, per_channel):
    data = load_npz("quant_unit.npz")
    out = _fake_quant_jit(data["x"], axis=_axis(per_channel), bits=bits)
    chex.assert_shape(out, data["x"].shape)
    chex.assert_type(out, jnp.float32)
    np.testing.assert_array_equal(np.asarray(out), data[f"{name}_b{bits}"])


@pytest.mark.parametrize("name, per_channel", [("k_per_channel", True), ("v_per_token", False)])
def test_fake_quant_unit_skip5(name, per_channel):
    data = load_npz("quant_unit.npz")
    out = _fake_quant_jit(data["x"], axis=_axis(per_channel), num_skip=5)
    np.testing.assert_array_equal(np.asarray(out), data[f"{name}_b4_skip5"])


@pytest.mark.parametrize("name, per_channel", [("k_per_channel", True), ("v_per_token", False)])
def test_fake_quant_edge_rows(name, per_channel):
    data = load_npz("quant_unit.npz")
    out = _fake_quant_jit(data["edge_x"], axis=_axis(per_channel))
    np.testing.assert_array_equal(np.asarray(out), data[f"edge_{name}_b4"])


def test_fake_quant_zero_point_clamp_quirk():
    # A group in [5, 7] has zero clamped to 0 and saturates at 15 * scale = 2.
    x = jnp.linspace(5.0, 7.0, 64, dtype=jnp.float32).reshape(1, 1, 1, 64)
    out = np.asarray(_fake_quant_jit(x, axis=-1))
    np.testing.assert_allclose(out, 2.0, rtol=1e-6)
    # A constant nonzero group collapses to about 0.
    out = np.asarray(_fake_quant_jit(jnp.full((1, 1, 1, 64), 0.7, jnp.float32), axis=-1))
    assert np.all(np.abs(out) < 1e-9)


def test_fake_quant_eager_equals_jit():
    x = jax.random.normal(jax.random.PRNGKey(0), (1, 2, 70, 64), jnp.float32) * 3.0
    for axis in (-2, -1):
        np.testing.assert_array_equal(
            np.asarray(quant.fake_quant(x, axis=axis)), np.asarray(_fake_quant_jit(x, axis=axis))
        )


def test_fake_quant_errors():
    x = jnp.zeros((1, 1, 4, 64), jnp.float32)
    with pytest.raises(ValueError, match="bits"):
        quant.fake_quant(x, axis=-1, bits=3)
    with pytest.raises(ValueError, match="floating"):
        quant.fake_quant(jnp.zeros((1, 1, 4, 64), jnp.int32), axis=-1)
    with pytest.raises(ValueError, match="axis"):
        quant.fake_quant(x, axis=1)


# ---------------------------------------------------------------------------------- packing


@pytest.mark.parametrize("bits", [2, 4])
@pytest.mark.parametrize("n", [64, 7])
def test_pack_unpack_round_trip(bits, n):
    rng = np.random.default_rng(bits * 10 + n)
    codes = rng.integers(0, 1 << bits, size=(2, 3, 5, n), dtype=np.uint8)
    packed = quant.pack_codes(jnp.asarray(codes), bits)
    chex.assert_shape(packed, (2, 3, 5, math.ceil(n * bits / 8)))
    chex.assert_type(packed, jnp.uint8)
    out = quant.unpack_codes(packed, bits, n)
    chex.assert_type(out, jnp.uint8)
    np.testing.assert_array_equal(np.asarray(out), codes)


def test_pack_layout_low_bits_first():
    np.testing.assert_array_equal(np.asarray(quant.pack_codes(jnp.array([1, 2], jnp.uint8), 4)), [0x21])
    np.testing.assert_array_equal(
        np.asarray(quant.pack_codes(jnp.array([1, 2, 3, 0], jnp.uint8), 2)), [1 | 2 << 2 | 3 << 4]
    )
    with pytest.raises(ValueError):
        quant.pack_codes(jnp.zeros((4,), jnp.uint8), 3)


# ------------------------------------------------------------------------------ stored form


def _garbage_buffer(x: np.ndarray, cap: int, seed: int = 0) -> np.ndarray:
    b, h, t, d = x.shape
    junk = (np.random.default_rng(seed).standard_normal((b, h, cap - t, d)) * 1e4).astype(x.dtype)
    junk[..., ::4, :] = np.nan
    return np.concatenate([x, junk], axis=2)


@functools.partial(jax.jit, static_argnames=("storage", "bits", "group_size"))
def _store_and_read(x_work, valid_len, idx, *, storage, bits, group_size):
    qt = quant.quantize_work(x_work, valid_len, storage=storage, bits=bits, group_size=group_size)
    kept = quant.gather_quant(qt, idx)
    return kept, quant.dequantize(kept)


@pytest.mark.parametrize("bits", [4, 2])
@pytest.mark.parametrize("mode", MODES)
def test_stored_form_equals_fake_quant(mode, bits):
    b, h, t, d, cap, keep = 2, 2, 150, 64, 171, 90
    rng = np.random.default_rng(bits)
    k = (rng.standard_normal((b, h, t, d)) * np.linspace(0.2, 4.0, d) + np.linspace(-1, 1, d)).astype(np.float32)
    v = (rng.standard_normal((b, h, t, d)) * 2.0).astype(np.float32)
    idx = np.stack([np.sort(rng.choice(t, keep, replace=False)) for _ in range(b)]).astype(np.int32)
    for x, storage in zip((k, v), _mode_formats(mode)):
        per_channel = storage == "per_channel"
        for gs in (64, 32):
            kept, deq = _store_and_read(
                _garbage_buffer(x, cap), jnp.int32(t), idx, storage=storage, bits=bits, group_size=gs
            )
            ref = np.asarray(_fake_quant_jit(x, axis=_axis(per_channel), bits=bits, group_size=gs))
            ref = np.stack([ref[i][:, idx[i]] for i in range(b)])
            chex.assert_shape(deq, (b, h, keep, d))
            chex.assert_type(deq, jnp.float32)
            chex.assert_shape(kept.codes, (b, h, keep, d * bits // 8))
            chex.assert_type(kept.codes, jnp.uint8)
            chex.assert_type(kept.zero, jnp.uint8)
            if per_channel:
                assert isinstance(kept, quant.PerChannelQuant)
                chex.assert_shape(kept.scale, (b, h, math.ceil(cap / gs), d))
                chex.assert_shape(kept.group_id, (b, keep))
                np.testing.assert_array_equal(np.asarray(kept.group_id), idx // gs)
            else:
                assert isinstance(kept, quant.PerTokenQuant)
                chex.assert_shape(kept.scale, (b, h, keep, d // gs))
            np.testing.assert_array_equal(np.asarray(deq), ref, err_msg=f"{mode} b{bits} gs{gs}")


def test_quantize_work_errors_and_dtypes():
    x = jnp.zeros((1, 2, 10, 64), jnp.float32)
    with pytest.raises(ValueError, match="divide"):
        quant.quantize_work(x, 5, storage="per_token", group_size=48)
    with pytest.raises(ValueError, match="bits"):
        quant.quantize_work(x, 5, storage="per_channel", bits=8)
    with pytest.raises(ValueError, match="floating"):
        quant.quantize_work(x.astype(jnp.int8), 5, storage="per_channel")
    big = jax.eval_shape(
        lambda a: quant.quantize_work(a, 1, storage="per_channel"),
        jax.ShapeDtypeStruct((1, 1, 64 * 300, 64), jnp.float32),
    )
    assert big.group_id.dtype == jnp.int16
    small = jax.eval_shape(
        lambda a: quant.quantize_work(a, 1, storage="per_channel", scale_dtype=jnp.bfloat16),
        jax.ShapeDtypeStruct((1, 1, 3123, 64), jnp.float32),
    )
    assert small.group_id.dtype == jnp.uint8 and small.scale.dtype == jnp.bfloat16


def test_bf16_scales_close():
    x = jax.random.normal(jax.random.PRNGKey(1), (1, 2, 100, 64), jnp.float32)
    for storage in ("per_channel", "per_token"):
        # jitted: op by op, each primitive would compile apart
        stored = jax.jit(
            lambda x: quant.dequantize(quant.quantize_work(x, 100, storage=storage, scale_dtype=jnp.bfloat16))
        )
        ref = jax.jit(lambda x: quant.fake_quant(x, axis=_axis(storage == "per_channel")))
        np.testing.assert_allclose(np.asarray(stored(x)), np.asarray(ref(x)), rtol=1e-2, atol=1e-2)


def test_storage_bytes_per_element_at_2k():
    """KCVT at 2K with N = 1041: K and V average <= 0.6 bytes per stored element."""
    b, h, d, s_sat, cap = 1, 16, 64, 2082, 3123

    def store(k_work, v_work, idx):
        k = quant.gather_quant(quant.quantize_work(k_work, cap, storage="per_channel"), idx)
        v = quant.gather_quant(quant.quantize_work(v_work, cap, storage="per_token"), idx)
        return k, v

    work = jax.ShapeDtypeStruct((b, h, cap, d), jnp.float32)
    shapes = jax.eval_shape(store, work, work, jax.ShapeDtypeStruct((b, s_sat), jnp.int32))
    k_struct, v_struct = shapes
    assert k_struct.scale.shape == (b, h, math.ceil(cap / 64), d)
    assert quant.logical_shape(k_struct) == quant.logical_shape(v_struct) == (b, h, s_sat, d)
    total = sum(math.prod(a.shape) * a.dtype.itemsize for a in jax.tree_util.tree_leaves(shapes))
    per_element = total / (2 * b * h * s_sat * d)
    assert per_element <= 0.6, per_element


# ------------------------------------------------------------ reference cache-update steps


def _check_steps(fname: str, mode: str, cache_size: int, cfg: dict) -> None:
    """Each reference step through the production update (``LayerCache.compress``, what every
    cached attention of ``stream_step`` calls): kept slots and stored (dequantized) K/V exact."""
    data = load_npz(fname)
    n_new, pool = cfg["tokens_per_frame"], cfg["kv_pool_size"]
    cache = CacheConfig(policy="xstream", max_tokens=cache_size, pool_size=pool, quant=mode, record_ids=True)

    @jax.jit
    def step(layer, q_new, k_work, v_work):
        new_ids = layer.length + jnp.arange(n_new, dtype=jnp.int32)[None]
        return layer.compress(q_new, k_work, v_work, new_ids)

    for f in data["step_frames"].tolist():
        k_full, v_full, q_new = data[f"step{f}_k_full"], data[f"step{f}_v_full"], data[f"step{f}_q_new"]
        ref_idx = data[f"step{f}_keep_idx"]
        b, heads, l_pre, d = k_full.shape
        l_post = ref_idx.shape[0]
        assert q_new.shape[2] == n_new
        (layer,) = init_kv_cache(cache, layers=1, batch=b, heads=heads, head_dim=d, tokens_per_call=n_new)
        cap = layer.spec.cap
        # the stored past is slot-numbered, so the kept identities are the kept slots
        layer = layer.replace(
            length=jnp.int32(l_pre - n_new),
            ids=jnp.broadcast_to(jnp.arange(cap.store, dtype=jnp.int32), (b, cap.store)),
        )
        new = step(layer, q_new, _garbage_buffer(k_full, cap.work), _garbage_buffer(v_full, cap.work, 1))
        assert isinstance(new.k, quant.PerChannelQuant if mode[1] == "C" else quant.PerTokenQuant)
        assert isinstance(new.v, quant.PerChannelQuant if mode[3] == "C" else quant.PerTokenQuant)
        msg = f"{fname} frame {f}"
        assert int(new.length) == l_post, msg
        np.testing.assert_array_equal(np.asarray(new.ids)[0, :l_post], ref_idx, err_msg=msg)
        k_st, v_st = quant.dequantize(new.k), quant.dequantize(new.v)
        np.testing.assert_array_equal(np.asarray(k_st)[:, :, :l_post], data[f"step{f}_k_stored"], err_msg=msg)
        np.testing.assert_array_equal(np.asarray(v_st)[:, :, :l_post], data[f"step{f}_v_stored"], err_msg=msg)


@pytest.mark.parametrize(
    "prefix, cache_key", [("xstream_quant", "kv_cache_size"), ("xstream_quant_only", "quant_only_cache_size")]
)
def test_reference_quant_steps(prefix, cache_key):
    """Every mode the fixture set lists has its file (read through the required-fixture helper:
    under CI a missing one fails, it does not skip)."""
    cfg = load_json("config.json")
    assert cfg["quant_modes"], "the fixture set lists no quantization mode"
    for mode in cfg["quant_modes"]:
        fname = f"{prefix}_{mode}.npz"
        tiny_path(fname)
        _check_steps(fname, mode, cfg[cache_key], cfg)
