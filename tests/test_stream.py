"""Streaming mechanics on a small random model (no fixtures needed): shapes, one trace,
fixed-shape state, bounded memory, clear errors."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import xsv_jax
from xsv_jax import stream as stream_mod
from conftest import count_calls, jaxpr_eqns, rel_err
from xsv_jax.config import AggregatorConfig, ModelConfig

HW = (28, 42)   # a 2x3 patch grid


def small_config() -> ModelConfig:
    # 1 head of 64 in a 2-layer aggregator: the default xstream cache quantizes as in the real model
    return ModelConfig.tiny(width=64, depth=2)


@pytest.fixture(scope="module")
def model():
    config = small_config()
    params = xsv_jax.random_params(config, seed=0)      # NumPy draws: no compiled flax init
    video = jax.random.uniform(jax.random.PRNGKey(1), (12, *HW, 3))
    return config, params, video


def test_stream_scan_output_shapes(model):
    config, params, video = model
    out = xsv_jax.stream_scan(params, video[:3], config=config, cache=xsv_jax.CacheConfig(policy="unbounded"))
    s, (h, w) = 3, HW
    chex.assert_shape(out["pose_enc"], (s, 9))
    chex.assert_shape(out["depth"], (s, h, w, 1))
    chex.assert_shape([out["depth_conf"], out["world_points_conf"]], (s, h, w))
    chex.assert_shape(out["world_points"], (s, h, w, 3))
    chex.assert_type([out["pose_enc"], out["depth"], out["world_points"]], jnp.float32)
    chex.assert_tree_all_finite({k: v for k, v in out.items() if k != "cache_len"})
    n = config.tokens_per_frame(HW)
    np.testing.assert_array_equal(out["cache_len"], [n, 2 * n, 3 * n])


def test_batched_video_has_leading_batch(model):
    config, params, video = model
    batched = jnp.stack([video[:3], video[3:6]])
    out = xsv_jax.stream_scan(params, batched, config=config, cache=xsv_jax.CacheConfig(policy="unbounded"))
    chex.assert_shape(out["depth"], (2, 3, *HW, 1))
    # 3 frames: the one-stream program of test_stream_scan_output_shapes (compiled once)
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
    config, params, video = model
    causal = xsv_jax.forward(params, video[:3], config=config, causal=True)
    offline = xsv_jax.forward(params, video[:3], config=config, causal=False)
    # the last frame sees every frame either way; earlier frames differ without the mask
    assert not np.allclose(causal["depth"][0], offline["depth"][0])
    changed = xsv_jax.forward(params, video[:3].at[2].set(0.5), config=config, causal=True)
    np.testing.assert_allclose(changed["depth"][:2], causal["depth"][:2], rtol=1e-5)


@pytest.mark.parametrize("cache", [xsv_jax.CacheConfig(policy="unbounded"),
                                   xsv_jax.CacheConfig(max_tokens=20, pool_size=4)])
def test_stream_scan_traces_once_and_does_not_grow(model, cache, monkeypatch):
    config, params, video = model
    stream_mod._scan_jit.clear_cache()
    traces = count_calls(monkeypatch, stream_mod, "scan_frames")            # called once per trace
    # 6 frames: the shape of the later tests' clips (they reuse the last compilations here)
    for frames in (6, 12):
        before = traces["n"]
        for scale in (1.0, 0.5, 0.25):
            xsv_jax.stream_scan(params, video[:frames] * scale, config=config, cache=cache)
        assert traces["n"] - before == 1                                 # once per shape, not per call

    def program_lines(frames):
        lowered = stream_mod._scan_jit.lower(params, video[None, :frames], None, config, cache, False, True,
                                             stream_mod.SCAN_CHUNK)
        return len(lowered.as_text().splitlines())

    # chunks of 4 frames: 6 and 10 frames end in a padded chunk, 8 and 12 do not
    assert program_lines(6) == program_lines(10) and program_lines(8) == program_lines(12)


# (before the fixed-shape test: it clears the step cache, the next tests reuse its program)
def test_stream_step_compiles_once_over_a_loop(model, monkeypatch):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    stream_mod._step_jit.clear_cache()
    traces = count_calls(monkeypatch, stream_mod, "_step")              # called once per trace
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    for t in range(6):
        state, out = xsv_jax.stream_step(params, state, video[t], config=config)
    assert traces["n"] == 1 and int(out["cache_len"]) == max(20, 2 * config.tokens_per_frame(HW))


@pytest.mark.parametrize("cache", [xsv_jax.CacheConfig(policy="unbounded"),
                                   xsv_jax.CacheConfig(max_tokens=20, pool_size=4),
                                   xsv_jax.CacheConfig(policy="sliding_window", max_tokens=20),
                                   xsv_jax.CacheConfig(max_tokens=20, quant=None)])
def test_stream_step_state_is_fixed_shape(model, cache):
    config, params, video = model
    state = xsv_jax.init_state(config, cache, image_hw=HW, max_frames=5)
    spec = jax.tree.map(lambda x: (x.shape, x.dtype), state)
    structure = jax.tree.structure(state)
    for t in range(4):
        state, out = xsv_jax.stream_step(params, state, video[t], config=config, cache=cache)
        assert jax.tree.structure(state) == structure
        assert jax.tree.map(lambda x: (x.shape, x.dtype), state) == spec
    assert int(state.frame) == 4
    chex.assert_shape(out["depth"], (1, *HW, 1))


def test_stream_step_matches_stream_scan(model):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    scanned = xsv_jax.stream_scan(params, video[:6], config=config, cache=cache)
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    for t in range(6):
        state, out = xsv_jax.stream_step(params, state, video[t], config=config, cache=cache)
        np.testing.assert_allclose(out["depth"][0], scanned["depth"][t], rtol=2e-5)
        np.testing.assert_allclose(out["pose_enc"][0], scanned["pose_enc"][t], rtol=2e-5, atol=1e-6)


@pytest.mark.parametrize("cache", [xsv_jax.CacheConfig(policy="unbounded"),
                                   xsv_jax.CacheConfig(max_tokens=20, pool_size=4)])     # prune + INT4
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
            else:                               # capacity rounded up to whole chunks: the prefix
                assert rel_err(a[:, :, :length], b[:, :, :length]) <= 1e-5


def test_stream_scan_embeds_a_chunk_of_frames_at_once(model):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)

    def patch_embed_batches(chunk):
        """Leading sizes of the patch-embedding convolutions' inputs (the convolutions of RGB
        input) in the traced scan."""
        jaxpr = jax.make_jaxpr(lambda p, v: stream_mod.scan_frames(p, v, None, config, cache, chunk=chunk))(
            params, video[None, :6])
        return [eqn.invars[0].aval.shape[0] for eqn in jaxpr_eqns(jaxpr.jaxpr)
                if eqn.primitive.name == "conv_general_dilated" and eqn.invars[0].aval.shape[-1] == 3]

    assert patch_embed_batches(4) == [4] and patch_embed_batches(1) == [1]
    assert patch_embed_batches(8) == [6]          # a chunk never exceeds the video


def _count_primitive(jaxpr, name: str) -> int:
    return sum(eqn.primitive.name == name for eqn in jaxpr_eqns(jaxpr))


def test_step_computes_the_rope_tables_once_for_all_blocks(model, monkeypatch):
    """The cosine tables are computed when the step is traced, so the compiled program holds
    no cosine (XLA:CPU fuses a table computed in the program into every q / k fusion, once per
    block, head and layer); the same bits as each block computing its own."""
    import xsv_jax.aggregator as aggregator

    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    frame = video[:1]

    def step(p, s, f):
        return stream_mod._step(p, s, f, config, True)

    assert _count_primitive(jax.make_jaxpr(step)(params, state, frame).jaxpr, "cos") == 0
    compiled = jax.jit(step).lower(params, state, frame).compile()
    assert "cosine(" not in compiled.as_text() and "sine(" not in compiled.as_text()
    _, ours = compiled(params, state, frame)
    monkeypatch.setattr(aggregator, "rope_tables", lambda pos, head_dim, base: jnp.asarray(pos))
    jax.clear_caches()                           # inner jitted functions were traced with the tables
    try:
        per_block = jax.make_jaxpr(step)(params, state, frame).jaxpr
        _, theirs = jax.jit(step)(params, state, frame)
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    assert _count_primitive(per_block, "cos") == 2 * 2 * config.aggregator.depth     # q and k of every block
    for name in ("pose_enc", "depth", "world_points"):
        np.testing.assert_array_equal(np.asarray(ours[name]), np.asarray(theirs[name]))


def test_step_holds_the_camera_trunk_once_for_all_iterations(model):
    """The camera head's refinement iterations are one loop: the step's program holds the
    trunk's products once, however many iterations there are (the weights are the same in
    each; tests/test_parity.py checks every iteration's pose against the reference)."""
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)

    def step_jaxpr(iterations):
        cfg = dataclasses.replace(config, camera_head=dataclasses.replace(config.camera_head,
                                                                          num_iterations=iterations))
        state = xsv_jax.init_state(cfg, cache, image_hw=HW)
        return jax.make_jaxpr(lambda p, s, f: stream_mod._step(p, s, f, cfg, True))(params, state, video[:1]).jaxpr

    assert _count_primitive(step_jaxpr(4), "dot_general") == _count_primitive(step_jaxpr(1), "dot_general")


def test_init_state_quantizes_the_empty_caches_in_one_program_per_family(model, monkeypatch):
    """The empty packed caches come from one compiled program per cache family (the global
    blocks', the camera trunk's), traced once, not quantized op by op for every layer."""
    from xsv_jax import cache as kvcache
    from xsv_jax import quant

    config, _, _ = model
    kvcache._empty_stored.clear_cache()
    quantized = count_calls(monkeypatch, quant, "quantize_work")
    state = xsv_jax.init_state(config, xsv_jax.CacheConfig(max_tokens=20, pool_size=4), image_hw=HW)
    families = (state.global_kv, state.camera_kv)
    assert all(layer.spec.packed for family in families for layer in family)
    assert min(len(family) for family in families) > 1
    assert quantized["n"] == 2 * len(families)                   # K and V, once per family
    float_state = xsv_jax.init_state(config, xsv_jax.CacheConfig(max_tokens=20, quant=None), image_hw=HW)
    for st in (state, float_state):                              # each K and V its own buffers (steps donate them)
        leaves = [leaf for family in (st.global_kv, st.camera_kv) for layer in family
                  for leaf in jax.tree.leaves((layer.k, layer.v))]
        assert len({leaf.unsafe_buffer_pointer() for leaf in leaves}) == len(leaves)


def test_empty_packed_caches_are_quantized_at_run_time(monkeypatch):
    """The empty-cache program quantizes at run time: over constant zeros (and a constant
    valid length) XLA evaluates the quantizer while it compiles, a cost that grows with the
    cache (20 s for 100 000 tokens), and the compiled program is left without its reductions."""
    from xsv_jax import cache as kvcache

    program, calls = kvcache._empty_stored, []
    monkeypatch.setattr(kvcache, "_empty_stored", lambda *args: calls.append(args) or program(*args))
    cache = xsv_jax.CacheConfig(max_tokens=256, pool_size=4, quant="KCVT", group_size=16)
    (layer,) = kvcache.init_kv_cache(cache, layers=1, batch=1, heads=2, head_dim=64, tokens_per_call=8)
    assert layer.spec.packed
    (args,) = calls
    hlo = program.lower(*args).compile().as_text()
    assert " reduce(" in hlo, "the quantizer was evaluated at compile time"


def test_stream_scan_quantizes_its_empty_caches_at_run_time(model):
    """stream_scan builds its initial state inside its own program, where the empty caches'
    zeros are constants too: the compiled program still holds the quantizer's reductions of
    the empty caches (folded, they cost 7 -> 45 s of compiling at a 40 000-token budget)."""
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    assert cache.quant == "KCVT"
    hlo = stream_mod._scan_jit.lower(params, video[None, :1], None, config, cache, False, True, 1).compile().as_text()
    empty = [line for line in hlo.splitlines() if "_empty_stored" in line]
    assert empty, "the empty caches are not in the program"
    assert any(" reduce(" in line for line in empty), "the empty caches' quantizer was evaluated at compile time"


def test_bounded_memory_20_vs_200_frames(model):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    sizes = {}
    for t in range(200):
        state, out = xsv_jax.stream_step(params, state, video[t % 12], config=config)
        if t + 1 in (20, 200):
            sizes[t + 1] = (jax.tree.map(lambda x: x.shape, state), xsv_jax.cache_nbytes(state))
    assert sizes[20] == sizes[200]
    assert int(state.global_kv[0].length) == max(20, 2 * config.tokens_per_frame(HW))
    assert bool(jnp.isfinite(out["depth"]).all())


def test_unbounded_overflow_poisons_instead_of_overwriting(model):
    config, params, video = model
    cache = xsv_jax.CacheConfig(policy="unbounded")
    state = xsv_jax.init_state(config, cache, image_hw=HW, max_frames=2)
    for t in range(3):
        state, out = xsv_jax.stream_step(params, state, video[t], config=config, cache=cache)
        assert bool(jnp.isnan(out["depth"]).all()) == (t == 2)


def test_released_int4_cache_is_under_0_6_bytes_per_element():
    config = ModelConfig()
    cache = xsv_jax.CacheConfig(max_tokens=2048)        # paper default: xstream + KCVT INT4
    state = jax.eval_shape(lambda: xsv_jax.init_state(config, cache, image_hw=(392, 518)))
    from xsv_jax.cache import kv_elements, tree_nbytes

    per_element = tree_nbytes(state.global_kv) / kv_elements(state.global_kv)
    assert per_element <= 0.6
    full = jax.eval_shape(lambda: xsv_jax.init_state(config, cache.replace(quant=None), image_hw=(392, 518)))
    assert tree_nbytes(full.global_kv) / kv_elements(full.global_kv) == pytest.approx(4.0, rel=1e-6)
    nb = xsv_jax.cache_nbytes(state)
    assert nb["total"] == nb["global"] + nb["camera"] and nb["global"] < 0.16 * xsv_jax.cache_nbytes(full)["global"]
    assert "B per stored K/V element" in xsv_jax.memory_summary(state)


# ------------------------------------------------------------------------------ bad input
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


def test_bfloat16_compute_stays_bfloat16(model):
    config, params, video = model
    params16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)
    out = xsv_jax.forward(params16, video[:3].astype(jnp.bfloat16), config=config)
    for name in ("pose_enc", "depth", "world_points"):
        assert out[name].dtype == jnp.bfloat16, name
    ref = xsv_jax.forward(params, video[:3], config=config, causal=True)   # as in test_forward_shapes_both_modes
    assert rel_err(out["depth"], ref["depth"]) < 0.1     # bf16 keeps ~3 significant digits


@pytest.mark.parametrize("cache", [xsv_jax.CacheConfig(policy="unbounded"),
                                   xsv_jax.CacheConfig(max_tokens=20, pool_size=4)],
                         ids=["unbounded", "xstream_int4"])
@pytest.mark.parametrize("bad_frame", [3, 1], ids=["nan_pixel_ends_a_chunk", "overflow_inside_a_chunk"])
def test_nonfinite_frame_is_skipped_and_later_frames_equal_a_run_without_it(model, cache, bad_frame):
    config, params, video = model
    clip = video[:6]
    if bad_frame == 3:
        bad = clip.at[3, 5, 7, 1].set(jnp.nan)                  # one NaN pixel in frame 3
    else:
        # finite pixels whose tokens overflow, in frame 1 of the first chunk of 4: frames 2 and 3
        # attend over it in the same chunk, so the chunk must be run again without it
        bad = clip.at[1].set(3e38)
    out = xsv_jax.stream_scan(params, bad, config=config, cache=cache)
    # the clip without the bad frame, padded back to 6 frames with a copy of its last frame: the
    # same program as ``out`` (one compilation); a stream is causal, so its first 5 frames are
    # those of a 5-frame run
    clean = xsv_jax.stream_scan(params, jnp.delete(clip, bad_frame, axis=0)[jnp.array([0, 1, 2, 3, 4, 4])],
                                config=config, cache=cache)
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


# (last in the module: it clears JAX's caches, so a later test would compile its program again)
def test_compiled_step_equals_stream_step_and_outlives_jax_caches(model, monkeypatch):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)

    def fresh():
        return xsv_jax.init_state(config, cache, image_hw=HW)

    step = xsv_jax.compile_step(params, jax.eval_shape(fresh), video[0], config=config, cache=cache)
    traces = count_calls(monkeypatch, stream_mod, "_step")              # called once per trace
    assert xsv_jax.release_host_memory(clear_jax_caches=True) >= 0
    again = xsv_jax.compile_step(params, fresh(), video[0], config=config, cache=cache)
    assert again.compiled is step.compiled and traces["n"] == 0         # same shapes: kept, not compiled
    a, b, outs_a = fresh(), fresh(), []
    for t in range(4):
        a, out_a = step(params, a, video[t])
        outs_a.append(out_a)
    assert traces["n"] == 0           # the compiled step ran after the clear without tracing
    for t in range(4):
        b, out_b = xsv_jax.stream_step(params, b, video[t], config=config, cache=cache)
        assert outs_a[t].keys() == out_b.keys()
        for k in out_b:                                                 # the same program
            np.testing.assert_array_equal(outs_a[t][k], out_b[k], err_msg=k)
    assert traces["n"] == 1           # stream_step traced again after the clear
    with pytest.raises(ValueError, match="frame size changed"):
        step(params, a, video[0, :14])


def test_stream_chunk_takes_frames_as_stream_step_and_padding_leaves_the_state(model, monkeypatch):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)                  # prune + INT4
    scanned = xsv_jax.stream_scan(params, video[:6], config=config, cache=cache, chunk=4)
    traces = count_calls(monkeypatch, stream_mod, "_chunk")             # called once per trace
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    # 6 frames as a full chunk and one of 2 frames padded with copies of the last
    state, first = xsv_jax.stream_chunk(params, state, video[None, :4], config=config, cache=cache)
    padded = jnp.concatenate([video[4:6], jnp.broadcast_to(video[5:6], (2, *HW, 3))])
    state, last = xsv_jax.stream_chunk(params, state, padded[None], present=np.array([True, True, False, False]),
                                       config=config, cache=cache)
    assert traces["n"] == 1                            # another mask, the same program
    chex.assert_shape(first["pose_enc"], (1, 4, 9))    # [B, c, 9] for batched frames
    np.testing.assert_array_equal(last["frame_valid"], [True, True, False, False])
    assert int(state.frame) == 6                       # the padding frames were not stored
    chunked = {k: np.concatenate([np.asarray(first[k][0]), np.asarray(last[k][0])[:2]])
               for k in ("pose_enc", "depth", "world_points")}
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
