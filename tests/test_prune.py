"""XStreamVGGT token selection with fixed shapes (xsv_jax.kvcache.prune) against the reference."""

from __future__ import annotations

import functools
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import load_npz
from xsv_jax.kvcache import prune


@functools.partial(jax.jit, static_argnames=("n_new", "pool_size", "keep"))
def _select(q_new, k_work, valid_len, *, n_new, pool_size, keep):
    scores = prune.xstream_scores(q_new, k_work, valid_len, n_new, pool_size)
    idx = prune.keep_indices(scores, keep)
    return scores, idx, prune.gather_tokens(k_work, idx)


def _work_buffer(k: np.ndarray, cap: int, seed: int = 0) -> np.ndarray:
    """Place ``k`` [B, h, T, D] at the front of a [B, h, cap, D] buffer full of garbage."""
    b, h, t, d = k.shape
    rng = np.random.default_rng(seed)
    junk = (rng.standard_normal((b, h, cap - t, d)) * 1e6).astype(np.float32)
    junk[..., ::3, :] = np.nan
    return np.concatenate([k, junk], axis=2)


def _reference_keep(k: np.ndarray, q: np.ndarray, cache_size: int, pool_size: int) -> list:
    """Float64 NumPy transcription of the reference's selection rule (one batch row)."""
    _, h, t, d = k.shape
    n_new = q.shape[2]
    if t <= cache_size or t - 2 * n_new <= 0:
        return list(range(t))
    middle_keep = max(0, cache_size - 2 * n_new)
    q = q.astype(np.float64)[0]
    normal = q[:, 5:]
    rows = [q[:, :5]]
    if normal.shape[1] > 1:
        n_pool = normal.shape[1] // pool_size
        if n_pool:
            rows.append(normal[:, : n_pool * pool_size].reshape(h, n_pool, pool_size, d).mean(2))
        if normal.shape[1] % pool_size:
            rows.append(normal[:, n_pool * pool_size :].mean(1, keepdims=True))
    else:
        rows.append(normal)
    q_score = np.concatenate(rows, 1).mean(0)
    k_score = k.astype(np.float64)[0, :, n_new : t - n_new].mean(0)
    scores = (q_score @ k_score.T).mean(0)
    top = np.argsort(-scores, kind="stable")[: min(middle_keep, scores.size)] + n_new
    keep = set(range(n_new)) | set(top.tolist()) | set(range(t - n_new, t))
    return sorted(keep)


def test_prune_unit_fixture_cases():
    data = load_npz("prune_unit.npz")
    cases = json.loads(str(data["cases_json"]))
    assert cases
    for name, case in cases.items():
        k, q = data[f"{name}_k"], data[f"{name}_q_new"]
        t, n_new, cache_size = case["T"], case["N_new"], case["cache_size"]
        t_out = case["T_out"]
        assert k.shape[2] == t and q.shape[2] == n_new
        cap = t + 13
        k_work = _work_buffer(k, cap)
        if case["mode"] == "SlidingWindow":
            idx = prune.sliding_window_indices(jnp.int32(t), cache_size, k.shape[0])
            kept = prune.gather_tokens(k_work, idx)
        else:
            assert case["mode"] == "XStreamVGGT", name
            keep = min(max(cache_size, 2 * n_new), cap)
            _, idx, kept = _select(q, k_work, jnp.int32(t), n_new=n_new, pool_size=case["pool_size"], keep=keep)
        chex.assert_type(idx, jnp.int32)
        idx = np.asarray(idx)
        ref = data[f"{name}_keep_idx"]
        np.testing.assert_array_equal(idx[0, :t_out], ref, err_msg=name)
        np.testing.assert_array_equal(np.asarray(kept)[:, :, :t_out], k[:, :, ref], err_msg=name)


@pytest.mark.parametrize(
    "n_tok, pool_size, rows",
    [(1, 16, 1), (5, 16, 5), (6, 16, 6), (15, 16, 6), (21, 16, 6), (22, 16, 7), (29, 16, 7), (29, 4, 11)],
)
def test_pooled_queries_rows(n_tok, pool_size, rows):
    rng = np.random.default_rng(n_tok * 100 + pool_size)
    q = rng.standard_normal((2, 3, n_tok, 8)).astype(np.float32)
    out = prune.pooled_queries(jnp.asarray(q), pool_size)
    chex.assert_shape(out, (2, rows, 8))
    chex.assert_type(out, jnp.float32)
    # expected rows, pooled per head then averaged over heads
    normal = q[:, :, 5:].astype(np.float64)
    exp = [q[:, :, :5].astype(np.float64)]
    if normal.shape[2] > 1:
        for s in range(0, normal.shape[2], pool_size):
            exp.append(normal[:, :, s : s + pool_size].mean(2, keepdims=True))
    else:
        exp.append(normal)
    exp = np.concatenate(exp, 2).mean(1)
    np.testing.assert_allclose(np.asarray(out), exp, rtol=1e-6, atol=1e-6)


def test_hand_case():
    # heads 2 (means 9,5,1,3,2,8,9 on channel 0), N = 2 special queries along channel 0.
    mean = np.array([9, 5, 1, 3, 2, 8, 9], np.float32)
    k = np.zeros((1, 2, 7, 2), np.float32)
    k[0, 0, :, 0] = mean - 1.0
    k[0, 1, :, 0] = mean + 1.0
    k[0, :, :, 1] = [[50.0], [-50.0]]
    q = np.zeros((1, 2, 2, 2), np.float32)
    q[0, :, :, 0] = 1.0
    k_work = _work_buffer(k, 10)
    scores, idx, _ = _select(q, k_work, jnp.int32(7), n_new=2, pool_size=16, keep=5)
    # protected [0, 2) and [5, 7); middle 2, 3, 4 scores 1, 3, 2; middle_keep = 5 - 4 = 1
    np.testing.assert_array_equal(np.asarray(idx), [[0, 1, 3, 5, 6]])
    s = np.asarray(scores)[0]
    assert np.all(np.isposinf(s[[0, 1, 5, 6]])) and np.all(np.isneginf(s[7:]))
    np.testing.assert_allclose(s[2:5], [1.0, 3.0, 2.0])


def test_protected_kept_and_invalid_never_chosen():
    b, h, d, n_new, pool, cache_size = 2, 2, 8, 7, 4, 24
    keep = max(cache_size, 2 * n_new)
    cap = keep + n_new
    rng = np.random.default_rng(3)
    q = rng.standard_normal((b, h, n_new, d)).astype(np.float32)
    k = rng.standard_normal((b, h, cap, d)).astype(np.float32)
    # Protected keys score lowest, invalid slots highest: only the masks can save / exclude them.
    qbar = q.mean(1).mean(1)  # [B, D]
    for t in range(n_new, cap + 1):
        kk = k.copy()
        kk[:, :, :n_new] = -10.0 * qbar[:, None, None, :]
        kk[:, :, t - n_new : t] = -10.0 * qbar[:, None, None, :]
        kk[:, :, t:] = 1e3 * qbar[:, None, None, :]
        _, idx, _ = _select(q, kk, jnp.int32(t), n_new=n_new, pool_size=pool, keep=keep)
        idx = np.asarray(idx)
        n_valid = min(t, keep)
        for row in range(b):
            kept = idx[row, :n_valid]
            assert np.all(np.diff(idx[row]) > 0)
            assert np.all(kept < t), (t, kept)
            assert set(range(n_new)) <= set(kept.tolist())
            assert set(range(t - n_new, t)) <= set(kept.tolist())
            if t <= keep:
                np.testing.assert_array_equal(kept, np.arange(t))
            ref = _reference_keep(kk[row : row + 1, :, :t], q[row : row + 1], cache_size, pool)
            np.testing.assert_array_equal(kept, ref, err_msg=f"T={t}")


@pytest.mark.parametrize("cache_size, n_new, pool", [(40, 9, 4), (10, 9, 16), (18, 9, 16), (30, 1, 16)])
def test_matches_reference_rule_over_growth(cache_size, n_new, pool):
    """A traced valid_len through one compiled function reproduces the reference at every T."""
    b, h, d = 2, 3, 16
    keep = max(cache_size, 2 * n_new)
    cap = keep + n_new
    rng = np.random.default_rng(cache_size + n_new)
    q = rng.standard_normal((b, h, n_new, d)).astype(np.float32)
    k = rng.standard_normal((b, h, cap, d)).astype(np.float32)
    for t in range(n_new, cap + 1):
        _, idx, kept = _select(q, k, jnp.int32(t), n_new=n_new, pool_size=pool, keep=keep)
        chex.assert_shape(idx, (b, keep))
        chex.assert_shape(kept, (b, h, keep, d))
        n_valid = min(t, keep)
        for row in range(b):
            ref = _reference_keep(k[row : row + 1, :, :t], q[row : row + 1], cache_size, pool)
            assert len(ref) == n_valid
            np.testing.assert_array_equal(np.asarray(idx)[row, :n_valid], ref, err_msg=f"T={t}")
            np.testing.assert_array_equal(np.asarray(kept)[row, :, :n_valid], k[row][:, ref])


def test_sliding_window_indices():
    idx = prune.sliding_window_indices(jnp.int32(10), 4, 2)
    chex.assert_shape(idx, (2, 4))
    chex.assert_type(idx, jnp.int32)
    np.testing.assert_array_equal(np.asarray(idx), [[6, 7, 8, 9]] * 2)
    np.testing.assert_array_equal(np.asarray(prune.sliding_window_indices(jnp.int32(3), 4, 1)), [[0, 1, 2, 3]])
    np.testing.assert_array_equal(np.asarray(prune.sliding_window_indices(jnp.int32(4), 4, 1)), [[0, 1, 2, 3]])


def test_gather_tokens_trailing_axes():
    x = jnp.arange(2 * 3 * 5 * 2 * 2).reshape(2, 3, 5, 2, 2)
    idx = jnp.array([[0, 4], [1, 2]], jnp.int32)
    out = prune.gather_tokens(x, idx)
    chex.assert_shape(out, (2, 3, 2, 2, 2))
    np.testing.assert_array_equal(np.asarray(out)[0], np.asarray(x)[0][:, [0, 4]])
    np.testing.assert_array_equal(np.asarray(out)[1], np.asarray(x)[1][:, [1, 2]])


def test_keep_larger_than_capacity_rejected():
    with pytest.raises(ValueError):
        prune.keep_indices(jnp.zeros((1, 4)), 5)
