"""Slow, obviously correct NumPy re-statements of the streaming cache's rules.

Each function says what the reference (StreamVGGT's concatenating cache, XStreamVGGT's
``prune_kv_cache`` and ``fake_quant_preserve_tokens``, InfiniteVGGT's ``eviction`` and
``_calculate_dynamic_budgets``) does, written as plainly as possible:
Python lists of frames, ``np.concatenate``, ``np.argsort``. The property tests compare the
library's fixed-shape, packed, blockwise implementation against them.

Shapes: ``[heads, tokens, head_dim]`` for one batch row (the oracle runs row by row).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

NUM_SPECIAL = 5  # the reference hard-codes 5 special query tokens


def fake_quant(x: np.ndarray, *, per_channel: bool, bits: int, group_size: int) -> np.ndarray:
    """KIVI-style fake quantization of ``x [heads, T, D]`` float32, as the reference computes it.

    Per-channel: groups of ``group_size`` consecutive tokens for each channel; per-token: groups
    of ``group_size`` channels for each token. A partial last group is zero-padded and the zeros
    take part in min / max. ``scale = max((max - min) / (2^b - 1), 1e-12)``, ``zero =
    clip(round(-min / scale))``, codes ``clip(round(x / scale) + zero)``, ``round`` half to even.
    """
    x = np.asarray(x, np.float32)
    maxq = np.float32((1 << bits) - 1)
    xt = np.swapaxes(x, -1, -2) if per_channel else x  # groups run along the last axis
    length = xt.shape[-1]
    pad = -length % group_size
    xg = np.pad(xt, [(0, 0)] * (xt.ndim - 1) + [(0, pad)])
    xg = xg.reshape(*xg.shape[:-1], -1, group_size)
    xmax = xg.max(-1, keepdims=True)
    xmin = xg.min(-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        scale = np.maximum((xmax - xmin) / maxq, np.float32(1e-12)).astype(np.float32)
        zero = np.clip(np.nan_to_num(np.round(-xmin / scale), nan=0.0, posinf=maxq, neginf=0.0), 0, maxq)
        codes = np.clip(np.nan_to_num(np.round(xg / scale) + zero, nan=0.0, posinf=maxq, neginf=0.0), 0, maxq)
    deq = (scale * (codes - zero)).astype(np.float32).reshape(*xt.shape[:-1], -1)[..., :length]
    return np.swapaxes(deq, -1, -2) if per_channel else deq


def pooled_queries(q: np.ndarray, pool_size: int) -> np.ndarray:
    """The reference's ``q_score`` of ``q [heads, N, D]``: the 5 special queries, then means of
    ``pool_size`` consecutive other queries (a partial last group averaged on its own; one other
    query used raw), averaged over heads. ``[R, D]`` float64."""
    q = q.astype(np.float64)
    rows = [q[:, :NUM_SPECIAL]]
    normal = q[:, NUM_SPECIAL:]
    n = normal.shape[1]
    if n > 1:
        for start in range(0, n, pool_size):
            rows.append(normal[:, start : start + pool_size].mean(1, keepdims=True))
    else:
        rows.append(normal)
    return np.concatenate(rows, 1).mean(0)


#: Relative score gap below which float32 arithmetic cannot decide a ranking (a few ulp).
TIE_GAP = 1e-6


class Undecidable(Exception):
    """The kept set hangs on scores closer than float32 can tell apart: any implementation in
    float32 may keep either token, so the case says nothing about the rule."""


def xstream_keep(q: np.ndarray, k: np.ndarray, cache_size: int, pool_size: int) -> list[int]:
    """XStreamVGGT's kept positions of ``k [heads, T, D]`` for the current queries ``q [heads, N, D]``:
    everything while ``T <= cache_size`` (or no middle exists), else the first and the current
    frame (``N`` tokens each) plus the ``cache_size - 2N`` middle tokens with the largest score
    ``mean_r(q_score_r . mean_heads(k_j))``. Raises :class:`Undecidable` when the last kept and
    the first dropped score are within :data:`TIE_GAP` of each other (relative to the scores)."""
    t, n = k.shape[1], q.shape[1]
    if t <= cache_size or t - 2 * n <= 0:
        return list(range(t))
    middle_keep = max(0, cache_size - 2 * n)
    k_mean = k.astype(np.float64)[:, n : t - n].mean(0)
    scores = (pooled_queries(q, pool_size) @ k_mean.T).mean(0)
    order = np.argsort(-scores, kind="stable")
    if 0 < middle_keep < scores.size:
        gap = scores[order[middle_keep - 1]] - scores[order[middle_keep]]
        if gap <= TIE_GAP * max(np.max(np.abs(scores)), 1e-30):
            raise Undecidable(f"scores {scores[order[middle_keep - 1]]!r} and {scores[order[middle_keep]]!r}")
    top = (order[:middle_keep] + n).tolist()
    return sorted(set(range(n)) | set(top) | set(range(t - n, t)))


def sliding_window_keep(t: int, window: int) -> list[int]:
    return list(range(max(t - window, 0), t))


def sink_window_keep(t: int, n: int, store: int) -> list[int]:
    if t <= store:
        return list(range(t))
    return list(range(n)) + list(range(t - (store - n), t))


def infinite_keep(k: np.ndarray, n_anchor: int, budget: int) -> tuple[list[list[int]], Optional[float]]:
    """InfiniteVGGT's kept positions of ``k [heads, T, D]`` (past and current keys), per head, and
    the mean similarity score (None when nothing is evicted): everything while ``T <= budget``;
    else the anchor (the first ``n_anchor`` positions) plus, per head, the ``budget - n_anchor``
    candidates (every later position) whose unit key has the smallest dot product with the mean
    of the candidates' unit keys. Raises :class:`Undecidable` when a head's last kept and first
    evicted score are within :data:`TIE_GAP` of each other (relative to its scores)."""
    h, t, _ = k.shape
    budget = max(budget, n_anchor)
    if t <= budget:
        return [list(range(t))] * h, None
    cand = k[:, n_anchor:].astype(np.float64)
    unit = cand / np.maximum(np.linalg.norm(cand, axis=-1, keepdims=True), 1e-12)
    scores = (unit * unit.mean(1, keepdims=True)).sum(-1)  # [heads, candidates]
    keep = budget - n_anchor
    if 0 < keep < scores.shape[1]:
        for row in scores:
            ranked = np.sort(row)
            if ranked[keep] - ranked[keep - 1] <= TIE_GAP * max(np.max(np.abs(row)), 1e-30):
                raise Undecidable(f"scores {ranked[keep - 1]!r} and {ranked[keep]!r}")
    kept = [
        sorted(range(n_anchor)) + sorted((np.argsort(row, kind="stable")[: budget - n_anchor] + n_anchor).tolist())
        for row in scores
    ]
    return kept, float(scores.mean())


def infinite_budgets(scores: np.ndarray, total: int, temperature: float = 0.5) -> np.ndarray:
    """Each layer's budget: ``floor(softmax((1 - score) / temperature) * total)`` in float32."""
    x = (np.float32(1) - np.asarray(scores, np.float32)) / np.float32(temperature)
    e = np.exp(x - x.max())
    return np.floor(e / e.sum() * np.float32(total)).astype(np.int64)


def attention(q: np.ndarray, k: np.ndarray, v: np.ndarray) -> np.ndarray:
    """softmax(q kᵀ / sqrt(D)) v in float64, ``q [heads, N, D]``, ``k, v [heads, L, D]``."""
    q, k, v = (a.astype(np.float64) for a in (q, k, v))
    s = np.einsum("hnd,hld->hnl", q, k) / np.sqrt(q.shape[-1])
    s = s - s.max(-1, keepdims=True)
    p = np.exp(s)
    return np.einsum("hnl,hld->hnd", p / p.sum(-1, keepdims=True), v)


#: Policies whose single layer follows InfiniteVGGT's rule: ``ovggt`` on a layer with no frame
#: layout and no layer before it (no importance, no history anchors) keeps the first call and
#: each head's most diverse candidates, exactly as ``infinite``.
FAMILY_BUDGET = ("infinite", "ovggt")


@dataclasses.dataclass
class ConcatCache:
    """The reference's cache of one attention layer and one batch row: the stored K / V as
    concatenated arrays ``[heads, L, D]`` and the stored tokens' ids, pruned after every call."""

    policy: str
    max_tokens: int
    pool_size: int
    quant: Optional[tuple[bool, bool]]  # (K per-channel, V per-channel), or None
    bits: int = 4
    group_size: int = 64
    k: Optional[np.ndarray] = None
    v: Optional[np.ndarray] = None
    ids: Optional[np.ndarray] = None
    #: InfiniteVGGT: this frame's budget (None: ``max_tokens``) and the last mean score.
    budget: Optional[int] = None
    score: float = 0.0

    def store_size(self, n: int) -> int:
        if self.policy == "sliding_window":
            return self.max_tokens
        if self.policy in FAMILY_BUDGET:
            return max(self.max_tokens, n)
        return max(self.max_tokens, 2 * n)

    def keep(self, q: np.ndarray, k: np.ndarray) -> list[int]:
        t, n = k.shape[1], q.shape[1]
        if self.policy == "unbounded":
            return list(range(t))
        if self.policy == "xstream":
            return xstream_keep(q, k, self.max_tokens, self.pool_size)
        if self.policy == "sliding_window":
            return sliding_window_keep(t, self.max_tokens)
        if self.policy == "sink_window":
            return sink_window_keep(t, n, self.store_size(n))
        raise ValueError(self.policy)

    def call(self, q: np.ndarray, k: np.ndarray, v: np.ndarray, ids: np.ndarray, store: bool = True) -> np.ndarray:
        """One call: the current queries attend over the stored past and their own K / V; then
        (when ``store``) the whole is fake-quantized (a quantized cache), pruned and kept.
        Returns the attention output ``[heads, N, D]`` float64."""
        if self.k is None:
            self.k = np.zeros((k.shape[0], 0, k.shape[2]), np.float32)
            self.v = np.zeros_like(self.k)
            self.ids = np.zeros((0,), np.int64)
        if self.policy in FAMILY_BUDGET:
            return self._call_infinite(q, k, v, ids, store)
        full_k = np.concatenate([self.k, k], 1)
        full_v = np.concatenate([self.v, v], 1)
        full_ids = np.concatenate([self.ids, ids])
        out = attention(q, full_k, full_v)
        if store:
            full_k, full_v = self.stored_form(full_k, full_v)
            kept = self.keep(q, full_k)  # scores read the stored (quantized) keys
            self.k, self.v, self.ids = full_k[:, kept], full_v[:, kept], full_ids[kept]
        return out

    def stored_form(self, k: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``k, v [heads, L, D]`` as the cache stores them: fake-quantized (a quantized cache) or as
        they are."""
        if self.quant is None:
            return k, v
        k_pc, v_pc = self.quant
        return (
            fake_quant(k, per_channel=k_pc, bits=self.bits, group_size=self.group_size),
            fake_quant(v, per_channel=v_pc, bits=self.bits, group_size=self.group_size),
        )

    def _call_infinite(self, q, k, v, ids, store):
        """InfiniteVGGT: evict first (per head), attend over what is kept, then (when ``store``)
        fake-quantize the kept K / V (a quantized cache) and keep them. ``ids`` are per head."""
        if self.ids.ndim == 1:
            self.ids = np.zeros((k.shape[0], 0), np.int64)
        full_k = np.concatenate([self.k, k], 1)
        full_v = np.concatenate([self.v, v], 1)
        full_ids = np.concatenate([self.ids, np.broadcast_to(ids, (k.shape[0], ids.size))], 1)
        budget = self.max_tokens if self.budget is None else self.budget
        kept, score = infinite_keep(full_k, q.shape[1], budget)
        heads = range(k.shape[0])
        kk = np.stack([full_k[h, kept[h]] for h in heads])
        vv = np.stack([full_v[h, kept[h]] for h in heads])
        out = attention(q, kk, vv)
        if store:
            self.k, self.v = self.stored_form(kk, vv)
            self.ids = np.stack([full_ids[h, kept[h]] for h in heads])
            if score is not None:
                self.score = score
        return out


def lower_median(x: np.ndarray) -> float:
    """The lower middle of the sorted values (torch.median's rule), not their average."""
    x = np.sort(np.asarray(x).ravel())
    return float(x[(x.size - 1) // 2])


def ffn_importance(residual: np.ndarray, special: int, grid: tuple[int, int], alpha: Optional[float]) -> np.ndarray:
    """OVGGT's token importance of ``residual [N, C]``: the L2 norm, the patches' (after
    ``special`` tokens, a ``grid``) mixed ``alpha`` with their 3 x 3 binomial smoothing over the
    zero-padded grid (None: the raw norm)."""
    shift = np.linalg.norm(residual.astype(np.float64), axis=-1)
    if alpha is None:
        return shift
    gh, gw = grid
    g = np.pad(shift[special:].reshape(gh, gw), 1)
    w = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], np.float64) / 16
    smooth = sum(w[i, j] * g[i : i + gh, j : j + gw] for i in range(3) for j in range(3))
    return np.concatenate([shift[:special], (alpha * smooth + (1 - alpha) * shift[special:].reshape(gh, gw)).ravel()])


def key_diversity(k: np.ndarray) -> np.ndarray:
    """OVGGT's ``baseline`` importance of ``k [heads, n, D]``: one minus each token's unit key
    dotted with the mean unit key of the ``n``, averaged over the heads -> ``[n]``."""
    unit = k.astype(np.float64) / np.maximum(np.linalg.norm(k.astype(np.float64), axis=-1, keepdims=True), 1e-12)
    return 1 - (unit * unit.mean(1, keepdims=True)).sum(-1).mean(0)


def ovggt_keep(
    k: np.ndarray,
    n: int,
    anchor: int,
    budget: int,
    importance: Optional[np.ndarray],
    weight: float = 0.5,
    strict: bool = False,
) -> tuple[list[list[int]], Optional[float]]:
    """OVGGT's kept positions of ``k [heads, T, D]`` (the current call's ``n`` keys last), per
    head, and the ranking's mean score (None when nothing was ranked): everything while ``T <=
    budget`` or the budget holds every candidate; the prefix ``[0, anchor)`` alone when the
    budget is within it; else the prefix plus the ``budget - anchor`` best candidates -- with
    ``importance [n]`` and old candidates, by ``(1 - w) * minmax(head-mean diversity)`` (old)
    and ``w * minmax(importance)`` (new), one set for every head; otherwise each head by the
    smallest cosine with the candidates' mean unit key. With ``strict``, raises
    :class:`Undecidable` when the last kept and the first dropped score are within
    :data:`TIE_GAP` of each other (relative to the scores), but for the hybrid ranking's exact
    tie of two normalised minimums (both exactly 0, kept lower slot first)."""
    h, t, _ = k.shape
    cands = t - anchor
    keep = min(max(budget - anchor, 0), cands)
    if t <= budget or keep >= cands:
        return [list(range(t))] * h, None
    if keep <= 0:
        return [list(range(anchor))] * h, None
    cand = k[:, anchor:].astype(np.float64)
    unit = cand / np.maximum(np.linalg.norm(cand, axis=-1, keepdims=True), 1e-12)
    cos = (unit * unit.mean(1, keepdims=True)).sum(-1)  # [heads, candidates]
    old = cands - n
    if importance is not None and old > 0:
        div = (1 - cos).mean(0)[:old]
        imp = importance.astype(np.float64)
        mixed = np.concatenate(
            [
                (1 - weight) * (div - div.min()) / (div.max() - div.min() + 1e-8),
                weight * (imp - imp.min()) / (imp.max() - imp.min() + 1e-8),
            ]
        )
        if strict:
            _check_cut(-mixed, keep, exact_zero_ok=True)
        best = sorted((np.argsort(-mixed, kind="stable")[:keep] + anchor).tolist())
        return [list(range(anchor)) + best] * h, float(mixed.mean())
    if strict:
        for row in cos:
            _check_cut(row, keep)
    kept = [list(range(anchor)) + sorted((np.argsort(row, kind="stable")[:keep] + anchor).tolist()) for row in cos]
    return kept, float(cos.mean())


def _check_cut(ascending_key: np.ndarray, keep: int, exact_zero_ok: bool = False) -> None:
    """:class:`Undecidable` when the ``keep``-th and the next smallest of ``ascending_key`` (the
    kept are the smallest) lie within :data:`TIE_GAP` (relative); an exact tie at 0 passes when
    ``exact_zero_ok`` (both sides break it to the lower slot)."""
    if not 0 < keep < ascending_key.size:
        return
    ranked = np.sort(ascending_key)
    last, first_dropped = ranked[keep - 1], ranked[keep]
    if exact_zero_ok and last == first_dropped == 0.0:
        return
    if first_dropped - last <= TIE_GAP * max(np.max(np.abs(ascending_key)), 1e-30):
        raise Undecidable(f"scores {last!r} and {first_dropped!r}")
