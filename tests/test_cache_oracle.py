"""Every cache policy and storage format against a NumPy re-statement of its rule, over drawn
settings (Hypothesis): tokens per call, heads, batch, budget in every range of the blockwise
attention, pool size, quantization mode / bits / group, frames per call (the one-frame path and
chunks), frames the stream leaves out, and whether the stream's length is told (a bounded cache
it would never fill is then sized by it).

Bounds: kept ids and stored K / V **identical** (a draw whose top-k boundary lies within a few
float32 ulp, which no float32 implementation can decide, is rejected and replaced) (the oracle's
float32 fake quantization is the reference's arithmetic, so even a quantized cache's stored
values are the same bits); the attention output within 1e-5 relative (float32 blockwise online softmax against a float64
softmax over the concatenated keys).
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

import oracle
from conftest import rel_err
from xsv_jax.kvcache import quant
from xsv_jax.kvcache.attention import ATTENTION_BLOCK, ATTENTION_SPAN_BLOCKS
from xsv_jax.kvcache.cache import CacheConfig, FrameChunk, init_kv_cache
from xsv_jax.kvcache.policies import policy_names

SPAN = ATTENTION_BLOCK * ATTENTION_SPAN_BLOCKS
#: Buffer sizes in every range of ``prefix_attention``: under one block, one to two blocks (one
#: masked pass), two blocks to one span (blocks only: the 513-1023-slot crash), spans plus a rest.
STORE_RANGES = {
    "under_block": (2, ATTENTION_BLOCK - 1),
    "one_two_blocks": (ATTENTION_BLOCK, 2 * ATTENTION_BLOCK),
    "blocks_to_span": (2 * ATTENTION_BLOCK + 1, SPAN - 1),
    "spans_rest": (SPAN + 1, SPAN + 400),
}
MODES = (None, "KCVT", "KTVT", "KTVC", "KCVC")
MAX_CALLS = 40


@st.composite
def cache_settings(draw):
    policy = draw(st.sampled_from(policy_names()))
    n = draw(st.sampled_from([1, 5, 6, 29, 77, 130]))
    lo, hi = STORE_RANGES[draw(st.sampled_from(tuple(STORE_RANGES)))]
    target = draw(st.integers(max(lo, n), max(hi, n)))
    c = draw(st.integers(1, 5))
    if policy == "unbounded":
        max_calls = max(1, math.ceil(target / n))
        max_calls = min(max_calls, MAX_CALLS)
        frames = draw(st.integers(1, max_calls))
        max_tokens = n
    else:
        max_tokens = target
        store = {"sliding_window": max_tokens, "infinite": max(max_tokens, n), "ovggt": max(max_tokens, n)}.get(
            policy, max(max_tokens, 2 * n)
        )
        fill = math.ceil((store + 1) / n)  # frames until the first selection
        frames = draw(st.integers(1, min(fill + 6, MAX_CALLS)))
        # the stream's length told (its calls, padding included: a cache it never fills is sized
        # by it) or not
        calls = math.ceil(frames / c) * c
        max_calls = draw(st.one_of(st.none(), st.integers(calls, calls + 8)))
    mode = draw(st.sampled_from(MODES))
    return dict(
        policy=policy,
        n=n,
        max_tokens=max_tokens,
        max_calls=max_calls,
        frames=frames,
        c=c,
        heads=draw(st.integers(1, 2)),
        batch=draw(st.integers(1, 3)),
        head_dim=draw(st.sampled_from([64, 64, 128])),
        pool=draw(st.sampled_from([1, 4, 7, 16])),
        quant=mode,
        bits=draw(st.sampled_from([4, 2])),
        group=draw(st.sampled_from([64, 32])),
        stored=draw(
            st.lists(st.booleans(), min_size=frames, max_size=frames).map(
                lambda xs: [x or i % 3 for i, x in enumerate(xs)]
            )
        ),  # about a sixth left out
        seed=draw(st.integers(0, 2**31 - 1)),
    )


@jax.jit
def _one_frame(layer, q, k, v, ids, keep):
    out, new = layer.attend(q, k, v, ids)
    return out, new.keep_if(keep, layer)


@jax.jit
def _chunk(layer, q, k, v, ids, keep):
    out, chunk = FrameChunk(layer, keep).attend(q, k, v, ids)
    return out, chunk.layer


def _frames(s, seed, b, h, n, d):
    """Random per-frame q, k, v ``[S, B, heads, N, D]``; keys with per-channel offsets (what makes
    per-channel quantization of K worth it) and a few outlier channels."""
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((s, b, h, n, d), np.float32)
    offset = rng.standard_normal((1, 1, h, 1, d)).astype(np.float32) * 2
    k = rng.standard_normal((s, b, h, n, d), np.float32) + offset
    k[..., :: max(d // 4, 1)] *= 4
    v = rng.standard_normal((s, b, h, n, d), np.float32)
    return q, k, v


def check_against_oracle(p: dict) -> None:
    s, b, h, n, d, c = p["frames"], p["batch"], p["heads"], p["n"], p["head_dim"], p["c"]
    cfg = CacheConfig(
        policy=p["policy"],
        max_tokens=p["max_tokens"],
        pool_size=p["pool"],
        quant=p["quant"],
        bits=p["bits"],
        group_size=p["group"],
        record_ids=True,
    )
    try:
        cfg.check_tokens(n, d, "test attention")
    except ValueError as err:  # refused up front, naming the setting
        assert "group_size" in str(err) or "max_tokens" in str(err), err
        assert "\n" not in str(err)
        return
    (layer,) = init_kv_cache(cfg, layers=1, batch=b, heads=h, head_dim=d, tokens_per_call=n, max_calls=p["max_calls"])
    qz = cfg.quantizer(d)
    flags = None if qz is None else (qz.k_format == "per_channel", qz.v_format == "per_channel")
    refs = [oracle.ConcatCache(p["policy"], p["max_tokens"], p["pool"], flags, p["bits"], p["group"]) for _ in range(b)]
    q, k, v = _frames(s, p["seed"], b, h, n, d)
    stored = np.asarray(p["stored"], bool)
    for start in range(0, s, c):
        stop = min(start + c, s)
        ids = np.arange(start * n, stop * n, dtype=np.int32)
        if c == 1:
            out, layer = _one_frame(
                layer, q[start], k[start], v[start], np.broadcast_to(ids, (b, n)), jnp.asarray(stored[start])
            )
            outs = [np.asarray(out)]
        else:
            pad = c - (stop - start)  # the last chunk is padded with left-out frames

            def cat(x):
                x = np.concatenate([x[start:stop], np.repeat(x[stop - 1 : stop], pad, 0)])
                return np.moveaxis(x, 0, 2).reshape(b, h, c * n, d)  # frame-major tokens

            keep = np.concatenate([stored[start:stop], np.zeros(pad, bool)])
            all_ids = np.concatenate([ids, np.full(pad * n, -7, np.int32)])
            out, layer = _chunk(layer, cat(q), cat(k), cat(v), np.broadcast_to(all_ids, (b, c * n)), keep)
            outs = list(np.moveaxis(np.asarray(out).reshape(b, h, c, n, d), 2, 0)[: stop - start])
        for f, out_f in zip(range(start, stop), outs):
            for row in range(b):
                ref_out = refs[row].call(
                    q[f, row], k[f, row], v[f, row], np.arange(f * n, (f + 1) * n), store=bool(stored[f])
                )
                assert rel_err(out_f[row], ref_out) < 1e-5, (p, f, row)
        length = int(layer.length)
        where = f"{p} after frame {stop - 1}"
        for row in range(b):
            ref = refs[row]
            assert length == ref.ids.shape[-1], where
            np.testing.assert_array_equal(np.asarray(layer.ids)[row, ..., :length], ref.ids, err_msg=where)
            k_st, v_st = layer.k, layer.v
            if not isinstance(k_st, jax.Array):
                k_st, v_st = quant.dequantize(k_st), quant.dequantize(v_st)
            np.testing.assert_array_equal(np.asarray(k_st)[row, :, :length], ref.k, err_msg=where)
            np.testing.assert_array_equal(np.asarray(v_st)[row, :, :length], ref.v, err_msg=where)


def checked(p: dict) -> None:
    """:func:`check_against_oracle`; a draw whose ranking float32 cannot decide is rejected
    (Hypothesis draws another in its place; see ``oracle.Undecidable``)."""
    try:
        check_against_oracle(p)
    except oracle.Undecidable:
        assume(False)


_SETTINGS = dict(
    derandomize=True,
    deadline=None,
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


#: Drawn caches in the default tier (with test_config_space.py's 30 drawn streams: 60 drawn
#: configurations); 150 in the slow tier (with the streams' 150: 300).
DEFAULT_EXAMPLES = 30


#: Always run besides the drawn ones: a quantized cache well past its budget, a float one
#: sized by a stream length it fills exactly (its last call ends at its last slot), and a float
#: one that selects from frames whose queries pool into several groups (the pool size moves
#: the scores; a stream length told sizes most drawn xstream caches, which then never select).
EXPLICIT = (
    dict(policy="xstream", n=5, max_tokens=12, max_calls=None, frames=6, c=1, quant="KCVT", stored=[True] * 6),
    dict(policy="sink_window", n=6, max_tokens=30, max_calls=4, frames=4, c=2, quant=None, stored=[True] * 4),
    dict(policy="xstream", n=29, max_tokens=70, max_calls=None, frames=6, c=2, quant=None, stored=[True] * 6),
)
_EXPLICIT_REST = dict(heads=2, batch=1, head_dim=64, pool=4, bits=4, group=64, seed=0)


@settings(max_examples=int(os.environ.get("XSV_CACHE_ORACLE_EXAMPLES", DEFAULT_EXAMPLES)), **_SETTINGS)
@given(cache_settings())
@example(dict(EXPLICIT[0], **_EXPLICIT_REST))
@example(dict(EXPLICIT[1], **_EXPLICIT_REST))
@example(dict(EXPLICIT[2], **_EXPLICIT_REST))
def test_every_policy_and_format_equals_the_numpy_rule(p):
    checked(p)


@pytest.mark.slow
@settings(max_examples=150, **_SETTINGS)
@given(cache_settings())
def test_every_policy_and_format_equals_the_numpy_rule_many(p):
    checked(p)


@pytest.mark.parametrize("policy", ["unbounded", "xstream"])
def test_a_buffer_between_two_blocks_and_one_span_attends(policy):
    """Regression: a cache buffer of 513-1023 slots (two attention blocks to one span) traced a
    span-sized slice that did not fit (``TypeError: slice slice_sizes must be less than or equal
    to operand shape``): the README's ``CacheConfig(policy="unbounded")`` on 9 frames of 84 x 112."""
    n = 53  # 6 x 8 patches + 5 special tokens
    p = dict(
        policy=policy,
        n=n,
        max_tokens=600 if policy == "xstream" else n,
        max_calls=12,
        frames=12,
        c=1,
        heads=2,
        batch=1,
        head_dim=64,
        pool=16,
        quant=None,
        bits=4,
        group=64,
        stored=[True] * 12,
        seed=3,
    )
    work = 12 * n if policy == "unbounded" else 600
    assert 2 * ATTENTION_BLOCK < work < SPAN
    check_against_oracle(p)


def test_a_quantized_cache_ranks_by_its_stored_codes():
    """One step where ranking the float keys and ranking their INT2 codes keep different tokens:
    the cache keeps what the codes say (the reference scores the fake-quantized keys)."""
    n, h, d, store = 6, 2, 64, 20
    cfg = CacheConfig(policy="xstream", max_tokens=store, pool_size=1, quant="KCVT", bits=2, record_ids=True)
    for seed in range(50):
        q, k, v = _frames(1, seed, 1, h, store + n, d)
        q_new = q[0, 0, :, -n:]  # the current call's queries
        k_full, v_full = k[0, 0], v[0, 0]  # [h, T, D], T = store + n
        k_codes = oracle.fake_quant(k_full, per_channel=True, bits=2, group_size=64)
        try:
            by_codes = oracle.xstream_keep(q_new, k_codes, store, 1)
            if by_codes != oracle.xstream_keep(q_new, k_full, store, 1):
                break
        except oracle.Undecidable:
            continue
    else:
        pytest.fail("no seed separates the two rankings")
    (layer,) = init_kv_cache(cfg, layers=1, batch=1, heads=h, head_dim=d, tokens_per_call=n)
    past = store
    ids = np.arange(store + n, dtype=np.int32)[None]
    layer = layer.replace(length=jnp.int32(past), ids=jnp.asarray(ids[:, :past]))
    k_work = np.zeros((1, h, layer.spec.cap.work, d), np.float32)
    v_work = np.zeros_like(k_work)
    k_work[0, :, : store + n], v_work[0, :, : store + n] = k_full, v_full
    new = jax.jit(lambda c, q, kw, vw, i: c.compress(q, kw, vw, i))(
        layer, q_new[None], k_work, v_work, jnp.asarray(ids[:, past:])
    )
    np.testing.assert_array_equal(np.asarray(new.ids)[0, : int(new.length)], by_codes)


@pytest.mark.parametrize("quant", ["KCVT", "KTVC"])
def test_a_left_out_frame_leaves_a_quantized_unbounded_cache_as_it_was(quant):
    """Regression: a frame an unbounded *quantized* cache leaves out (a padding frame, a NaN
    frame) was written past the valid length and the whole buffer re-quantized; restoring the
    old length did not undo it, because the groups' scales had seen the frame's tokens (the
    stored past dequantized to other values). Found by the slow tier's drawn caches."""
    p = dict(
        policy="unbounded",
        n=29,
        max_tokens=29,
        max_calls=2,
        frames=2,
        c=3,
        heads=1,
        batch=1,
        head_dim=64,
        pool=4,
        quant=quant,
        bits=4,
        group=64,
        stored=[False, True],
        seed=5,
    )
    check_against_oracle(p)
    check_against_oracle(dict(p, c=1, frames=3, max_calls=3, stored=[True, False, True]))
