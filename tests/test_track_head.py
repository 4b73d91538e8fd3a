"""Track head: parity with the reference (streaming and batch), and unit tests of its pieces.

Streaming parity: the reference calls the track head with one frame at a time. Frame 0 and the
last frame are rebuilt here from ``intermediates.npz`` (all aggregator layers of those frames);
the last frame's query points are the fed-back track, which equals the query points (quirk 6).

Batch parity is limited by the reference itself: the tracker's flow embedding uses linear
frequencies up to ~830 rad per feature-map pixel (``1000 (d - 2) / d`` with d = 12 here), so
with random weights the 4 refinement steps amplify fp32 rounding (1e-7 relative) ~50x per
step. Multiplying every weight by ``1 + 1e-7 N(0, 1)`` moves the reference's batch tracks by
0.13-0.20 px RMSE, and ours by 0.12-0.25 px RMSE (at most 0.96 px on one coordinate) over
five perturbation seeds; ours differ from the reference by 0.14 px RMSE. The batch test
therefore holds the tracks to a multiple of that measured noise floor, with the floor itself
capped, and visibility / confidence to fixed bounds of the same origin.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import load_npz
from xsv_jax.loading.params import flatten
from xsv_jax.model.heads import track
from xsv_jax.model.heads.track import TrackHead

TOL = 1e-5  # relative, fp32


def _rmse(a, b) -> float:
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return float(np.sqrt(np.mean(d**2)))


def _mae(a, b) -> float:
    return float(np.mean(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def _maxabs(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def tiny(tiny_model):
    cfg, params, _, _ = tiny_model
    inputs = load_npz("inputs.npz")
    return dict(
        cfg=cfg,
        params=params,
        inputs=inputs,
        image_hw=tuple(int(x) for x in inputs["images"].shape[2:4]),
        patch_start_idx=cfg.aggregator.patch_start_idx,
    )


@pytest.fixture(scope="module")
def stream_outputs(tiny):
    """Track head on frame 0 and on the last frame, each a one-frame call (B=2, S=1), one jit."""
    inter = load_npz("intermediates.npz")
    # [L, T, 2C] per frame -> per layer [B=2, S=1, T, 2C]
    stacked = np.stack([inter["agg_tokens_f0"], inter["agg_tokens_flast"]], axis=1)[:, :, None]
    tokens = [jnp.asarray(t) for t in stacked]
    q = tiny["inputs"]["query_points"].astype(np.float32)
    queries = jnp.asarray(np.stack([q, q]))  # streaming feeds back the track == the queries
    head = TrackHead(tiny["cfg"].track_head)
    fn = jax.jit(lambda p, t, qp: head.apply({"params": p}, t, tiny["image_hw"], tiny["patch_start_idx"], qp))
    preds, vis, conf = fn(tiny["params"]["track_head"], tokens, queries)
    return dict(preds=preds, vis=vis, conf=conf, queries=queries)


# ----------------------------------------------------------------------------- parity


def test_stream_track_parity(stream_outputs):
    ref = load_npz("streamvggt_stream.npz")
    out = stream_outputs
    for b, frame in enumerate((0, -1)):
        tr = np.asarray(out["preds"][-1])[b, 0]
        vis = np.asarray(out["vis"])[b, 0]
        conf = np.asarray(out["conf"])[b, 0]
        assert _rmse(tr, ref["track"][frame]) <= TOL * np.abs(ref["track"][frame]).max()
        for name, ours in (("track_vis", vis), ("track_conf", conf)):
            r = ref[name][frame]
            scale = np.abs(r).max()
            assert _mae(ours, r) <= TOL * scale, (frame, name, _mae(ours, r))
            assert _maxabs(ours, r) <= TOL * scale, (frame, name, _maxabs(ours, r))


def test_stream_track_is_query(stream_outputs):
    """Quirk 6: with one frame the frame-0 reset makes every iteration's track the query."""
    for p in stream_outputs["preds"]:
        np.testing.assert_array_equal(np.asarray(p)[:, 0], np.asarray(stream_outputs["queries"]))


def test_output_shapes_and_dtypes(tiny, stream_outputs):
    cfg = tiny["cfg"].track_head
    n = tiny["inputs"]["query_points"].shape[0]
    assert len(stream_outputs["preds"]) == cfg.iters
    chex.assert_shape(list(stream_outputs["preds"]), (2, 1, n, 2))
    chex.assert_shape([stream_outputs["vis"], stream_outputs["conf"]], (2, 1, n))
    chex.assert_type(list(stream_outputs["preds"]) + [stream_outputs["vis"], stream_outputs["conf"]], jnp.float32)
    chex.assert_tree_all_finite(stream_outputs)


def test_params_tree_matches_checkpoint(tiny):
    """init (through the layer-stacking map) builds exactly the checkpoint's track_head tree."""
    cfg = tiny["cfg"]
    s, t = 2, cfg.tokens_per_frame(tiny["image_hw"])
    tokens = [jax.ShapeDtypeStruct((1, s, t, cfg.track_head.dim_in), jnp.float32) for _ in range(cfg.aggregator.depth)]
    q = jax.ShapeDtypeStruct((1, 3, 2), jnp.float32)
    head = TrackHead(cfg.track_head)
    shapes = jax.eval_shape(
        lambda k, tk, qp: head.init(k, tk, tiny["image_hw"], tiny["patch_start_idx"], qp), jax.random.key(0), tokens, q
    )["params"]
    ours = {k: v.shape for k, v in flatten(shapes).items()}
    theirs = {k: v.shape for k, v in flatten(tiny["params"]["track_head"]).items()}
    assert ours == theirs


# Batch-mode bounds. The track's noise floor is measured (see the module docstring); these caps
# keep a chaotic implementation from widening its own tolerance.
FLOOR_RMSE_CAP = 0.3  # px: the reference's own perturbation moves its tracks 0.13-0.20 px RMSE
FLOOR_MAX_CAP = 1.2  # px: errors grow along the sequence; the worst coordinate is 3.5-4.6x the
#                       RMSE in every probe (0.43-0.96 px over five seeds)
# Visibility and confidence (sigmoids, 0.63-0.70 and 0.16-0.18 in the fixture) follow the
# tracks' noise through the correlation features; the 1e-7 weight probe moves them by at most
# 4.5e-3 / 3.3e-3 RMSE and 1.7e-2 / 1.3e-2 on one point over five seeds. The bounds sit just
# above that spread, and below the error of predicting the fixture's mean (RMSE 1.7e-2 / 4.7e-3).
VIS_CONF_BOUNDS = {"vis": (6e-3, 2e-2), "track_conf": (4e-3, 1.5e-2)}  # (RMSE, max |error|)


def test_batch_track_parity(tiny):
    """All frames at once (``xsv_jax.forward``) vs ``streamvggt_batch.npz``, at the noise floor.

    The track's noise floor is measured: the same forward with every weight multiplied by
    ``1 + 1e-7 N(0, 1)`` (the fixtures' own sensitivity probe), capped at ``FLOOR_*_CAP``. Our
    error must be within 4x that floor; a real bug moves the tracks by pixels in every
    iteration. Visibility and confidence are held to the fixed ``VIS_CONF_BOUNDS``.
    """
    import xsv_jax

    ref = load_npz("streamvggt_batch.npz")
    cfg, params = tiny["cfg"], tiny["params"]
    video = tiny["inputs"]["images"].transpose(0, 2, 3, 1)
    q = tiny["inputs"]["query_points"]
    out = xsv_jax.forward(params, video, config=cfg, query_points=q)
    rng = np.random.default_rng(0)
    noisy = jax.tree_util.tree_map(lambda w: (w * (1 + 1e-7 * rng.standard_normal(w.shape))).astype(w.dtype), params)
    out_noisy = xsv_jax.forward(noisy, video, config=cfg, query_points=q)

    np.testing.assert_array_equal(np.asarray(out["track"])[0], q.astype(np.float32))
    ours, r, floor = np.asarray(out["track"]), ref["track"], np.asarray(out_noisy["track"])
    chex.assert_equal_shape([ours, r])
    for metric, cap in ((_rmse, FLOOR_RMSE_CAP), (_maxabs, FLOOR_MAX_CAP)):
        err, noise = metric(ours, r), metric(floor, ours)
        assert noise <= cap, (metric.__name__, "noise floor", noise)
        assert err <= 4 * noise, (metric.__name__, err, noise)
    for ours_key, ref_key in (("vis", "track_vis"), ("track_conf", "track_conf")):
        ours, r = np.asarray(out[ours_key]), ref[ref_key]
        chex.assert_equal_shape([ours, r])
        rmse_bound, max_bound = VIS_CONF_BOUNDS[ours_key]
        assert _rmse(ours, r) <= rmse_bound, (ours_key, _rmse(ours, r))
        assert _maxabs(ours, r) <= max_bound, (ours_key, _maxabs(ours, r))


def test_query_points_shape_error(tiny):
    cfg = tiny["cfg"]
    t = cfg.tokens_per_frame(tiny["image_hw"])
    tokens = [jnp.zeros((1, 1, t, cfg.track_head.dim_in))] * cfg.aggregator.depth
    head = TrackHead(cfg.track_head)
    for bad in (jnp.zeros((8, 2)), jnp.zeros((1, 8, 3)), jnp.zeros((2, 8, 2))):
        with pytest.raises(ValueError, match="query_points must have shape"):
            head.apply({"params": tiny["params"]["track_head"]}, tokens, tiny["image_hw"], tiny["patch_start_idx"], bad)


# ----------------------------------------------------------------------------- pieces


IMG = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], np.float32)[None, :, :, None]  # [1, 2, 3, 1]
# (x, y) -> (border, zeros), worked by hand with align_corners=True pixel centres.
HAND = [
    ((0.5, 0.5), 2.0, 2.0),  # mean of the four pixels
    ((2.0, 1.0), 5.0, 5.0),  # exactly a pixel
    ((-0.5, 1.0), 3.0, 1.5),  # half outside on the left: border clamps, zeros halves
    ((2.5, 0.25), 2.75, 1.375),  # right edge, 1/4 down: 2*0.75 + 5*0.25 (zeros: times 1/2)
    ((1.0, -3.0), 1.0, 0.0),  # far above
]


@pytest.mark.parametrize("padding,col", [("border", 1), ("zeros", 2)])
def test_bilinear_sample_hand_example(padding, col):
    pts = np.array([h[0] for h in HAND], np.float32)[None]
    want = np.array([h[col] for h in HAND], np.float32)
    got = np.asarray(track.bilinear_sample(jnp.asarray(IMG), jnp.asarray(pts), padding))
    chex.assert_shape(got, (1, len(HAND), 1))
    np.testing.assert_allclose(got[0, :, 0], want, rtol=0, atol=1e-6)


def test_bilinear_sample_size_one_axis():
    """grid_sample(align_corners=True) maps every coordinate of a size-1 axis to 0."""
    img = jnp.asarray(np.array([0.0, 1.0, 2.0], np.float32)[None, None, :, None])  # [1, 1, 3, 1]
    for padding in ("border", "zeros"):
        got = track.bilinear_sample(img, jnp.asarray([[[1.5, 0.7]]]), padding)
        np.testing.assert_allclose(np.asarray(got).ravel(), [1.5], atol=1e-6)


def test_bilinear_sample_bad_args():
    with pytest.raises(ValueError, match="padding"):
        track.bilinear_sample(jnp.zeros((1, 2, 2, 1)), jnp.zeros((1, 1, 2)), "reflection")
    with pytest.raises(ValueError, match="expected image"):
        track.bilinear_sample(jnp.zeros((2, 2, 1)), jnp.zeros((1, 1, 2)))


def test_avg_pool_and_pyramid_shapes():
    x = jnp.arange(25, dtype=jnp.float32).reshape(1, 5, 5, 1)
    np.testing.assert_allclose(np.asarray(track.avg_pool2x2(x))[0, :, :, 0], [[3.0, 5.0], [13.0, 15.0]])
    fmaps = jnp.zeros((1, 2, 28, 42, 5))
    pyr = track.corr_pyramid(fmaps, 4)
    assert [p.shape for p in pyr] == [(1, 2, 28, 42, 5), (1, 2, 14, 21, 5), (1, 2, 7, 10, 5), (1, 2, 3, 5, 5)]
    with pytest.raises(ValueError, match="too small"):
        track.corr_pyramid(jnp.zeros((1, 1, 4, 4, 1)), 4)


def test_corr_sample_offsets_and_shape():
    """A ramp in x with unit targets: the first lookup-grid axis moves x (reference order)."""
    h, w, r = 12, 16, 2
    ramp = np.broadcast_to(np.arange(w, dtype=np.float32), (h, w))[None, None, :, :, None]  # [1,1,H,W,1]
    pyr = track.corr_pyramid(jnp.asarray(ramp), 2)
    targets = jnp.ones((1, 1, 1, 1))
    coords = jnp.asarray([[[[6.25, 5.0]]]])
    got = np.asarray(track.corr_sample(pyr, targets, coords, r))
    chex.assert_shape(got, (1, 1, 1, 2 * (2 * r + 1) ** 2))
    lvl0 = got[0, 0, 0, : (2 * r + 1) ** 2].reshape(2 * r + 1, 2 * r + 1)
    want = 6.25 + np.arange(-r, r + 1)[:, None] + np.zeros((1, 2 * r + 1))
    np.testing.assert_allclose(lvl0, want, atol=1e-5)
    # level 1: pooled ramp is 2*j + 0.5 at x = j; sampled at 6.25 / 2 + offset
    lvl1 = got[0, 0, 0, (2 * r + 1) ** 2 :].reshape(2 * r + 1, 2 * r + 1)
    np.testing.assert_allclose(lvl1[:, 0], 2 * (3.125 + np.arange(-r, r + 1)) + 0.5, atol=1e-5)


def test_sincos_pos_embed_and_flow_embedding():
    d = 12
    pe = track.sincos_pos_embed_2d(d, (3, 5))
    assert pe.shape == (3, 5, d) and pe.dtype == np.float32
    omega = 1.0 / 10000 ** (np.arange(d // 4) / (d / 4))
    x, y = 4, 2
    want = np.concatenate([np.sin(x * omega), np.cos(x * omega), np.sin(y * omega), np.cos(y * omega)])
    np.testing.assert_allclose(pe[y, x], want, atol=1e-7)
    fe = np.asarray(track.flow_embedding(jnp.zeros((2, 3, 2)), 6))
    assert fe.shape == (2, 3, 12)
    np.testing.assert_array_equal(fe[0, 0], [0, 1, 0, 1, 0, 1] * 2)
    fe = np.asarray(track.flow_embedding(jnp.asarray([[0.01, 0.0]]), 4))
    freqs = np.arange(0, 4, 2) * (1000.0 / 4)
    np.testing.assert_allclose(fe[0, :4], np.stack([np.sin(0.01 * freqs), np.cos(0.01 * freqs)], -1).ravel(), atol=1e-6)
