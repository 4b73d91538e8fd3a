"""Streaming mechanics on a small random model (no fixtures needed): shapes, one trace,
fixed-shape state, bounded memory, clear errors."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import xsv_jax
from conftest import count_calls, jaxpr_eqns, rel_err
from xsv_jax.model.config import AggregatorConfig, ModelConfig
from xsv_jax.stream import core as stream_mod

HW = (28, 42)  # a 2x3 patch grid


def small_config() -> ModelConfig:
    # 1 head of 64 in a 2-layer aggregator: the default xstream cache quantizes as in the real model
    return ModelConfig.tiny(width=64, depth=2)


def small_model():
    """(config, params, video [12, H, W, 3]) of the streaming tests (test_stream_programs.py too)."""
    config = small_config()
    params = xsv_jax.random_params(config, seed=0)  # NumPy draws: no compiled flax init
    video = jax.random.uniform(jax.random.PRNGKey(1), (12, *HW, 3))
    return config, params, video


@pytest.fixture(scope="module")
def model():
    return small_model()


def test_stream_scan_output_shapes(model):
    """The outputs' shapes and dtypes, from ``stream_scan`` traced (``eval_shape``: the property
    is structural, so nothing compiles). Their values (finite, ``cache_len`` by the rule, equal
    to ``forward(causal=True)``) are test_config_space.py's oracles."""
    config, params, video = model
    out = jax.eval_shape(
        lambda p, v: xsv_jax.stream_scan(p, v, config=config, cache=xsv_jax.CacheConfig(policy="unbounded")),
        params,
        video[:3],
    )
    s, (h, w) = 3, HW
    chex.assert_shape(out["pose_enc"], (s, 9))
    chex.assert_shape(out["depth"], (s, h, w, 1))
    chex.assert_shape([out["depth_conf"], out["world_points_conf"]], (s, h, w))
    chex.assert_shape(out["world_points"], (s, h, w, 3))
    chex.assert_type([out["pose_enc"], out["depth"], out["world_points"]], jnp.float32)
    chex.assert_shape([out["cache_len"], out["frame_valid"]], (s,))
    chex.assert_type([out["cache_len"], out["frame_valid"]], [jnp.int32, jnp.bool_])


def test_batched_video_has_leading_batch(model):
    config, params, video = model
    batched = jnp.stack([video[:3], video[3:6]])
    out = xsv_jax.stream_scan(params, batched, config=config, cache=xsv_jax.CacheConfig(policy="unbounded"))
    chex.assert_shape(out["depth"], (2, 3, *HW, 1))
    single = xsv_jax.stream_scan(params, video[3:6], config=config, cache=xsv_jax.CacheConfig(policy="unbounded"))
    np.testing.assert_allclose(out["depth"][1], single["depth"], rtol=1e-5)


def test_forward_shapes_both_modes(model):
    config, params, video = model
    for causal in (True, False):
        out = xsv_jax.forward(params, video[:3], config=config, causal=causal)
        chex.assert_shape(out["pose_enc"], (3, 9))
        chex.assert_shape(out["world_points"], (3, *HW, 3))
        chex.assert_tree_all_finite(out)


def test_offline_forward_sees_future_frames(model):
    """``forward(causal=False)``: an earlier frame's outputs change with a later frame. (That
    ``causal=True`` does not see them follows from test_config_space.py: it equals the stream,
    whose frame ``t`` is computed before frame ``t + 1`` arrives.)"""
    config, params, video = model
    offline = xsv_jax.forward(params, video[:3], config=config, causal=False)
    changed = xsv_jax.forward(params, video[:3].at[2].set(0.5), config=config, causal=False)
    for name in ("depth", "world_points", "pose_enc"):
        assert not np.allclose(changed[name][0], offline[name][0]), name


@pytest.mark.parametrize(
    "cache",
    [
        xsv_jax.CacheConfig(policy="unbounded"),
        xsv_jax.CacheConfig(max_tokens=20, pool_size=4),
        xsv_jax.CacheConfig(policy="sliding_window", max_tokens=20),
        xsv_jax.CacheConfig(max_tokens=20, quant=None),
    ],
)
def test_stream_step_state_is_fixed_shape(model, cache):
    """``stream_step``'s program maps a state to a state of the same tree, shapes and dtypes, so
    (the same program for the same input) every later step does too: the state never grows.
    Traced only (``eval_shape``: the property is structural); the frame counter and the cache
    length as they run are test_config_space.py's and test_stream_step_compiles_once_over_a_loop's."""
    config, params, video = model
    state = xsv_jax.init_state(config, cache, image_hw=HW, max_frames=5)
    present = jnp.ones((1,), bool)
    new, out = jax.eval_shape(
        lambda p, s, f: stream_mod._chunk_jit(p, s, f[None, None], present, config=config, skip_nonfinite=True),
        params,
        state,
        video[0],
    )
    assert jax.tree.structure(new) == jax.tree.structure(state)
    assert jax.tree.map(lambda x: (x.shape, x.dtype), new) == jax.tree.map(lambda x: (x.shape, x.dtype), state)
    chex.assert_shape(out["depth"], (1, 1, *HW, 1))


def test_stream_step_matches_stream_scan(model):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    scanned = xsv_jax.stream_scan(params, video[:6], config=config, cache=cache)
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    for t in range(6):
        state, out = xsv_jax.stream_step(params, state, video[t], config=config, cache=cache)
        np.testing.assert_allclose(out["depth"][0], scanned["depth"][t], rtol=2e-5)
        np.testing.assert_allclose(out["pose_enc"][0], scanned["pose_enc"][t], rtol=2e-5, atol=1e-6)


@pytest.mark.parametrize(
    "cache", [xsv_jax.CacheConfig(policy="unbounded"), xsv_jax.CacheConfig(max_tokens=20, pool_size=4)]
)  # prune + INT4
def test_stream_scan_in_chunks_equals_frame_by_frame(model, cache):
    config, params, video = model
    # 6 frames in chunks of 4: one full chunk and one padded with 2 copies of the last frame
    by_frame, state1 = xsv_jax.stream_scan(params, video[:6], config=config, cache=cache, chunk=1, return_state=True)
    chunked, state4 = xsv_jax.stream_scan(params, video[:6], config=config, cache=cache, chunk=4, return_state=True)
    assert set(chunked) == set(by_frame)
    for name, want in by_frame.items():
        chex.assert_equal_shape([chunked[name], want])
        # fp32, same computation; the batched DINO / DPT GEMMs may sum in another order
        assert rel_err(np.asarray(chunked[name]), np.asarray(want)) <= 1e-5, name
    np.testing.assert_array_equal(chunked["cache_len"], by_frame["cache_len"])
    # the padding frames left the state as the last real frame did
    assert int(state4.frame) == int(state1.frame) == 6
    for got, want in zip(state4.global_kv + state4.camera_kv, state1.global_kv + state1.camera_kv):
        length = int(want.length)
        assert int(got.length) == length
        for a, b in zip(jax.tree.leaves((got.k, got.v)), jax.tree.leaves((want.k, want.v))):
            a, b = np.asarray(a), np.asarray(b)
            if cache.bounded:
                assert np.array_equal(a, b) if a.dtype.kind in "iu" else rel_err(a, b) <= 1e-5
            else:  # capacity rounded up to whole chunks: the prefix
                assert rel_err(a[:, :, :length], b[:, :, :length]) <= 1e-5


def test_stream_scan_embeds_a_chunk_of_frames_at_once(model):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)

    def patch_embed_batches(chunk):
        """Leading sizes of the patch-embedding convolutions' inputs (the convolutions of RGB
        input) in the traced scan."""
        jaxpr = jax.make_jaxpr(lambda p, v: stream_mod.scan_frames(p, v, None, config, cache, chunk=chunk))(
            params, video[None, :6]
        )
        return [
            eqn.invars[0].aval.shape[0]
            for eqn in jaxpr_eqns(jaxpr.jaxpr)
            if eqn.primitive.name == "conv_general_dilated" and eqn.invars[0].aval.shape[-1] == 3
        ]

    assert patch_embed_batches(4) == [4] and patch_embed_batches(1) == [1]
    assert patch_embed_batches(8) == [6]  # a chunk never exceeds the video


def test_bad_inputs_give_clear_errors(model):
    config, params, video = model
    cache = xsv_jax.CacheConfig(policy="unbounded")
    with pytest.raises(ValueError, match="multiple"):
        xsv_jax.stream_scan(params, jnp.zeros((2, 30, 42, 3)), config=config, cache=cache)
    with pytest.raises(ValueError, match="3"):
        xsv_jax.stream_scan(params, jnp.zeros((2, 28, 42, 4)), config=config, cache=cache)
    with pytest.raises(ValueError):
        xsv_jax.stream_scan(params, jnp.zeros((28, 42, 3)), config=config, cache=cache)
    with pytest.raises(TypeError, match="float"):
        xsv_jax.stream_scan(params, np.zeros((2, 28, 42, 3), np.uint8), config=config, cache=cache)
    for chunk in (0, 2.5, True):
        with pytest.raises(ValueError, match="chunk"):
            xsv_jax.stream_scan(params, video[:2], config=config, cache=cache, chunk=chunk)
    state = xsv_jax.init_state(config, cache, image_hw=HW, max_frames=3)
    with pytest.raises(ValueError, match="frame size changed"):
        xsv_jax.stream_step(params, state, jnp.zeros((42, 42, 3)), config=config, cache=cache)


def test_bad_configs_give_clear_errors():
    with pytest.raises(ValueError, match="divisible"):
        AggregatorConfig(embed_dim=100, num_heads=3).validate()
    with pytest.raises(ValueError, match="divisible"):
        dataclasses.replace(small_config(), aggregator=AggregatorConfig(embed_dim=30, num_heads=4))
    with pytest.raises(ValueError, match="policy"):
        xsv_jax.CacheConfig(policy="lru")
    with pytest.raises(ValueError, match="quantization mode"):
        xsv_jax.CacheConfig(quant="K4V4")
    with pytest.raises(ValueError, match="bits"):
        xsv_jax.CacheConfig(bits=3)
    with pytest.raises(ValueError, match="below one frame"):
        xsv_jax.init_state(small_config(), xsv_jax.CacheConfig(max_tokens=5), image_hw=HW)
    with pytest.raises(ValueError, match="does not divide head_dim"):
        xsv_jax.init_state(ModelConfig(), xsv_jax.CacheConfig(quant="KTVT", group_size=48), image_hw=(28, 28))
    with pytest.raises(ValueError, match="max_frames"):
        xsv_jax.init_state(small_config(), xsv_jax.CacheConfig(policy="unbounded"), image_hw=HW)


@pytest.mark.parametrize(
    "cache",
    [xsv_jax.CacheConfig(policy="unbounded"), xsv_jax.CacheConfig(max_tokens=20, pool_size=4)],
    ids=["unbounded", "xstream_int4"],
)
@pytest.mark.parametrize("bad_frame", [3, 1], ids=["nan_pixel_ends_a_chunk", "overflow_inside_a_chunk"])
def test_nonfinite_frame_is_skipped_and_later_frames_equal_a_run_without_it(model, cache, bad_frame):
    config, params, video = model
    clip = video[:6]
    if bad_frame == 3:
        bad = clip.at[3, 5, 7, 1].set(jnp.nan)  # one NaN pixel in frame 3
    else:
        # finite pixels whose tokens overflow, in frame 1 of the first chunk of 4: frames 2 and 3
        # attend over it in the same chunk, so the chunk must be run again without it
        bad = clip.at[1].set(3e38)
    out = xsv_jax.stream_scan(params, bad, config=config, cache=cache)
    # the clip without the bad frame, padded back to 6 frames with a copy of its last frame: the
    # same program as ``out`` (one compilation); a stream is causal, so its first 5 frames are
    # those of a 5-frame run
    clean = xsv_jax.stream_scan(
        params, jnp.delete(clip, bad_frame, axis=0)[jnp.array([0, 1, 2, 3, 4, 4])], config=config, cache=cache
    )
    clean = {k: np.asarray(v)[:5] for k, v in clean.items()}
    assert np.asarray(out["frame_valid"]).tolist() == [t != bad_frame for t in range(6)]
    kept = [t for t in range(6) if t != bad_frame]
    for name in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert np.isfinite(np.asarray(out[name])[kept]).all(), name
        assert rel_err(np.asarray(out[name])[kept], clean[name]) <= 1e-6, name
    np.testing.assert_array_equal(np.asarray(out["cache_len"])[kept], clean["cache_len"])
    # without the guard the NaN enters the cache and every later frame is lost
    poisoned = xsv_jax.stream_scan(params, bad, config=config, cache=cache, skip_nonfinite=False)
    assert np.isnan(np.asarray(poisoned["depth"])[5]).all()


def test_stream_chunk_takes_frames_as_stream_step_and_padding_leaves_the_state(model, monkeypatch):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)  # prune + INT4
    scanned = xsv_jax.stream_scan(params, video[:6], config=config, cache=cache, chunk=4)
    traces = count_calls(monkeypatch, stream_mod, "chunk_step")  # called once per trace
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    # 6 frames as a full chunk and one of 2 frames padded with copies of the last
    state, first = xsv_jax.stream_chunk(params, state, video[None, :4], config=config, cache=cache)
    padded = jnp.concatenate([video[4:6], jnp.broadcast_to(video[5:6], (2, *HW, 3))])
    state, last = xsv_jax.stream_chunk(
        params, state, padded[None], present=np.array([True, True, False, False]), config=config, cache=cache
    )
    assert traces["n"] == 1  # another mask, the same program
    chex.assert_shape(first["pose_enc"], (1, 4, 9))  # [B, c, 9] for batched frames
    np.testing.assert_array_equal(last["frame_valid"], [True, True, False, False])
    assert int(state.frame) == 6  # the padding frames were not stored
    chunked = {
        k: np.concatenate([np.asarray(first[k][0]), np.asarray(last[k][0])[:2]])
        for k in ("pose_enc", "depth", "world_points")
    }
    for name, got in chunked.items():
        # the scan's chunk body is this program, run inside a lax.scan
        assert rel_err(got, np.asarray(scanned[name])) <= 1e-5, name
    np.testing.assert_array_equal(np.concatenate([first["cache_len"], last["cache_len"][:2]]), scanned["cache_len"])
    by_frame = xsv_jax.init_state(config, cache, image_hw=HW)
    for t in range(6):
        by_frame, out = xsv_jax.stream_step(params, by_frame, video[t], config=config, cache=cache)
        for name, got in chunked.items():
            # fp32, the same computation in other batch shapes: frame t attended frames 0..t-1
            assert rel_err(got[t], np.asarray(out[name][0])) <= 1e-5, (name, t)
    for got, want in zip(jax.tree.leaves(state.global_kv), jax.tree.leaves(by_frame.global_kv)):
        got, want = np.asarray(got), np.asarray(want)
        assert np.array_equal(got, want) if got.dtype.kind in "iub" else rel_err(got, want) <= 1e-5


def test_stream_chunk_bad_inputs_give_clear_errors(model):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    with pytest.raises(ValueError, match="present"):
        xsv_jax.stream_chunk(params, state, video[:2], present=np.ones(3, bool), config=config)
    with pytest.raises(ValueError, match="present"):
        xsv_jax.stream_chunk(params, state, video[:2], present=[True, False], config=config)
    with pytest.raises(ValueError, match="frame size changed"):
        xsv_jax.stream_chunk(params, state, video[:2, :14], config=config)
    with pytest.raises(ValueError, match="batch"):
        xsv_jax.stream_chunk(params, state, jnp.stack([video[:2]] * 2), config=config)
