"""InfiniteVGGT's rolling memory (``policy="infinite"``) against its reference code and its rule.

Parity: ``tests/data/infinitevggt`` holds what the reference aggregator (its own eviction and
budget code, ``tools/make_family_fixtures.py``, commit in ``meta.json``) did on a 4-layer,
2-head random model over 48 frames of given patch tokens: the budget each global layer was given
at each frame, whether it evicted, the mean score the next frame's budgets read, the per-head
kept token ids and the layers' output tokens. The library, from the same weights and patches,
gives every layer the **same budgets**, keeps the **same ids** per head at every frame, and its
outputs are within 1e-5 relative (float32 both) -- over 180 evictions, with the budget vector
changing at 40 of the 47 frames after the first (17 distinct vectors).

Rule: the multi-layer NumPy oracle (``tests/oracle.py``) on random K/V, every storage format;
the single-layer rule is in the property test of ``tests/test_cache_oracle.py``.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracle
import xsv_jax
from conftest import load_family_fixture, rel_err
from xsv_jax.kvcache import cache as kvcache
from xsv_jax.kvcache import diversity, policies, quant
from xsv_jax.model.aggregator import add_special_tokens, run_layers
from xsv_jax.model.config import ModelConfig

DATA = pathlib.Path(__file__).parent / "data" / "infinitevggt"


@pytest.fixture(scope="module")
def reference():
    return load_family_fixture(DATA)


def _stream(meta, golden, params, config, cache):
    """The library on the fixture's patches, frame by frame: per frame the budgets each layer
    was given, the caches after the frame and the global layers' output tokens ``[L, N, C]``."""
    agg = config.aggregator
    n, hw = meta["tokens_per_frame"], tuple(meta["image_hw"])
    kv = kvcache.init_kv_cache(
        cache,
        layers=agg.depth,
        batch=1,
        heads=agg.num_heads,
        head_dim=agg.head_dim,
        tokens_per_call=n,
        shared_budget=True,
    )

    @jax.jit
    def frame(kv, patches, index):
        tokens = add_special_tokens(params, patches[None, None], first_frame=index[None] == 0)
        kv = kvcache.begin_frame(kv)
        budgets = jnp.stack([layer.policy_state.budget for layer in kv])
        ids = (index * n + jnp.arange(n, dtype=jnp.int32))[None]
        inter, kv = run_layers(params, tokens, config, hw, keep=range(agg.depth), global_kv=kv, cache_ids=ids)
        out = jnp.stack([inter[i][0, 0, :, agg.embed_dim :] for i in range(agg.depth)])
        return kv, budgets, out

    for f, patches in enumerate(golden["patches"]):
        kv, budgets, out = frame(kv, jnp.asarray(patches), jnp.int32(f))
        yield f, np.asarray(budgets), kv, np.asarray(out)


@pytest.mark.parametrize("budget_cap", [None, 1.25])
def test_budgets_kept_ids_and_outputs_equal_the_reference(reference, budget_cap):
    """Also with ``budget_cap=1.25`` (80 slots a layer instead of 184): the fixture's budgets
    (62-65) never reach the cap, so nothing changes but the allocation."""
    meta, golden, params, config = reference
    cache = xsv_jax.CacheConfig(
        policy="infinite", max_tokens=meta["max_tokens"], quant=None, record_ids=True, budget_cap=budget_cap
    )
    store = cache.selector.for_family(config.aggregator.depth).capacity(meta["tokens_per_frame"], 64, 1).store
    assert store == (184 if budget_cap is None else 80)
    assert cache.selector.for_family(config.aggregator.depth).total_budget == meta["total_budget"]
    # the fixture exercises what it claims: many evictions, budgets that move from frame to frame
    assert golden["evicted"].sum() >= 150
    assert len({tuple(b) for b in golden["budgets"].tolist()}) >= 10
    worst = 0.0
    for f, budgets, kv, out in _stream(meta, golden, params, config, cache):
        np.testing.assert_array_equal(budgets, golden["budgets"][f], err_msg=f"budgets at frame {f}")
        for i, layer in enumerate(kv):
            length = int(layer.length)
            assert length == golden["lengths"][f, i], (f, i)
            np.testing.assert_array_equal(
                np.asarray(layer.ids)[0, :, :length],
                golden["ids"][f, i, :, :length],
                err_msg=f"kept ids at frame {f}, layer {i}",
            )
            if golden["evicted"][f, i]:
                assert abs(float(layer.policy_state.score) - golden["scores"][f, i]) <= 1e-6, (f, i)
        worst = max(worst, rel_err(out, golden["outputs"][f]))
        assert rel_err(out, golden["outputs"][f]) < 1e-5, f
    assert worst > 0.0  # a real comparison (float32 against float32, different kernels)


def test_parity_fails_without_the_reallocation(reference, monkeypatch):
    """The comparison can fail: with every layer's budget frozen at the first frame's share
    (no reallocation), the kept ids leave the reference's."""
    meta, golden, params, config = reference
    cache = xsv_jax.CacheConfig(policy="infinite", max_tokens=meta["max_tokens"], quant=None, record_ids=True)
    monkeypatch.setattr(kvcache, "begin_frame", lambda kv: kv)
    differ = 0
    for f, _, kv, _ in _stream(meta, golden, params, config, cache):
        for i, layer in enumerate(kv):
            length = int(layer.length)
            ours = np.asarray(layer.ids)[0, :, :length]
            differ += length != golden["lengths"][f, i] or not np.array_equal(ours, golden["ids"][f, i, :, :length])
    assert differ > 0


MODES = (None, "KCVT", "KTVT", "KTVC", "KCVC")


@pytest.mark.parametrize(
    "mode,bits,straight",
    [
        (None, 4, False),
        ("KCVT", 4, False),
        pytest.param("KCVT", 4, True, marks=pytest.mark.slow),
        pytest.param("KTVT", 2, False, marks=pytest.mark.slow),
        pytest.param("KCVC", 4, False, marks=pytest.mark.slow),
    ],
)
def test_shared_budgets_equal_the_numpy_rule(mode, bits, straight):
    """Three layers sharing one budget on random K/V, every storage format: the budgets, the
    per-head kept ids and stored K / V equal the oracle's (each layer an ``oracle.ConcatCache``,
    the budgets from ``oracle.infinite_budgets`` of their last scores); outputs within 1e-5."""
    layers, b, h, n, d, frames, max_tokens = 3, 1, 2, 9, 64, 24, 30
    cfg = xsv_jax.CacheConfig(
        policy="infinite", max_tokens=max_tokens, quant=mode, bits=bits, record_ids=True, straight_through=straight
    )
    kv = kvcache.init_kv_cache(cfg, layers=layers, batch=b, heads=h, head_dim=d, tokens_per_call=n, shared_budget=True)
    qz = cfg.quantizer(d)
    flags = None if qz is None else (qz.k_format == "per_channel", qz.v_format == "per_channel")
    refs = [oracle.ConcatCache("infinite", max_tokens, 16, flags, bits, 64) for _ in range(layers)]
    rng = np.random.default_rng(5)
    scale = np.array([0.3, 1.0, 3.0])[:, None, None, None, None].astype(np.float32)
    offset = rng.standard_normal((layers, 1, h, 1, d)).astype(np.float32) * scale

    @jax.jit
    def step(kv, q, k, v, ids):
        kv = kvcache.begin_frame(kv)
        budgets = jnp.stack([layer.policy_state.budget for layer in kv])
        outs, new = [], []
        for i, layer in enumerate(kv):
            out, layer = layer.attend(q[i], k[i], v[i], ids)
            outs.append(out)
            new.append(layer)
        return tuple(new), budgets, jnp.stack(outs)

    changes = set()
    for f in range(frames):
        q = rng.standard_normal((layers, b, h, n, d)).astype(np.float32)
        k = rng.standard_normal((layers, b, h, n, d)).astype(np.float32) + offset
        v = rng.standard_normal((layers, b, h, n, d)).astype(np.float32)
        ids = np.arange(f * n, (f + 1) * n, dtype=np.int32)
        kv, budgets, outs = step(kv, q, k, v, np.broadcast_to(ids, (b, n)))
        expected = oracle.infinite_budgets([r.score for r in refs], max_tokens * layers)
        np.testing.assert_array_equal(np.asarray(budgets), expected, err_msg=f"frame {f}")
        changes.add(tuple(expected.tolist()))
        for i, (layer, ref) in enumerate(zip(kv, refs)):
            ref.budget = int(expected[i])
            ref_out = ref.call(q[i, 0], k[i, 0], v[i, 0], ids)
            assert rel_err(np.asarray(outs)[i, 0], ref_out) < 1e-5, (f, i)
            length = int(layer.length)
            assert length == ref.ids.shape[-1], (f, i)
            np.testing.assert_array_equal(np.asarray(layer.ids)[0, :, :length], ref.ids, err_msg=f"{f} {i}")
            k_st = layer.k if isinstance(layer.k, jax.Array) else quant.dequantize(layer.k)
            np.testing.assert_array_equal(np.asarray(k_st)[0, :, :length], ref.k, err_msg=f"{f} {i}")
    assert len(changes) >= 3  # the budgets moved


def test_a_budget_above_the_cap_is_cut_to_it(reference):
    """With ``budget_cap=1.0`` no layer keeps more than 64 tokens: up to the first frame whose
    budgets the cap cuts the stream is the reference's, from there on it is not (the cut layers
    keep other tokens, so the next scores and budgets move)."""
    meta, golden, params, config = reference
    cache = xsv_jax.CacheConfig(
        policy="infinite", max_tokens=meta["max_tokens"], quant=None, record_ids=True, budget_cap=1.0
    )
    lengths = np.asarray(
        [[int(layer.length) for layer in kv] for _, _, kv, _ in _stream(meta, golden, params, config, cache)]
    )
    assert lengths.max() == 64 and golden["lengths"].max() == 65
    first = int(np.argmax((golden["lengths"] > 64).any(axis=1)))  # the first cut frame
    np.testing.assert_array_equal(lengths[: first + 1], np.minimum(golden["lengths"][: first + 1], 64))
    assert (lengths[first + 1 :] != np.minimum(golden["lengths"][first + 1 :], 64)).any()
    with pytest.raises(ValueError, match="budget_cap applies to policy='infinite' only"):
        xsv_jax.CacheConfig(budget_cap=2.0)
    with pytest.raises(ValueError, match="budget_cap must be None or a number >= 1"):
        xsv_jax.CacheConfig(policy="infinite", budget_cap=0.5)


def test_capacity_holds_every_budget():
    pol = policies.InfiniteVGGT(max_tokens=100).for_family(24)
    cap = pol.capacity(40, 100, 1)
    # the most one layer can get: every other layer at score 1, this one at 0
    scores = jnp.asarray([0.0] + [1.0] * 23, jnp.float32)
    assert int(diversity.layer_budgets(scores, pol.total_budget, 0.5)[0]) <= cap.store
    assert cap.work == cap.store + 40
    with pytest.raises(ValueError, match="temperature must be positive"):
        policies.InfiniteVGGT(temperature=0.0)


def _entry_points(modes):
    """``stream_step`` and ``stream_scan`` (frame by frame) agree on each storage format, keep
    the anchor and stay bounded; a chunk of frames is refused in one line."""
    config = ModelConfig.tiny(width=128, depth=2)  # 2 heads of 64: the caches quantize
    params = xsv_jax.random_params(config, seed=0)
    hw = (28, 28)
    n = config.tokens_per_frame(hw)
    video = jax.random.uniform(jax.random.PRNGKey(1), (7, *hw, 3))
    for mode in modes:
        cache = xsv_jax.CacheConfig(policy="infinite", max_tokens=2 * n, quant=mode, record_ids=True)
        out = xsv_jax.stream_scan(params, video, config=config, cache=cache)
        assert all(np.isfinite(np.asarray(v)).all() for v in out.values())
        state = xsv_jax.init_state(config, cache, image_hw=hw)
        stored = {
            None: jax.Array,
            "KCVT": quant.PerChannelQuant,
            "KCVC": quant.PerChannelQuant,
            "KTVT": quant.PerTokenQuant,
            "KTVC": quant.PerTokenQuant,
        }[mode]
        assert isinstance(state.global_kv[0].k, stored)
        for frame in video:
            state, step_out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
        np.testing.assert_allclose(step_out["depth"][0], out["depth"][-1], rtol=1e-4, atol=1e-5)
        lengths = [int(layer.length) for layer in state.global_kv]
        assert max(lengths) <= 2 * 2 * n and min(lengths) >= n  # bounded, anchor kept
        ids = np.asarray(state.global_kv[0].ids)[0, :, : lengths[0]]
        np.testing.assert_array_equal(ids[:, :n], np.broadcast_to(np.arange(n), (2, n)))  # the anchor
    with pytest.raises(ValueError, match="one frame at a time"):
        xsv_jax.stream_chunk(
            params, xsv_jax.init_state(config, cache, image_hw=hw), video[:2], config=config, cache=cache
        )


def test_streams_from_step_and_scan_on_a_packed_cache():
    _entry_points(("KCVT",))


@pytest.mark.slow
def test_streams_from_step_and_scan_on_every_format():
    _entry_points(MODES)


def test_stream_step_compiles_once(monkeypatch):
    from conftest import count_calls
    from xsv_jax.stream import core as stream_mod

    config = ModelConfig.tiny(width=64, depth=2)
    params = xsv_jax.random_params(config, seed=0)
    hw = (28, 42)
    n = config.tokens_per_frame(hw)
    video = jax.random.uniform(jax.random.PRNGKey(2), (6, *hw, 3))
    cache = xsv_jax.CacheConfig(policy="infinite", max_tokens=2 * n)
    stream_mod.clear_programs()
    traces = count_calls(monkeypatch, stream_mod, "chunk_step")
    state = xsv_jax.init_state(config, cache, image_hw=hw)
    budgets = set()
    for frame in video:
        state, _ = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
        budgets.add(tuple(int(layer.policy_state.budget) for layer in state.global_kv))
    assert traces["n"] == 1 and len(budgets) > 1  # budgets moved, one program


def test_the_command_line_offers_it_and_streams_it_one_frame_a_step():
    import argparse
    import types

    from xsv_jax.cli import stream as cli

    action = next(a for a in cli.build_parser()._actions if a.dest == "cache_policy")
    assert "infinite" in action.choices
    recorded = types.SimpleNamespace(kind="file")
    one = cli.resolve_frames_per_step(argparse.Namespace(frames_per_step=None, cache_policy="infinite"), recorded)
    several = cli.resolve_frames_per_step(argparse.Namespace(frames_per_step=None, cache_policy="xstream"), recorded)
    assert one == 1 and several == cli.FRAMES_PER_STEP > 1
    with pytest.raises(cli.UsageError, match="one frame a step"):
        cli.resolve_frames_per_step(argparse.Namespace(frames_per_step=2, cache_policy="infinite"), recorded)


def test_xsv_stream_runs_it(tmp_path):
    """``xsv-stream --cache-policy infinite`` streams the built-in scene to the end, one frame a
    step, with its caches bounded (the summary's last cache length: layer 0's)."""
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
                "infinite",
                "--max-tokens",
                "40",
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cache"]["policy"] == "infinite" and summary["frames"] == 6
    n = summary["tokens_per_frame"]
    assert n <= summary["cache_len_last"] < 6 * n  # the anchor kept, the stream evicted
    assert summary["cache_bytes_in_use"]["global"] < summary["cache_bytes_allocated"]["global"]
