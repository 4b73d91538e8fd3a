"""Parity with the PyTorch reference on the tiny random-weight model (fp32, CPU).

Bound: max|ours - ref| / max|ref| <= 1e-5 per output. The computation is the same as the
reference's, so only float32 rounding (summation order of matmuls, convs and softmax)
separates the two; measured figures are ~1e-6 (see the README's parity table).
"""

import jax
import numpy as np
import pytest

import xsv_jax
from conftest import load_npz, rel_err
from xsv_jax.model.aggregator import frame_positions
from xsv_jax.model.dino import dino_forward, interpolate_pos_embed

OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
BOUND = 1e-5


@pytest.fixture(scope="module")
def stream_out(tiny_model):
    config, params, images, queries = tiny_model
    return xsv_jax.stream_scan(
        params, images, config=config, cache=xsv_jax.CacheConfig(policy="unbounded"), query_points=queries
    )


@pytest.fixture(scope="module")
def batch_out(tiny_model):
    config, params, images, _ = tiny_model
    return xsv_jax.forward(params, images, config=config, causal=True, return_intermediates=True)


@pytest.mark.parametrize("name", OUTPUTS)
def test_stream_unbounded_matches_streamvggt(stream_out, name):
    ref = load_npz("streamvggt_stream.npz")[name]
    assert stream_out[name].shape == ref.shape
    assert rel_err(stream_out[name], ref) <= BOUND


def test_stream_tracks_match_streamvggt(stream_out):
    """Streaming tracks (the reference feeds each frame's track back as the next query)."""
    ref = load_npz("streamvggt_stream.npz")
    np.testing.assert_allclose(stream_out["track"], ref["track"], rtol=0, atol=1e-5 * np.abs(ref["track"]).max())
    assert rel_err(stream_out["vis"], ref["track_vis"]) <= BOUND
    assert rel_err(stream_out["track_conf"], ref["track_conf"]) <= BOUND


@pytest.mark.parametrize("name", OUTPUTS)
def test_batch_causal_matches_streamvggt_forward(batch_out, name):
    ref = load_npz("streamvggt_batch.npz")[name]
    assert batch_out[name].shape == ref.shape
    assert rel_err(batch_out[name], ref) <= BOUND


def test_stream_equals_batch_for_dense_outputs(stream_out, batch_out):
    # Under the frame-causal mask frame s never sees later frames, so caching is exact; the
    # reference itself shows ~1e-6 between its two paths.
    for name in ("depth", "depth_conf", "world_points", "world_points_conf"):
        assert rel_err(stream_out[name], batch_out[name]) <= 1e-5, name


def test_stream_pose_differs_from_batch_as_in_reference(stream_out, batch_out):
    # The camera trunk's streaming cache gains one token per iteration, batch attends per
    # iteration: the reference's poses differ by O(0.1) already at frame 0.
    ref_gap = np.abs(load_npz("streamvggt_stream.npz")["pose_enc"] - load_npz("streamvggt_batch.npz")["pose_enc"])
    ours_gap = np.abs(np.asarray(stream_out["pose_enc"]) - np.asarray(batch_out["pose_enc"]))
    assert ref_gap.max() > 1e-2
    np.testing.assert_allclose(ours_gap, ref_gap, atol=1e-5)


def test_pos_embed_interpolation(tiny_model):
    config, params, images, _ = tiny_model
    ref = load_npz("intermediates.npz")["dino_interp_pos_embed"]
    p = config.patch_size
    ours = interpolate_pos_embed(
        params["aggregator"]["patch_embed"]["pos_embed"], (images.shape[1] // p, images.shape[2] // p)
    )[0]
    assert rel_err(ours, ref) <= 1e-6


def test_dino_patch_tokens(tiny_model):
    config, params, images, _ = tiny_model
    inter = load_npz("intermediates.npz")
    x = (images[[0, -1]] - xsv_jax.model.aggregator.IMAGENET_MEAN) / xsv_jax.model.aggregator.IMAGENET_STD
    # (jitted: op by op, every primitive of the ViT would compile on its own)
    ours = jax.jit(dino_forward, static_argnames=("cfg",))(
        params["aggregator"]["patch_embed"], x, cfg=config.patch_embed
    )
    assert rel_err(ours[0], inter["patch_tokens_f0"]) <= BOUND
    assert rel_err(ours[1], inter["patch_tokens_flast"]) <= BOUND


def test_aggregator_intermediates_every_layer(batch_out):
    inter = load_npz("intermediates.npz")
    ours = np.asarray(batch_out["intermediates"])  # [depth, S, N, 2C]
    for frame, name in ((0, "agg_tokens_f0"), (-1, "agg_tokens_flast")):
        ref = inter[name]
        assert ours[:, frame].shape == ref.shape
        for layer in range(ref.shape[0]):
            assert rel_err(ours[layer, frame], ref[layer]) <= BOUND, (name, layer)


def test_camera_iterations_streaming(tiny_model):
    """Every refinement iteration of frame 0, from the reference's own layer-(depth-1) tokens."""
    import jax.numpy as jnp

    from xsv_jax.kvcache import cache as kvcache
    from xsv_jax.model.heads.camera import camera_stream

    config, params, _, _ = tiny_model
    inter = load_npz("intermediates.npz")
    cam = config.camera_head
    cc = xsv_jax.CacheConfig(policy="unbounded")
    kv = kvcache.init_kv_cache(
        cc,
        layers=cam.trunk_depth,
        batch=1,
        heads=cam.num_heads,
        head_dim=cam.head_dim,
        tokens_per_call=1,
        max_calls=cam.num_iterations,
    )
    tokens = jnp.asarray(inter["agg_tokens_f0"][-1][None, None, 0])  # [B=1, S=1, 2C]
    poses, kv = camera_stream(params["camera_head"], tokens, cam, kv, jnp.int32(0))
    ours = np.stack([np.asarray(p)[0, 0] for p in poses])
    assert rel_err(ours, inter["pose_enc_iters_f0"]) <= BOUND
    assert [int(layer.length) for layer in kv] == [cam.num_iterations] * cam.trunk_depth  # a token per iteration


def test_frame_positions_layout(tiny_model):
    config, _, images, _ = tiny_model
    pos = frame_positions(config, images.shape[1:3])
    assert (pos[:5] == 0).all()
    columns = images.shape[2] // config.patch_size
    assert tuple(pos[5]) == (1, 1) and tuple(pos[5 + columns]) == (2, 1)  # row-major, +1 offsets


def test_utils_parity():
    from xsv_jax.geometry import pose_encoding_to_extri_intri

    u = load_npz("utils.npz")
    h, w = load_npz("streamvggt_stream.npz")["depth"].shape[1:3]
    extr, intr = pose_encoding_to_extri_intri(u["pose_enc"], (h, w))
    assert rel_err(extr, u["extrinsic"]) <= 1e-6
    assert rel_err(intr, u["intrinsic"]) <= 1e-6
