"""OVGGT's self-selective caching (``policy="ovggt"``) against its reference code and its rule.

Parity: ``tests/data/ovggt`` holds what the reference aggregator (its own blocks, importance
scorer, eviction and fixed-interval anchor manager, ``tools/make_ovggt_fixtures.py``, commit in
``meta.json``) did on a 4-layer, 2-head random model over 48 frames of given patch tokens, with
history anchors every 6 frames (at most 3, 25 % of a frame each): per frame the protected
anchor count, per global layer the budget it was given, whether it evicted and by which
ranking, the mean score the next frame's budgets read, the per-head kept token ids, the scores
the ranking sorted by, the importance each block handed on and the layers' output tokens. The
library, from the same weights and patches, protects the same prefix, gives every layer the
same budgets, keeps the same ids per head at every frame and layer, and its outputs are within
1e-5 relative (float32 both). ``tests/data/ovggt_baseline`` is the same model (the same weights)
with the reference's ``baseline`` scorer over the first 24 frames: each global layer hands on the
key diversity of its last ``N`` kept keys after its eviction; the same comparisons hold.
``tests/data/ovggt_intra`` is the same model with two-stage pruning (``intra_frame_keep_ratio
=0.6``) over 24 frames: every frame after the first attends over the whole past and all its
tokens, then each global layer keeps its 10 most important current tokens by its own FFN
residual and evicts from the past plus those; the same comparisons hold.
``tests/data/ovggt_intra_baseline`` is two-stage pruning with the ``baseline`` scorer (stage 1
by the diversity of each layer's own current keys); the same comparisons hold (slow tier).
``tests/data/ovggt_camera`` is the reference's ``CameraHead`` (its trunk cache, driven as
``OVGGT.inference`` drives it with fixed-interval anchors and ``sync_anchor_change``) on a small
random head over 40 frames of given camera tokens: the library's camera trunk under
``policy="ovggt"`` gives the same budgets, keeps the same ids at every frame, layer and
iteration and after every anchor sync, and predicts the same poses within 1e-5 relative.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

import xsv_jax
from conftest import load_family_fixture, rel_err
from xsv_jax.kvcache import cache as kvcache
from xsv_jax.kvcache import policies, quant, selective
from xsv_jax.model.aggregator import add_special_tokens, run_layers
from xsv_jax.model.config import ModelConfig

DATA = pathlib.Path(__file__).parent / "data" / "ovggt"
BASELINE = DATA.parent / "ovggt_baseline"
INTRA = DATA.parent / "ovggt_intra"
INTRA_BASELINE = DATA.parent / "ovggt_intra_baseline"
_HYPOTHESIS = dict(derandomize=True, deadline=None, database=None, print_blob=True,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])  # fmt: skip


@pytest.fixture(scope="module")
def reference():
    return load_family_fixture(DATA)


@pytest.fixture(scope="module")
def baseline_reference():
    """The ``baseline`` scorer's fixture (``tools/make_ovggt_fixtures.py --baseline-out``)."""
    return load_family_fixture(BASELINE)


@pytest.fixture(scope="module")
def intra_reference():
    """Two-stage pruning's fixture (``tools/make_ovggt_fixtures.py --intra-out``)."""
    return load_family_fixture(INTRA)


@pytest.fixture(scope="module")
def intra_baseline_reference():
    """Two-stage pruning with the ``baseline`` scorer (``tools/make_ovggt_fixtures.py
    --intra-baseline-out``): stage 1 ranks the current tokens by their keys' diversity."""
    return load_family_fixture(INTRA_BASELINE)


def _kept_tails(golden) -> np.ndarray:
    """``[F, L, heads, N]`` the ids of each head's last ``N`` kept slots after each frame."""
    n = golden["importance"].shape[-1]
    return np.take_along_axis(golden["ids"], golden["lengths"][:, :, None, None] - n + np.arange(n), axis=-1)


def _claims(name, golden):
    """The fixture exercises what it claims: many evictions of both rankings, budgets that move,
    history anchors chosen (then, over 48 frames, demoted first in, first out); with the
    ``baseline`` scorer, importance read from kept slots that are not all the current frame's,
    per head where the heads ranked apart."""
    assert sorted(set(golden["anchor_count"].tolist())) == [17, 21, 25, 29]
    fallback = (golden["evicted"] & ~golden["hybrid"]).sum()
    if name == "reference":
        assert golden["evicted"].sum() >= 150 and golden["hybrid"].sum() >= 100 and fallback >= 40
        assert len({tuple(b) for b in golden["budgets"].tolist()}) >= 10 and golden["fifo"].sum() >= 3
        return
    if name in ("intra_reference", "intra_baseline_reference"):  # stage 1 on every later frame, stage 2 often
        assert golden["evicted"].sum() >= 60 and fallback == 0 and not golden["evicted"][0].any()
        assert len({tuple(b) for b in golden["budgets"].tolist()}) >= 10
        frames, n = golden["ids"].shape[0], golden["importance"].shape[-1]
        kept = int(n * 0.6)
        current = golden["ids"] // n == np.arange(frames)[:, None, None, None]  # [F, L, heads, width]
        assert (current[0].sum(-1) == n).all() and (current[1:].sum(-1) <= kept).all()
        stage_one_only = ~golden["evicted"][1:] & (current[1:].sum(-1) == kept).all(-1)  # [F - 1, L]
        assert stage_one_only.sum() >= 12  # layer-frames that stored their stage-1 tokens, no stage 2
        return
    assert golden["evicted"].sum() >= 80 and golden["hybrid"].sum() >= 60 and fallback >= 20
    assert len({tuple(b) for b in golden["budgets"].tolist()}) >= 10
    tails = _kept_tails(golden)
    frames, _, _, n = tails.shape
    current = n * np.arange(frames)[:, None, None, None] + np.arange(n)
    assert (tails != current).any(axis=(2, 3)).sum() >= 80  # older tokens among the last N
    assert (tails[:, :, 0] != tails[:, :, 1]).any(axis=-1).sum() >= 10  # the heads' own slots


def _options(meta, **changes) -> tuple:
    """The fixture's OVGGT options (``CacheConfig.policy_options``)."""
    options = dict(
        importance_weight=meta["importance_weight"],
        scorer=meta["scorer"],
        spatial_alpha=meta["spatial_alpha"],
        anchors=meta["anchors"],
        anchor_interval=meta["anchor_interval"],
        max_anchors=meta["max_anchors"],
        anchor_keep_ratio=meta["anchor_keep_ratio"],
    )
    if "intra_frame_keep_ratio" in meta:
        options["intra_frame_keep_ratio"] = meta["intra_frame_keep_ratio"]
    return tuple({**options, **changes}.items())


def _stream(meta, golden, params, config, quant_mode=None, frames=None, budget_cap=None, **changes):
    """The library on the fixture's patches, frame by frame: per frame the budgets each layer
    was given, the protected prefix, the caches after the frame and the global layers' output
    tokens ``[L, N, C]``."""
    agg = config.aggregator
    n, hw = meta["tokens_per_frame"], tuple(meta["image_hw"])
    p = meta["architecture"]["patch_size"]
    cache = xsv_jax.CacheConfig(
        policy="ovggt",
        max_tokens=meta["max_tokens"],
        quant=quant_mode,
        record_ids=True,
        budget_cap=budget_cap,
        policy_options=_options(meta, **changes),
    )
    kv = kvcache.init_kv_cache(
        cache,
        layers=agg.depth,
        batch=1,
        heads=agg.num_heads,
        head_dim=agg.head_dim,
        tokens_per_call=n,
        shared_budget=True,
        frame_layout=(agg.patch_start_idx, (hw[0] // p, hw[1] // p), hw),
    )
    bound = kv[0].spec.policy

    @jax.jit
    def frame(kv, patches, index):
        tokens = add_special_tokens(params, patches[None, None], first_frame=index[None] == 0)
        kv = kvcache.begin_frame(kv)
        budgets = jnp.stack([layer.policy_state.budget for layer in kv])
        anchor = bound.protected(n, kv[0].policy_state)
        ids = (index * n + jnp.arange(n, dtype=jnp.int32))[None]
        inter, kv = run_layers(params, tokens, config, hw, keep=range(agg.depth), global_kv=kv, cache_ids=ids)
        out = jnp.stack([inter[i][0, 0, :, agg.embed_dim :] for i in range(agg.depth)])
        return kv, budgets, anchor, out

    for f, patches in enumerate(golden["patches"][:frames]):
        kv, budgets, anchor, out = frame(kv, jnp.asarray(patches), jnp.int32(f))
        yield f, np.asarray(budgets), int(anchor), kv, np.asarray(out)


class _Ranked(NamedTuple):
    """OVGGT's state plus the scores of its last ranking (for the test)."""

    score: jax.Array
    budget: jax.Array
    calls: jax.Array
    importance: jax.Array
    has_importance: jax.Array
    anchors: jax.Array
    anchor_depth: jax.Array
    anchor_pose: jax.Array
    ranked: jax.Array


@dataclasses.dataclass(frozen=True)
class _Recording(policies.OVGGT):
    """OVGGT that also keeps the scores its last eviction ranked by."""

    work: int = 0

    def init_state(self, layer, batch=1):
        return _Ranked(*super().init_state(layer, batch), jnp.zeros((batch, 2, self.work), jnp.float32))

    def evict(self, step):
        if self.selects_after_block:  # stage 2's scores, over the past and the stage-1 tokens
            idx, length, state, scores = self.two_stage(step)
            return idx, length, state._replace(ranked=scores)
        idx, length, state = super().evict(step)
        st = step.state
        anchor = self.protected(step.n, st)
        scores = selective.evict(
            step.k,
            step.total,
            step.n,
            anchor,
            st.budget,
            step.store,
            st.importance,
            st.has_importance,
            self.importance_weight,
        )[4]
        return idx, length, state._replace(ranked=scores)


def _recorded(reference, budget_cap=None) -> list[dict]:
    """The library on a fixture (:func:`_stream` with :class:`_Recording`), per frame as NumPy:
    the budgets, the protected prefix, per layer the length, kept ids, mean score, importance and
    ranking scores, and the outputs."""
    meta, golden, params, config = reference
    n, depth = meta["tokens_per_frame"], config.aggregator.depth
    work = (
        kvcache.CacheConfig(policy="ovggt", max_tokens=meta["max_tokens"], budget_cap=budget_cap)
        .selector.for_family(depth)
        .capacity(n, meta["max_tokens"], 1)
        .work
    )
    frames = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(policies.POLICIES, "ovggt", _Recording)
        for _, budgets, anchor, kv, out in _stream(meta, golden, params, config, budget_cap=budget_cap, work=work):
            states = [layer.policy_state for layer in kv]
            frames.append(
                dict(
                    budgets=budgets,
                    anchor=anchor,
                    lengths=[int(layer.length) for layer in kv],
                    ids=[np.asarray(layer.ids)[0] for layer in kv],
                    score=[float(st.score) for st in states],
                    importance=[np.asarray(st.importance)[0] for st in states],
                    ranked=[np.asarray(st.ranked)[0] for st in states],
                    out=out,
                )
            )
    return frames


@pytest.fixture(scope="module")
def streamed():
    """:func:`_recorded` once per fixture and budget cap: the parity and ranking tests read the
    same run (one compiled program)."""
    runs = {}

    def get(name, reference, budget_cap=None):
        if (name, budget_cap) not in runs:
            runs[name, budget_cap] = _recorded(reference, budget_cap)
        return runs[name, budget_cap]

    return get


@pytest.mark.parametrize(
    "fixture,budget_cap",
    [
        pytest.param("reference", None, id="None"),
        pytest.param("reference", 1.5, id="1.5"),
        pytest.param("baseline_reference", None, id="baseline"),
        pytest.param("intra_reference", None, id="intra"),
        pytest.param("intra_baseline_reference", None, id="intra_baseline"),
    ],
)
def test_kept_ids_budgets_anchors_and_outputs_equal_the_reference(request, streamed, fixture, budget_cap):
    """On both fixtures (``repr_shift_spatial``; ``baseline``: the importance each layer hands on
    is the key diversity of its kept keys); also with ``budget_cap=1.5`` (96 slots a layer
    instead of 184): the fixture's budgets (49-89) never reach the cap, so nothing changes but
    the allocation; two-stage pruning (``intra``: each layer's importance its own, handed on as
    the reference's block returns it)."""
    meta, golden, params, config = reference = request.getfixturevalue(fixture)
    cap = xsv_jax.CacheConfig(policy="ovggt", max_tokens=meta["max_tokens"], budget_cap=budget_cap).selector
    assert cap.for_family(config.aggregator.depth).capacity(meta["tokens_per_frame"], 64, 1).store == (
        184 if budget_cap is None else 96
    )
    _claims(fixture, golden)
    assert meta["scorer"] == ("baseline" if "baseline" in fixture else "repr_shift_spatial")
    assert meta.get("intra_frame_keep_ratio", 1.0) == (0.6 if fixture.startswith("intra") else 1.0)
    worst = 0.0
    for f, ours in enumerate(streamed(fixture, reference, budget_cap)):
        assert ours["anchor"] == golden["anchor_count"][f], f
        np.testing.assert_array_equal(ours["budgets"], golden["budgets"][f], err_msg=f"budgets at frame {f}")
        for i, length in enumerate(ours["lengths"]):
            assert length == golden["lengths"][f, i], (f, i)
            np.testing.assert_array_equal(
                ours["ids"][i][:, :length], golden["ids"][f, i, :, :length], err_msg=f"kept ids at frame {f}, layer {i}"
            )
            assert abs(ours["score"][i] - golden["scores"][f, i]) <= 1e-6, (f, i)
            assert rel_err(ours["importance"][i], golden["importance"][f, i]) < 1e-5, (f, i)
        worst = max(worst, rel_err(ours["out"], golden["outputs"][f]))
        assert rel_err(ours["out"], golden["outputs"][f]) < 1e-5, f
    assert worst > 0.0  # a real comparison (float32 against float32, different kernels)


@pytest.mark.parametrize("fixture", ["reference", "baseline_reference", "intra_reference", "intra_baseline_reference"])
def test_the_ranking_scores_equal_the_reference(request, streamed, fixture):
    """The scores each eviction sorted by (hybrid: the weighted, normalised diversity and
    importance, the same for every head; the first layer: each head's negated cosine), at
    every candidate slot of every evicting layer and frame, within 1e-5, on every fixture (two-stage
    pruning: stage 2's, over the past followed by the stage-1 tokens)."""
    reference = request.getfixturevalue(fixture)
    golden = reference[1]
    worst, compared = 0.0, 0
    for f, ours in enumerate(streamed(fixture, reference)):
        for i, ranked in enumerate(ours["ranked"]):
            if not golden["evicted"][f, i]:
                continue
            ref = golden["rank_scores"][f, i]
            cand = ~np.isnan(ref)
            mine = ranked[:, : ref.shape[-1]]
            worst = max(worst, float(np.abs(mine[cand] - ref[cand]).max()))
            compared += int(cand.sum())
    assert compared > (10_000 if fixture == "reference" else 5_000) and 0.0 < worst < 1e-5, (compared, worst)


@dataclasses.dataclass(frozen=True)
class _NoImportance(policies.OVGGT):
    """OVGGT without the hand-over of the previous layer's importance."""

    def follow(self, previous, state):
        return state


@pytest.mark.parametrize("change", ["no_anchors", "no_importance", "raw_norm", "no_fifo"])
def test_parity_fails_without_each_rule(reference, monkeypatch, change):
    """The comparison can fail: without history anchors, without the previous layer's
    importance (every layer ranks each head by key diversity), with the raw FFN norm (no
    spatial smoothing) or with no cap on the anchors (no FIFO) the kept ids leave the
    reference's."""
    meta, golden, params, config = reference
    changes = {
        "no_anchors": dict(anchors="none"),
        "no_importance": {},
        "raw_norm": dict(scorer="repr_shift"),
        "no_fifo": dict(max_anchors=8),
    }[change]
    if change == "no_importance":
        monkeypatch.setitem(policies.POLICIES, "ovggt", _NoImportance)
    differ = 0
    for f, _, _, kv, _ in _stream(meta, golden, params, config, **changes):
        for i, layer in enumerate(kv):
            length = int(layer.length)
            ours = np.asarray(layer.ids)[0, :, :length]
            differ += length != golden["lengths"][f, i] or not np.array_equal(ours, golden["ids"][f, i, :, :length])
    assert differ > 0


@pytest.mark.parametrize("mode,bits", [(None, 4), ("KCVT", 4), ("KCVT", 2), ("KTVT", 4)])
def test_composes_with_every_storage_format(mode, bits):
    """A stream of a model whose global heads are 64 wide (the only width a storage format
    quantizes) on each format: the caches are stored in it, stay bounded, keep the first frame,
    the importance reaches every global layer but the first, and the outputs are finite (the
    rule itself on each format: ``test_three_layers_equal_the_numpy_rule_on_every_format``)."""
    cfg = ModelConfig.tiny(width=128, depth=2)
    p = xsv_jax.random_params(cfg, seed=0)
    hw = (28, 42)
    n = cfg.tokens_per_frame(hw)
    video = jax.random.uniform(jax.random.PRNGKey(3), (9, *hw, 3))
    cache = xsv_jax.CacheConfig(
        policy="ovggt",
        max_tokens=2 * n,
        quant=mode,
        bits=bits,
        record_ids=True,
        policy_options=(("anchor_interval", 3),),
    )
    state = xsv_jax.init_state(cfg, cache, image_hw=hw)
    if mode is not None:
        stored = {"KCVT": quant.PerChannelQuant, "KTVT": quant.PerTokenQuant}[mode]
        assert isinstance(state.global_kv[0].k, stored)
    for frame in video:
        state, out = xsv_jax.stream_step(p, state, frame, config=cfg, cache=cache)
    lengths = [int(layer.length) for layer in state.global_kv]
    assert min(lengths) >= n and max(lengths) < 9 * n  # bounded, the first frame kept
    for layer in state.global_kv:
        ids = np.asarray(layer.ids)[0, :, : int(layer.length)]
        np.testing.assert_array_equal(ids[:, :n], np.broadcast_to(np.arange(n), ids[:, :n].shape))
    assert bool(state.global_kv[1].policy_state.has_importance)
    assert not bool(state.global_kv[0].policy_state.has_importance)
    assert all(np.isfinite(np.asarray(v)).all() for v in out.values())
    # the camera trunk: OVGGT's own rule, stored in the same format, its first frame protected
    trunk = state.camera_kv[0].spec.policy
    assert isinstance(trunk, policies.OVGGTTrunk) and trunk.layers == cfg.camera_head.trunk_depth
    if mode is not None and cfg.camera_head.head_dim == 64:
        assert isinstance(state.camera_kv[0].k, stored)
    # (9 frames of 4 tokens stay within the default camera_budget's 96 a layer: nothing evicted)
    expected = _camera_zone_ids(9, cfg.camera_head.num_iterations, [3, 6], 3)
    for layer in state.camera_kv:
        assert int(layer.length) == len(expected) <= layer.store and int(layer.policy_state.registrations) == 2
        ids = np.asarray(layer.ids)[0, :, : len(expected)]
        np.testing.assert_array_equal(ids, np.broadcast_to(expected, ids.shape))


def _camera_zone_ids(frames: int, iterations: int, registered: list, max_anchors: int) -> list:
    """The ids of a camera trunk cache that evicted nothing after ``frames`` frames with history
    anchors registered at the frames ``registered``: the reference's ``sync_anchor_change`` after
    each (the new frame's ``iterations`` tokens into the anchor zone; first in, first out past
    ``max_anchors``)."""
    ids, count = [], 0
    for t in range(frames):
        ids += [t * iterations + i for i in range(iterations)]
        if t in registered:
            fifo, count = count >= max_anchors, count + 1
            a, n, it = iterations * (1 + min(count, max_anchors)), len(ids), iterations
            if fifo and n >= a + it:
                ids = ids[:it] + ids[2 * it : a] + ids[n - it :] + ids[a : n - it] + ids[it : 2 * it]
            elif not fifo and n > a:
                ids = ids[: a - it] + ids[n - it :] + ids[a - it : n - it]
    return ids


def test_stream_scan_equals_stream_step_and_compiles_once(monkeypatch):
    from conftest import count_calls
    from xsv_jax.stream import core as stream_mod

    config = ModelConfig.tiny(width=64, depth=2)
    params = xsv_jax.random_params(config, seed=0)
    hw = (28, 42)
    n = config.tokens_per_frame(hw)
    video = jax.random.uniform(jax.random.PRNGKey(2), (6, *hw, 3))
    cache = xsv_jax.CacheConfig(policy="ovggt", max_tokens=2 * n)
    stream_mod.clear_programs()
    traces = count_calls(monkeypatch, stream_mod, "chunk_step")
    state = xsv_jax.init_state(config, cache, image_hw=hw)
    budgets = set()
    for frame in video:
        state, step_out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
        budgets.add(tuple(int(layer.policy_state.budget) for layer in state.global_kv))
    assert traces["n"] == 1 and len(budgets) > 1  # budgets moved, one program
    out = xsv_jax.stream_scan(params, video, config=config, cache=cache)
    np.testing.assert_allclose(step_out["depth"][0], out["depth"][-1], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="one frame at a time"):
        xsv_jax.stream_chunk(
            params, xsv_jax.init_state(config, cache, image_hw=hw), video[:2], config=config, cache=cache
        )


def test_two_stage_pruning_streams_one_frame_at_a_time():
    """``intra_frame_keep_ratio`` through ``stream_step``: the first frame is stored whole, every
    later one keeps at most ``max(int(N * 0.5), 1)`` of its tokens in each global layer (exactly
    that many until the budget evicts), the caches stay bounded, the camera trunk (no frame
    layout) is the single-stage policy's, and a chunk of frames is refused."""
    config = ModelConfig.tiny(width=64, depth=2)
    params = xsv_jax.random_params(config, seed=0)
    hw = (28, 42)
    n = config.tokens_per_frame(hw)
    kept = max(int(n * 0.5), 1)
    video = jax.random.uniform(jax.random.PRNGKey(5), (5, *hw, 3))
    cache = xsv_jax.CacheConfig(
        policy="ovggt", max_tokens=2 * n, record_ids=True, policy_options=(("intra_frame_keep_ratio", 0.5),)
    )
    state = xsv_jax.init_state(config, cache, image_hw=hw)
    assert state.global_kv[0].spec.policy.selects_after_block
    assert not state.camera_kv[0].spec.policy.selects_after_block
    for f, frame in enumerate(video):
        state, out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
        for layer in state.global_kv:
            length = int(layer.length)
            ids = np.asarray(layer.ids)[0, :, :length]
            np.testing.assert_array_equal(ids[:, :n], np.broadcast_to(np.arange(n), (ids.shape[0], n)))
            mine = (ids // n == f).sum(-1)
            assert (mine == n).all() if f == 0 else (mine <= kept).all(), (f, mine)
            if n + f * kept <= 2 * n:  # within the first budgets (2 N each): stage 1 alone
                assert length == n + f * kept and (mine == (n if f == 0 else kept)).all(), (f, length)
            assert length <= layer.store
    assert all(np.isfinite(np.asarray(v)).all() for v in out.values())
    with pytest.raises(ValueError, match="one frame at a time"):
        xsv_jax.stream_chunk(
            params, xsv_jax.init_state(config, cache, image_hw=hw), video[:2], config=config, cache=cache
        )


def _assert_holds(layer, ref, where: str, row: int = 0) -> None:
    """Stream ``row`` of ``layer`` holds what the NumPy reference cache ``ref`` holds: its length,
    ids and (dequantized) keys, exactly."""
    length = int(layer.length)
    assert length == ref.ids.shape[-1], where
    np.testing.assert_array_equal(np.asarray(layer.ids)[row, :, :length], ref.ids, err_msg=where)
    k_st = layer.k if isinstance(layer.k, jax.Array) else quant.dequantize(layer.k)
    np.testing.assert_array_equal(np.asarray(k_st)[row, :, :length], ref.k, err_msg=where)


#: The named two-stage cases: two layers sharing one budget, 9 tokens a frame (one special, a
#: 2 x 4 grid), half of them kept, frame 4 left out, anchors every 3 stored frames.
_TWO_STAGE = dict(
    layers=2, heads=2, batch=1, special=1, grid=(2, 4), max_tokens=30, ratio=0.5, frames=14,
    left_out=(4,), interval=3, max_anchors=2, seed=11,
)  # fmt: skip


@pytest.mark.parametrize(
    "mode,scorer",
    [
        pytest.param(None, "repr_shift_spatial", id="None"),
        pytest.param("KCVT", "repr_shift_spatial", id="KCVT"),
        pytest.param(None, "baseline", id="None-baseline"),
    ],
)
def test_two_stage_pruning_through_a_frame_chunk(mode, scorer):
    """Two layers sharing one budget, taken as the stream takes them (a :class:`FrameChunk` of
    one frame), on random K/V and FFN residuals, float and INT4 ``KCVT`` storage, anchors every 3
    stored frames, one frame left out: against a NumPy statement of the two-stage rule
    (:func:`_check_layers`); here the evictions are many and all hybrid; a longer chunk is
    refused."""
    counts = _check_layers(dict(_TWO_STAGE, mode=mode, scorer=scorer))
    assert counts["stage_two"] >= 8 and counts["hybrid"] >= 8, counts
    h, n, d = _TWO_STAGE["heads"], 9, 16 if mode is None else 64
    cfg = xsv_jax.CacheConfig(policy="ovggt", max_tokens=30, policy_options=(("intra_frame_keep_ratio", 0.5),))
    (layer,) = kvcache.init_kv_cache(
        cfg, layers=1, batch=1, heads=h, head_dim=d, tokens_per_call=n, frame_layout=(1, (2, 4), (28, 56))
    )
    with pytest.raises(ValueError, match="one frame at a time"):
        kvcache.FrameChunk(layer, jnp.ones((2,), bool)).attend(*(jnp.zeros((1, h, 2 * n, d)),) * 3)


def _check_layers(p: dict) -> dict:
    """Runs ``p["layers"]`` OVGGT layers sharing one budget through the stream's path (a
    :class:`FrameChunk` of one frame, then the block's FFN residual) on random per-row q / K / V
    and FFN residuals, and checks every frame against a NumPy statement of the rule, per batch
    row.

    Single-stage (``ratio`` 1): each layer keeps what ``oracle.ovggt_keep`` keeps of its past
    plus all the frame's tokens *before* attention, ranked with the importance the layer before
    handed on (none in the first layer: each head by key diversity), and the outputs are
    attention over the kept slots (within 1e-5); it hands on ``oracle.ffn_importance`` of its
    FFN residual or, with ``baseline``, ``oracle.key_diversity`` of its last ``N`` kept keys
    (within 1e-5).

    Two-stage (``ratio`` < 1): each frame's outputs are attention over the stored past
    (dequantized) and all its tokens (within 1e-5); each layer ranks its current tokens by its
    *own* importance (``oracle.ffn_importance`` of its FFN residual, smoothed or raw, or with
    ``baseline`` ``oracle.key_diversity`` of its own current keys; within 1e-5), keeps the
    ``max(int(N * ratio), 1)`` best in stream order (the first stored frame: all), and when the
    past plus those exceed its budget keeps what ``oracle.ovggt_keep`` keeps of them (hybrid,
    with their importance).

    Both: the budgets (``oracle.infinite_budgets`` of the rows' mean scores), lengths,
    per-head kept ids and stored K / V equal the statement's exactly; a left-out frame leaves
    the caches as they were. Raises ``oracle.Undecidable`` when a ranking or a budget's
    floor hangs on less than float32 can tell apart. Returns counts of what happened."""
    import oracle

    layers, h, b, special, grid = p["layers"], p["heads"], p["batch"], p["special"], tuple(p["grid"])
    n, c, max_tokens, mode = special + grid[0] * grid[1], 8, p["max_tokens"], p["mode"]
    d = 16 if mode is None else 64  # (a storage format quantizes 64-wide heads only)
    kept, single = max(int(n * p["ratio"]), 1), p["ratio"] >= 1.0
    cfg = xsv_jax.CacheConfig(
        policy="ovggt",
        max_tokens=max_tokens,
        quant=mode,
        record_ids=True,
        policy_options=(
            ("intra_frame_keep_ratio", p["ratio"]),
            ("anchor_interval", p["interval"]),
            ("max_anchors", p["max_anchors"]),
            ("anchor_keep_ratio", 0.5),
            ("scorer", p["scorer"]),
        ),
    )
    kv = kvcache.init_kv_cache(
        cfg,
        layers=layers,
        batch=b,
        heads=h,
        head_dim=d,
        tokens_per_call=n,
        shared_budget=True,
        frame_layout=(special, grid, (14 * grid[0], 14 * grid[1])),
    )
    assert mode is None or isinstance(kv[0].k, quant.PerChannelQuant)
    alpha = {"repr_shift_spatial": 0.5, "repr_shift": None}.get(p["scorer"])
    refs = [[oracle.ConcatCache("ovggt", max_tokens, 16, (True, False) if mode else None, 4, 64) for _ in range(b)]
            for _ in range(layers)]  # fmt: skip
    for ref in (r for rows in refs for r in rows):
        ref.k, ref.v, ref.ids = np.zeros((h, 0, d), np.float32), np.zeros((h, 0, d), np.float32), np.zeros((h, 0), int)
    scores = [0.0] * layers  # each layer's mean score at its last eviction (the rows' mean)
    rng = np.random.default_rng(p["seed"])
    stored, counts = 0, dict(stage_two=0, hybrid=0, prefix_only=0)
    for f in range(p["frames"]):
        q, k, v = (rng.standard_normal((layers, b, h, n, d)).astype(np.float32) for _ in range(3))
        residual = rng.standard_normal((layers, b, n, c)).astype(np.float32) * rng.random((1, b, n, 1))
        ids = np.arange(f * n, (f + 1) * n, dtype=np.int32)
        keep = f not in p["left_out"]
        before = [(np.asarray(x.ids), int(x.length)) for x in kv]
        expected = _decided_budgets(oracle, scores, max_tokens * layers)
        kv, lengths, budgets, outs = _family_step(kv, q, k, v, residual, np.broadcast_to(ids, (b, n)), keep)
        np.testing.assert_array_equal(np.asarray(budgets), expected, err_msg=f"budgets at frame {f} of {p}")
        anchor = n + int(min(stored // p["interval"], p["max_anchors"]) * n * 0.5)
        handed, handed_now = [None] * b, [None] * b  # the importance the layer before hands on, per row
        for i, layer in enumerate(kv):
            assert int(lengths[i]) == int(layer.length)
            if not keep:
                assert int(layer.length) == before[i][1] and np.array_equal(np.asarray(layer.ids), before[i][0])
                continue
            row_scores = []
            for r, ref in enumerate(refs[i]):
                where = f"frame {f}, layer {i}, row {r} of {p}"
                if single:
                    full_k = np.concatenate([ref.k, k[i, r]], 1)
                    full_v = np.concatenate([ref.v, v[i, r]], 1)
                    full_ids = np.concatenate([ref.ids, np.broadcast_to(ids, (h, n))], 1)
                    importance = None if i == 0 else handed[r]
                    slots, score = oracle.ovggt_keep(full_k, n, anchor, int(expected[i]), importance, strict=True)
                    counts["stage_two"] += len(slots[0]) < full_k.shape[1]
                    counts["hybrid"] += importance is not None and score is not None
                    counts["prefix_only"] += len(slots[0]) == anchor < full_k.shape[1]
                    kept_k, kept_v = (np.stack([a[x, slots[x]] for x in range(h)]) for a in (full_k, full_v))
                    out = oracle.attention(q[i, r], kept_k, kept_v)  # over the kept slots only
                    assert rel_err(np.asarray(outs)[i, r], out) < 1e-5, where
                    if p["scorer"] == "baseline":  # each head's last n kept keys, as the attention read them
                        handed_now[r] = oracle.key_diversity(kept_k[:, -n:])
                    else:
                        handed_now[r] = oracle.ffn_importance(residual[i, r], special, grid, alpha)
                    assert rel_err(np.asarray(layer.policy_state.importance)[r], handed_now[r]) < 1e-5, where
                    _store_and_check(layer, ref, kept_k, kept_v, full_ids, slots, where, r)
                    row_scores.append(score)
                    continue
                whole = oracle.attention(
                    q[i, r], np.concatenate([ref.k, k[i, r]], 1), np.concatenate([ref.v, v[i, r]], 1)
                )
                assert rel_err(np.asarray(outs)[i, r], whole) < 1e-5, where
                if p["scorer"] == "baseline":
                    importance = oracle.key_diversity(k[i, r])
                else:
                    importance = oracle.ffn_importance(residual[i, r], special, grid, alpha)
                assert rel_err(np.asarray(layer.policy_state.importance)[r], importance) < 1e-5, where
                top = np.arange(n) if stored == 0 else _stage_one(oracle, importance, kept)
                full_k = np.concatenate([ref.k, k[i, r][:, top]], 1)
                full_v = np.concatenate([ref.v, v[i, r][:, top]], 1)
                full_ids = np.concatenate([ref.ids, np.broadcast_to(ids[top], (h, top.size))], 1)
                slots, score = oracle.ovggt_keep(
                    full_k, top.size, anchor, int(expected[i]), importance[top], strict=True
                )
                counts["stage_two"] += len(slots[0]) < full_k.shape[1]
                counts["hybrid"] += score is not None
                counts["prefix_only"] += len(slots[0]) == anchor < full_k.shape[1]
                kept_k, kept_v = (np.stack([a[x, slots[x]] for x in range(h)]) for a in (full_k, full_v))
                _store_and_check(layer, ref, kept_k, kept_v, full_ids, slots, where, r)
                row_scores.append(score)
            if row_scores[0] is not None:
                scores[i] = float(np.mean(row_scores))
            handed = list(handed_now)
        stored += keep
    return counts


def _store_and_check(layer, ref, kept_k, kept_v, full_ids, slots, where: str, row: int) -> None:
    """The NumPy cache ``ref`` takes the kept K/V (in its stored form) and the kept ids (per
    head ``slots`` of ``full_ids``); row ``row`` of ``layer`` then holds exactly its length, ids,
    keys (:func:`_assert_holds`) and values."""
    h = kept_k.shape[0]
    ref.k, ref.v = ref.stored_form(kept_k, kept_v)
    ref.ids = np.stack([full_ids[x, slots[x]] for x in range(h)])
    _assert_holds(layer, ref, where, row=row)
    v_st = layer.v if isinstance(layer.v, jax.Array) else quant.dequantize(layer.v)
    np.testing.assert_array_equal(np.asarray(v_st)[row, :, : int(layer.length)], ref.v, err_msg=where)


@jax.jit
def _family_step(kv, q, k, v, residual, ids, keep):
    """One frame through a family of cached layers as the stream takes it: the budgets, then per
    layer a one-frame :class:`FrameChunk` that follows the layer before, attends (single-stage:
    evicting first), and takes the block's FFN residual (two-stage: then selects). Returns the
    caches, their lengths, the budgets the frame's layers were given and the outputs ``[L, B,
    heads, N, D]``."""
    kv = kvcache.begin_frame(kv)
    budgets = jnp.stack([layer.policy_state.budget for layer in kv])
    outs, new = [], []
    for i, layer in enumerate(kv):
        chunk = kvcache.FrameChunk(layer, keep[None])
        if i:
            chunk = chunk.follow(new[-1])
        out, chunk = chunk.attend(q[i], k[i], v[i], ids)
        two_stage = layer.spec.policy.selects_after_block
        assert isinstance(chunk.layer, kvcache.PendingCache) == two_stage  # selected after the block
        new.append(chunk.observe(residual[i]))
        outs.append(out)
    return tuple(x.layer for x in new), jnp.stack([x.lengths[0] for x in new]), budgets, jnp.stack(outs)


def _stage_one(oracle, importance: np.ndarray, kept: int) -> np.ndarray:
    """Stage 1: the ``kept`` most important current tokens, in stream order (``oracle.Undecidable``
    when the cut falls between scores float32 cannot tell apart)."""
    order = np.argsort(-importance, kind="stable")
    if kept < importance.size:
        gap = importance[order[kept - 1]] - importance[order[kept]]
        if gap <= oracle.TIE_GAP * max(np.max(np.abs(importance)), 1e-30):
            raise oracle.Undecidable(f"importance {importance[order[kept - 1]]!r} and {importance[order[kept]]!r}")
    return np.sort(order[:kept])


def _decided_budgets(oracle, scores: list, total: int) -> np.ndarray:
    """``oracle.infinite_budgets`` of the layers' mean scores, or ``oracle.Undecidable`` when a
    budget's floor is within float32 error of an integer (the library averages the rows' scores
    in float32)."""
    x = (1.0 - np.asarray(scores, np.float64)) / 0.5
    share = np.exp(x - x.max()) / np.exp(x - x.max()).sum() * total
    if scores != [0.0] * len(scores) and np.any(np.abs(share - np.round(share)) < 1e-5 * total):
        raise oracle.Undecidable(f"budgets {share!r}")
    return oracle.infinite_budgets(scores, total)


@st.composite
def _layer_settings(draw):
    """Drawn OVGGT settings: 1-3 layers, 1-2 heads, 1-3 rows, a frame of 2-12 tokens (special
    tokens and a patch grid), a per-layer budget just under, at or just over a frame or several
    frames, the single-stage path (ratio 1) or two-stage pruning with a ratio that keeps 1, N -
    1 or a drawn share of the frame, every scorer,
    float or INT4 ``KCVT``, frames left out (the first included), anchors at a drawn interval."""
    special = draw(st.integers(1, 3))
    grid = draw(st.sampled_from([(1, 1), (1, 3), (2, 2), (2, 3), (3, 3)]))
    n = special + grid[0] * grid[1]
    frames = draw(st.integers(3, 12))
    return dict(
        layers=draw(st.integers(1, 3)),
        heads=draw(st.integers(1, 2)),
        batch=draw(st.integers(1, 3)),
        special=special,
        grid=grid,
        max_tokens=draw(st.sampled_from([n - 1, n, n + 1, 2 * n + 1, 3 * n])) if n > 1 else draw(st.integers(1, 4)),
        ratio=draw(st.sampled_from([1.0, 0.01, (n - 0.5) / n, draw(st.floats(0.1, 0.9))])),
        frames=frames,
        left_out=tuple(sorted(draw(st.sets(st.integers(0, frames - 1), max_size=2)))),
        interval=draw(st.integers(1, 4)),
        max_anchors=draw(st.integers(1, 3)),
        mode=draw(st.sampled_from([None, None, "KCVT"])),
        scorer=draw(st.sampled_from(["repr_shift_spatial", "repr_shift", "baseline"])),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


#: Three named draws: a budget under the protected prefix (2 tokens a frame, one per-layer slot, a
#: history anchor every frame: the prefix outgrows the budget); the single-stage path on two rows
#: of INT4 ``KCVT`` with the ``baseline`` scorer (28 hybrid evictions); and three rows of
#: two-stage pruning with the ``baseline`` scorer keeping all but one token under a budget just
#: over a frame (18 hybrid evictions).
_PREFIX_OVER_BUDGET = dict(
    layers=1, heads=1, batch=1, special=1, grid=(1, 1), max_tokens=1, ratio=0.01, frames=4, left_out=(),
    interval=1, max_anchors=1, mode=None, scorer="repr_shift_spatial", seed=0,
)  # fmt: skip
_SINGLE_STAGE_ROWS = dict(
    layers=3, heads=2, batch=2, special=1, grid=(2, 3), max_tokens=15, ratio=1.0, frames=10, left_out=(3,),
    interval=3, max_anchors=1, mode="KCVT", scorer="baseline", seed=5,
)  # fmt: skip
_BASELINE_ROWS = dict(
    layers=2, heads=2, batch=3, special=3, grid=(2, 2), max_tokens=8, ratio=6.5 / 7, frames=8, left_out=(0, 5),
    interval=6, max_anchors=1, mode=None, scorer="baseline", seed=3,
)  # fmt: skip


@settings(max_examples=int(os.environ.get("XSV_TWO_STAGE_EXAMPLES", 1)), **_HYPOTHESIS)
@example(_PREFIX_OVER_BUDGET)
@example(_SINGLE_STAGE_ROWS)
@example(_BASELINE_ROWS)
@given(_layer_settings())
def test_ovggt_layers_equal_the_numpy_rule_over_drawn_settings(p):
    """:func:`_check_layers` over two named and drawn settings (:func:`_layer_settings`;
    one draw in the default tier, 60 in the slow one): budgets just under and over a frame,
    batches of 2-3 rows, the single-stage path and ratios that keep one token or all but one,
    every scorer and a frame left out anywhere (the first included). A draw whose ranking float32 cannot decide is
    replaced (``oracle.Undecidable``)."""
    import oracle

    try:
        counts = _check_layers(p)
    except oracle.Undecidable:
        assume(False)
    if p in (_SINGLE_STAGE_ROWS, _BASELINE_ROWS):  # the named draws rank by both signals
        assert counts["hybrid"] >= 15, counts


@pytest.mark.slow
@settings(max_examples=40, **_HYPOTHESIS)
@given(_layer_settings())
def test_ovggt_layers_equal_the_numpy_rule_over_drawn_settings_many(p):
    """The same property over 40 draws."""
    test_ovggt_layers_equal_the_numpy_rule_over_drawn_settings.hypothesis.inner_test(p)


def test_options_are_checked():
    with pytest.raises(ValueError, match="unknown OVGGT anchor strategy"):
        policies.OVGGT(anchors="confidence")
    with pytest.raises(ValueError, match=r"unknown OVGGT scorer 'attention' \(option 'scorer'\)"):
        policies.OVGGT(scorer="attention")
    assert "ffn_residual" not in policies.OVGGT(scorer="baseline").signals  # (its importance: the kept keys)
    assert "ffn_residual" in policies.OVGGT(scorer="repr_shift").signals
    with pytest.raises(ValueError, match="importance_weight must be in"):
        policies.OVGGT(importance_weight=1.5)
    assert policies.OVGGT().anchor_interval == 250 and policies.OVGGT().anchor_keep_ratio == 0.05
    assert policies.OVGGT().intra_frame_keep_ratio == 1.0 and not policies.OVGGT().selects_after_block
    for bad in (1.5, -0.1, "half", True):
        with pytest.raises(ValueError, match="intra_frame_keep_ratio must be a number in"):
            xsv_jax.CacheConfig(policy="ovggt", policy_options=(("intra_frame_keep_ratio", bad),))
    assert policies.OVGGT(intra_frame_keep_ratio=0.0).intra_frame_keep(17) == 1  # the reference's max(., 1)
    assert policies.OVGGT(intra_frame_keep_ratio=0.6).intra_frame_keep(17) == 10
    assert not policies.OVGGT(intra_frame_keep_ratio=0.5).selects_after_block  # (no frame layout yet)
    with pytest.raises(ValueError, match="has no option 'anchor_every'"):
        xsv_jax.CacheConfig(policy="ovggt", policy_options=(("anchor_every", 5),))
    with pytest.raises(ValueError, match="unknown OVGGT scorer"):
        xsv_jax.CacheConfig(policy="ovggt", policy_options=(("scorer", "attention"),))
    chosen = xsv_jax.CacheConfig(policy="ovggt", max_tokens=99, policy_options=(("anchor_interval", 7),)).selector
    assert chosen == policies.OVGGT(max_tokens=99, anchor_interval=7)
    # the camera trunk's own rule: the reference's camera_budget (384) shared by the trunk's layers
    assert policies.OVGGT().camera_budget == 384
    trunk = policies.OVGGT(max_anchors=2).for_trunk(4).for_family(4)
    assert trunk == policies.OVGGTTrunk(total_budget=384, iterations=4, max_anchors=2, layers=4)
    assert trunk.capacity(1, 99, 1).store == 275  # the largest share of 384 a layer can get (+ margin)
    assert policies.OVGGT(anchors="none").for_trunk(4).max_anchors == 0
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="camera_budget must be an int >= 0"):
            xsv_jax.CacheConfig(policy="ovggt", policy_options=(("camera_budget", bad),))


def test_xsv_stream_runs_it(tmp_path):
    """``xsv-stream --cache-policy ovggt`` streams the built-in scene to the end, one frame a
    step, with its caches bounded."""
    from xsv_jax.cli import stream as cli

    out = tmp_path / "run"
    assert (
        cli.main(
            [
                "--out",
                str(out),
                "--frames",
                "6",
                "--random-weights",
                "--size",
                "56",
                "--no-progress",
                "--cache-policy",
                "ovggt",
                "--max-tokens",
                "40",
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cache"]["policy"] == "ovggt" and summary["frames"] == 6
    n = summary["tokens_per_frame"]
    assert n <= summary["cache_len_last"] < 6 * n


@pytest.mark.parametrize(
    "mode,bits,straight,scorer",
    [
        pytest.param(None, 4, False, "repr_shift_spatial", id="None-4-False"),
        pytest.param("KCVT", 4, False, "repr_shift_spatial", id="KCVT-4-False"),
        pytest.param("KTVT", 2, False, "repr_shift_spatial", id="KTVT-2-False"),
        pytest.param("KCVT", 4, False, "baseline", id="KCVT-4-False-baseline"),
        pytest.param("KCVT", 2, False, "repr_shift_spatial", id="KCVT-2-False", marks=pytest.mark.slow),
        pytest.param("KCVT", 4, True, "repr_shift_spatial", id="KCVT-4-True", marks=pytest.mark.slow),
        pytest.param("KCVC", 4, False, "repr_shift_spatial", id="KCVC-4-False", marks=pytest.mark.slow),
        pytest.param("KTVT", 2, False, "baseline", id="KTVT-2-False-baseline", marks=pytest.mark.slow),
        pytest.param("KCVT", 4, True, "baseline", id="KCVT-4-True-baseline", marks=pytest.mark.slow),
    ],
)
def test_three_layers_equal_the_numpy_rule_on_every_format(mode, bits, straight, scorer):
    """Three layers sharing one budget on random K/V and FFN residuals, frames of 1 special token
    and a 2 x 4 patch grid, anchors every 3 frames (at most 2, half a frame each), every storage
    format: the protected prefix, the budgets, the per-head kept ids and stored K equal the
    oracle's (``oracle.ovggt_keep`` on the stored keys, importance from ``oracle.ffn_importance``
    of the previous layer's residual, or with ``scorer="baseline"`` ``oracle.key_diversity`` of
    the previous layer's last ``n`` kept keys as its attention read them: the dequantized past,
    the current keys as given); the importance each layer hands on and the outputs within 1e-5."""
    import oracle

    layers, b, h, n, d, c, frames, max_tokens = 3, 1, 2, 9, 64, 16, 24, 30
    options = (("anchor_interval", 3), ("max_anchors", 2), ("anchor_keep_ratio", 0.5), ("scorer", scorer))
    cfg = xsv_jax.CacheConfig(
        policy="ovggt",
        max_tokens=max_tokens,
        quant=mode,
        bits=bits,
        record_ids=True,
        straight_through=straight,
        policy_options=options,
    )
    kv = kvcache.init_kv_cache(
        cfg,
        layers=layers,
        batch=b,
        heads=h,
        head_dim=d,
        tokens_per_call=n,
        shared_budget=True,
        frame_layout=(1, (2, 4), (28, 56)),
    )
    qz = cfg.quantizer(d)
    flags = None if qz is None else (qz.k_format == "per_channel", qz.v_format == "per_channel")
    refs = [oracle.ConcatCache("infinite", max_tokens, 16, flags, bits, 64) for _ in range(layers)]
    rng = np.random.default_rng(7)
    offset = rng.standard_normal((layers, 1, h, 1, d)).astype(np.float32) * np.array([0.3, 1.0, 3.0])[
        :, None, None, None, None
    ].astype(np.float32)

    @jax.jit
    def step(kv, q, k, v, residual, ids):
        kv = kvcache.begin_frame(kv)
        budgets = jnp.stack([layer.policy_state.budget for layer in kv])
        anchor = kv[0].spec.policy.protected(n, kv[0].policy_state)
        outs, new = [], []
        for i, layer in enumerate(kv):
            if i:
                layer = layer.follow(new[-1])
            out, layer = layer.attend(q[i], k[i], v[i], ids)
            new.append(layer.observe(residual[i]))
            outs.append(out)
        return tuple(new), budgets, anchor, jnp.stack(outs)

    def ref_tail_ids(full_ids, kept, n):
        return np.stack([full_ids[x, kept[x][-n:]] for x in range(h)])

    anchors, changes, hybrid, tails_older = set(), set(), 0, 0
    for f in range(frames):
        q = rng.standard_normal((layers, b, h, n, d)).astype(np.float32)
        k = rng.standard_normal((layers, b, h, n, d)).astype(np.float32) + offset
        v = rng.standard_normal((layers, b, h, n, d)).astype(np.float32)
        scale = rng.random((1, 1, n, 1)).astype(np.float32)
        residual = rng.standard_normal((layers, b, n, c)).astype(np.float32) * scale
        ids = np.arange(f * n, (f + 1) * n, dtype=np.int32)
        kv, budgets, anchor, outs = step(kv, q, k, v, residual, np.broadcast_to(ids, (b, n)))
        expected = oracle.infinite_budgets([r.score for r in refs], max_tokens * layers)
        np.testing.assert_array_equal(np.asarray(budgets), expected, err_msg=f"frame {f}")
        want_anchor = n + int(min(f // 3, 2) * n * 0.5)
        assert int(anchor) == want_anchor, f
        anchors.add(want_anchor)
        changes.add(tuple(expected.tolist()))
        handed = None  # the importance the layer before hands on
        for i, (layer, ref) in enumerate(zip(kv, refs)):
            if ref.k is None:
                ref.k = np.zeros((h, 0, d), np.float32)
                ref.v = np.zeros_like(ref.k)
                ref.ids = np.zeros((h, 0), np.int64)
            full_k = np.concatenate([ref.k, k[i, 0]], 1)
            full_v = np.concatenate([ref.v, v[i, 0]], 1)
            full_ids = np.concatenate([ref.ids, np.broadcast_to(ids, (h, n))], 1)
            importance = None if i == 0 else handed
            kept, score = oracle.ovggt_keep(full_k, n, want_anchor, int(expected[i]), importance)
            hybrid += importance is not None and score is not None
            kk = np.stack([full_k[x, kept[x]] for x in range(h)])
            vv = np.stack([full_v[x, kept[x]] for x in range(h)])
            if scorer == "baseline":  # each head's last n kept keys (older ones where current were evicted)
                handed = oracle.key_diversity(kk[:, -n:])
                tails_older += int((ref_tail_ids(full_ids, kept, n) < f * n).any())
            else:
                handed = oracle.ffn_importance(residual[i, 0], 1, (2, 4), 0.5)
            assert rel_err(np.asarray(layer.policy_state.importance)[0], handed) < 1e-5, (f, i)
            assert rel_err(np.asarray(outs)[i, 0], oracle.attention(q[i, 0], kk, vv)) < 1e-5, (f, i)
            ref.k, ref.v = ref.stored_form(kk, vv)
            ref.ids = np.stack([full_ids[x, kept[x]] for x in range(h)])
            if score is not None:
                ref.score = score
            _assert_holds(layer, ref, f"{f} {i}")
    assert len(changes) >= 3 and anchors == {9, 13, 18} and hybrid >= 20
    assert scorer != "baseline" or tails_older >= 20


def test_coverage_equals_the_reference():
    """``selective.coverage`` against the reference's ``compute_coverage`` on every valid pixel
    (``coverage.npz``: 24 random depths, a tenth of the pixels without depth, and pose pairs
    from close to far apart), within 1e-6."""
    with np.load(DATA / "coverage.npz") as c:
        case = {k: c[k] for k in c.files}
    ours = np.asarray(
        selective.coverage(
            jnp.asarray(case["depth"]),
            jnp.asarray(case["anchor_pose"]),
            jnp.asarray(case["current_pose"]),
            case["depth"].shape[1:],
        )
    )
    np.testing.assert_allclose(ours, case["coverage"], rtol=0, atol=1e-6)
    assert case["coverage"].min() == 0.0 and case["coverage"].max() > 0.8  # the range is exercised
    assert ((case["coverage"] > 0.05) & (case["coverage"] < 0.95)).sum() >= 10


def _coverage_rule(depths, poses, hw, threshold, max_anchors, with_latest=False):
    """The reference's coverage anchors (``should_become_anchor_coverage`` after each frame) on
    given predictions ``depths [F, H, W]``, ``poses [F, 9]``: the count after each frame (and,
    with ``latest``, also the frame that is the latest anchor after each frame)."""
    counts, chosen, latest, count = [], [], 0, 0
    for t, p in enumerate(poses):
        if t:
            seen = float(
                selective.coverage(
                    jnp.asarray(depths[latest])[None], jnp.asarray(poses[latest])[None], jnp.asarray(p)[None], hw
                )[0]
            )
            if seen < threshold:
                count = min(count + 1, max_anchors)
                latest = t
        counts.append(count)
        chosen.append(latest)
    return (counts, chosen) if with_latest else counts


def test_coverage_anchors_follow_the_rule_on_given_predictions():
    """``OVGGT.end_frame`` on a sequence whose camera turns away from the first frame and back:
    the anchor count after each frame is the reference rule's, the latest anchor moves with each
    registration, and the count stops at ``max_anchors``."""
    with np.load(DATA / "coverage.npz") as c:
        depth, anchor_pose, current_pose = c["depth"], c["anchor_pose"], c["current_pose"]
    hw = depth.shape[1:]
    # the camera moves away (11), stays there (the new anchor sees itself), moves again (14, 18),
    # stays, comes back (0): the count depends on the latest anchor moving with each registration
    order = [0, 1, 11, 11, 11, 14, 14, 18, 18, 0, 0, 16, 16]
    poses = np.concatenate([anchor_pose[:1], current_pose[order]])
    depths = np.concatenate([depth[:1], depth[order]])
    cfg = xsv_jax.CacheConfig(
        policy="ovggt",
        max_tokens=60,
        quant=None,
        policy_options=(("anchors", "coverage"), ("coverage_threshold", 0.3), ("max_anchors", 3)),
    )
    kv = kvcache.init_kv_cache(
        cfg,
        layers=2,
        batch=1,
        heads=2,
        head_dim=64,
        tokens_per_call=17,
        shared_budget=True,
        frame_layout=(5, (3, 4), hw),
    )
    assert kv[0].policy_state.anchor_depth.shape == (1, *hw) and kv[1].policy_state.anchor_depth.shape == (1, 0, 0)
    end = jax.jit(lambda kv, d, p: kvcache.end_frame(kv, d, p, hw))
    counts = []
    for d, p in zip(depths, poses):
        kv = tuple(
            layer.replace(policy_state=layer.policy_state._replace(calls=layer.policy_state.calls + 1)) for layer in kv
        )  # the frame was taken in
        kv = end(kv, jnp.asarray(d)[None], jnp.asarray(p)[None])
        counts.append([min(int(layer.policy_state.anchors), 3) for layer in kv])  # (registrations, capped)
    expected = _coverage_rule(depths, poses, hw, 0.3, 3)
    assert [c[0] for c in counts] == expected and all(a == b for a, b in counts)
    assert 0 < expected.index(max(expected)) < len(expected) - 1 and max(expected) == 3  # capped, with frames after
    with pytest.raises(ValueError, match="need the depth and camera heads"):
        kvcache.end_frame(kv, None, None, hw)


def test_coverage_anchors_stream_from_the_heads_predictions(monkeypatch):
    """A stream with ``anchors="coverage"`` registers anchors from its own depth and pose
    outputs, one frame late as the reference does (the count after frame ``t`` protects frame
    ``t + 1``'s prefix); the protected prefix is never evicted; one program for every frame."""
    from conftest import count_calls
    from xsv_jax.stream import core as stream_mod

    config = ModelConfig.tiny(width=64, depth=2)
    params = xsv_jax.random_params(config, seed=0)
    hw = (28, 42)
    n = config.tokens_per_frame(hw)
    video = jax.random.uniform(jax.random.PRNGKey(4), (8, *hw, 3))
    cache = xsv_jax.CacheConfig(
        policy="ovggt",
        max_tokens=2 * n,
        record_ids=True,
        policy_options=(
            ("anchors", "coverage"),
            ("coverage_threshold", 0.5),
            ("max_anchors", 3),
            ("anchor_keep_ratio", 0.25),
        ),
    )
    stream_mod.clear_programs()
    traces = count_calls(monkeypatch, stream_mod, "chunk_step")
    state = xsv_jax.init_state(config, cache, image_hw=hw)
    depths, poses, counts, prefixes, latest, camera = [], [], [], [], [], []
    policy = state.global_kv[0].spec.policy
    for frame in video:
        protected = int(policy.protected(n, state.global_kv[0].policy_state))
        prefixes.append(protected)
        before = [(np.asarray(layer.ids), int(layer.length)) for layer in state.global_kv]  # (the step donates)
        state, out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
        depths.append(np.asarray(out["depth"])[0, ..., 0])
        poses.append(np.asarray(out["pose_enc"])[0])
        counts.append(min(int(state.global_kv[0].policy_state.anchors), 3))  # (registrations, capped)
        trunk = state.camera_kv[0]
        made = int(state.global_kv[0].policy_state.anchors)
        camera.append((made, int(trunk.policy_state.registrations), np.asarray(trunk.ids)[0, 0, : int(trunk.length)]))
        latest.append(np.asarray(state.global_kv[0].policy_state.anchor_depth)[0])
        for (ids, length), new in zip(before, state.global_kv):  # the prefix survives the frame
            keep = min(protected, length)
            np.testing.assert_array_equal(np.asarray(new.ids)[0, :, :keep], ids[0, :, :keep])
    assert traces["n"] == 1
    expected, chosen = _coverage_rule(np.stack(depths), np.stack(poses), hw, 0.5, 3, with_latest=True)
    assert counts == expected
    for t, frame in enumerate(chosen):  # the latest anchor is that frame's own depth output
        np.testing.assert_array_equal(latest[t], depths[frame], err_msg=str(t))
    assert prefixes == [n + int(c * n * 0.25) for c in [0] + counts[:-1]]
    assert max(counts) > 0
    # the camera trunk syncs its anchor zone after each registration (8 frames: nothing evicted)
    made = [m for m, _, _ in camera]
    registered = [t for t in range(len(made)) if made[t] > ([0] + made)[t]]
    assert len(registered) >= 2
    for t, (m, seen, ids) in enumerate(camera):
        assert seen == m == len([r for r in registered if r <= t])
        np.testing.assert_array_equal(ids, _camera_zone_ids(t + 1, config.camera_head.num_iterations, registered, 3))


CAMERA = DATA.parent / "ovggt_camera"


def _camera_reference():
    """The camera trunk's fixture (``tools/make_ovggt_fixtures.py --camera-out``): ``(meta, golden,
    camera head params, CameraHeadConfig)``."""
    from xsv_jax.loading.params import state_dict_to_params
    from xsv_jax.model.config import CameraHeadConfig

    meta = json.loads((CAMERA / "meta.json").read_text())
    with np.load(CAMERA / "golden.npz") as g:
        golden = {k: g[k] for k in g.files}
    with np.load(CAMERA / "weights.npz") as w:
        params, report = state_dict_to_params({k: w[k] for k in w.files})
    assert not report["missing"] and not report["unexpected"], report
    arch = meta["architecture"]
    cfg = CameraHeadConfig(
        dim_in=arch["dim_in"],
        trunk_depth=arch["trunk_depth"],
        num_heads=arch["num_heads"],
        mlp_ratio=arch["mlp_ratio"],
        num_iterations=meta["num_iterations"],
    )
    return meta, golden, jax.tree.map(jnp.asarray, params["camera_head"]), cfg


def _camera_stream(meta, golden, params, cfg, quant_mode=None, bits=4):
    """The library's camera head on the fixture's camera tokens, frame by frame, with the global
    layers' fixed-interval registrations (``frame // anchor_interval``) handed over as the stream
    hands them: per frame the budgets, per iteration the trunk caches' lengths and ids, the caches
    after the anchor sync, the per-iteration poses ``[iterations, 9]``."""
    from xsv_jax.model.heads.camera import camera_stream

    cache = xsv_jax.CacheConfig(
        policy="ovggt",
        max_tokens=64,
        quant=quant_mode,
        bits=bits,
        group_size=16,
        record_ids=True,
        policy_options=(
            ("camera_budget", meta["camera_budget"]),
            ("anchor_interval", meta["anchor_interval"]),
            ("max_anchors", meta["max_anchors"]),
        ),
    )
    kv = kvcache.init_kv_cache(
        cache,
        layers=cfg.trunk_depth,
        batch=1,
        heads=cfg.num_heads,
        head_dim=cfg.head_dim,
        tokens_per_call=1,
        trunk_iterations=cfg.num_iterations,
    )

    def trace(caches):
        return jnp.stack([layer.ids[0] for layer in caches]), jnp.stack([layer.length for layer in caches])

    @jax.jit
    def frame(kv, token, index):
        registrations = index // meta["anchor_interval"]
        kv = kvcache.begin_frame(kv, registrations)
        budgets = jnp.stack([layer.policy_state.budget for layer in kv])
        poses, kv, (ids, lengths) = camera_stream(params, token[None, None], cfg, kv, index, trace=trace)
        kv = kvcache.sync_anchors(kv, registrations)
        return kv, budgets, poses[:, 0, 0], ids, lengths

    for f, token in enumerate(golden["tokens"]):
        kv, budgets, poses, ids, lengths = frame(kv, jnp.asarray(token), jnp.int32(f))
        yield f, np.asarray(budgets), kv, np.asarray(poses), np.asarray(ids), np.asarray(lengths)


def test_camera_trunk_equals_the_reference():
    """``tests/data/ovggt_camera``: the reference's ``CameraHead`` (its own trunk blocks,
    ``Attention.eviction``, ``_calculate_dynamic_budgets`` and ``sync_anchor_change``, driven as
    ``OVGGT.inference`` drives them with fixed-interval anchors every 4 frames, at most 1) on a
    4-layer, 2-head random head over 40 frames of given camera tokens, ``camera_budget=64``. The
    library's trunk caches give every layer the same budget at every frame, keep the same ids per
    head at every frame, layer and iteration and after every anchor sync, carry the same
    ``last_scores`` (within 1e-4 relative) and predict the same poses at every iteration (within
    1e-5 relative; float32 both). (The fixture's reference ranks with a ``torch.topk`` whose
    exact ties keep the lower index, as ``lax.top_k``: see the tool.)"""
    meta, golden, params, cfg = _camera_reference()
    # the fixture exercises what it claims: evictions of both rankings, budgets that move, anchor
    # syncs with and without a demotion, budgets below the anchor zone
    assert golden["evicted"].sum() >= 400 and golden["hybrid"].sum() >= 300
    assert len({tuple(b) for b in golden["budgets"].tolist()}) >= 20
    assert golden["registered"].sum() >= 8 and golden["fifo"].sum() >= 7 and (golden["budgets"][1:] < 8).any()
    worst_pose, worst_score = 0.0, 0.0
    for f, budgets, kv, poses, ids, lengths in _camera_stream(meta, golden, params, cfg):
        if f:  # (the first frame has no budget)
            np.testing.assert_array_equal(budgets, golden["budgets"][f], err_msg=f"frame {f}")
        np.testing.assert_array_equal(lengths, golden["lengths"][f], err_msg=f"frame {f}")
        for it in range(cfg.num_iterations):
            for layer in range(cfg.trunk_depth):
                n = lengths[it, layer]
                where = f"frame {f} iteration {it} layer {layer}"
                np.testing.assert_array_equal(ids[it, layer, :, :n], golden["ids"][f, it, layer, :, :n], err_msg=where)
        for layer, lc in enumerate(kv):
            n = int(lc.length)
            assert n == golden["synced_lengths"][f, layer]
            np.testing.assert_array_equal(np.asarray(lc.ids)[0, :, :n], golden["synced_ids"][f, layer, :, :n])
        scores = np.asarray([float(lc.policy_state.score) for lc in kv])
        worst_score = max(worst_score, rel_err(scores, golden["scores"][f]))
        worst_pose = max(worst_pose, rel_err(poses, golden["poses"][f]))
    assert worst_score <= 1e-4 and worst_pose <= 1e-5, (worst_score, worst_pose)


@pytest.mark.parametrize("mode,bits", [("KCVT", 4), ("KTVT", 2)])
def test_camera_trunk_on_a_storage_format(mode, bits):
    """The camera trunk's rule on quantized storage (a 64-wide trunk head: the width a format
    quantizes; the fixture's head is 32 wide, so here on a 2-head trunk of the same tokens with
    the same weights read as one 64-wide head): stored in the format, every layer within its budget, the anchor zone's
    first frame kept, poses finite."""
    meta, golden, params, cfg = _camera_reference()
    cfg = dataclasses.replace(cfg, num_heads=1)  # 64 / 1: head_dim 64
    frames = list(_camera_stream(meta, {"tokens": golden["tokens"][:10]}, params, cfg, mode, bits))
    stored = {"KCVT": quant.PerChannelQuant, "KTVT": quant.PerTokenQuant}[mode]
    _, budgets, kv, poses, ids, lengths = frames[-1]
    assert isinstance(kv[0].k, stored)
    for layer, lc in enumerate(kv):
        assert int(lc.length) <= max(int(budgets[layer]), 8)
        np.testing.assert_array_equal(np.asarray(lc.ids)[0, :, :4], [[0, 1, 2, 3]])
    assert all(np.isfinite(p).all() for _, _, _, p, _, _ in frames)


def test_camera_trunk_scores_only_the_last_iteration():
    """The reference's ``last_scores``: a trunk layer's score for the next frame's budgets is
    its eviction score at the frame's *last* iteration; an earlier iteration's eviction leaves
    it, and so does a last iteration that does not evict. The first frame evicts nothing."""
    trunk = policies.OVGGTTrunk(total_budget=8, iterations=4, max_anchors=0, layers=1)
    store = trunk.capacity(1, 0, 1).store
    k = jax.random.normal(jax.random.PRNGKey(0), (1, 2, store + 1, 8))
    evict = jax.jit(lambda state, total: trunk.evict(policies.EvictionStep(k, total, 1, store, state)))
    start = trunk.init_state(0)._replace(score=jnp.float32(0.25), budget=jnp.int32(5))
    for calls, total, evicts, scored in [
        (2, 7, False, False),
        (6, 7, True, False),
        (7, 7, True, True),
        (7, 5, False, False),
    ]:
        _, length, state = evict(start._replace(calls=jnp.int32(calls)), jnp.int32(total))
        assert (int(length) < total) == evicts, calls
        assert (float(state.score) != 0.25) == scored, calls
        assert int(state.calls) == calls + 1
