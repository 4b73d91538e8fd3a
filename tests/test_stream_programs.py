"""Streaming programs on a small random model (no fixtures needed): one trace, one compile,
what the compiled step holds (RoPE tables, the camera trunk, the empty caches), bounded
memory, overflow poisoning, the ahead-of-time step. The mechanics (shapes, paths agreeing,
bad frames, errors) are in test_stream.py, whose model this module shares."""

import dataclasses
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import xsv_jax
from conftest import count_calls, jaxpr_eqns, rel_err
from test_stream import HW, small_model
from xsv_jax.model.config import ModelConfig
from xsv_jax.stream import core as stream_mod


@pytest.fixture(scope="module")
def model():
    return small_model()


@pytest.mark.parametrize(
    "cache", [xsv_jax.CacheConfig(policy="unbounded"), xsv_jax.CacheConfig(max_tokens=20, pool_size=4)]
)
def test_stream_scan_traces_once_and_does_not_grow(model, cache, monkeypatch):
    config, params, video = model
    traces = count_calls(monkeypatch, stream_mod, "scan_frames")  # called once per trace
    # 6 frames: the shape of the later tests' clips (they reuse the compilation here); another
    # length is another shape, and the program below shows it the same size
    before = traces["n"]
    xsv_jax.stream_scan(params, video[:6], config=config, cache=cache)  # traced here or earlier
    first = traces["n"]
    for scale in (0.5, 0.25):
        xsv_jax.stream_scan(params, video[:6] * scale, config=config, cache=cache)
    assert first - before <= 1 and traces["n"] == first  # once per shape, not per call

    def program_lines(frames):  # stream_scan's program, traced only
        scan = jax.jit(lambda p, v: stream_mod.scan_frames(p, v, None, config, cache))
        return len(scan.lower(params, video[None, :frames]).as_text().splitlines())

    # chunks of 4 frames: 6 and 10 frames end in a padded chunk, 8 and 12 do not
    assert program_lines(6) == program_lines(10) and program_lines(8) == program_lines(12)


def test_stream_step_compiles_once_over_a_loop(model, monkeypatch):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    stream_mod.clear_programs()
    traces = count_calls(monkeypatch, stream_mod, "chunk_step")  # called once per trace
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    for t in range(6):
        state, out = xsv_jax.stream_step(params, state, video[t], config=config)
    assert traces["n"] == 1 and int(out["cache_len"]) == max(20, 2 * config.tokens_per_frame(HW))


def _count_primitive(jaxpr, name: str) -> int:
    return sum(eqn.primitive.name == name for eqn in jaxpr_eqns(jaxpr))


def test_step_computes_the_rope_tables_once_for_all_blocks(model, monkeypatch):
    """The cosine tables are computed when the step is traced, so the compiled program holds
    no cosine (XLA:CPU fuses a table computed in the program into every q / k fusion, once per
    block, head and layer); the same bits as each block computing its own."""
    import xsv_jax.model.aggregator as aggregator

    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    state = xsv_jax.init_state(config, cache, image_hw=HW)
    frame = video[:1]

    def step(p, s, f):
        return stream_mod.chunk_step(p, s, f[None], config)

    assert _count_primitive(jax.make_jaxpr(step)(params, state, frame).jaxpr, "cos") == 0
    compiled = jax.jit(step).lower(params, state, frame).compile()
    assert "cosine(" not in compiled.as_text() and "sine(" not in compiled.as_text()
    _, ours = compiled(params, state, frame)
    monkeypatch.setattr(aggregator, "rope_tables", lambda pos, head_dim, base: jnp.asarray(pos))

    def step_per_block(p, s, f):  # a new function: nothing traced with the tables is reused
        return stream_mod.chunk_step(p, s, f[None], config)

    try:
        per_block = jax.make_jaxpr(step_per_block)(params, state, frame).jaxpr
        _, theirs = jax.jit(step_per_block)(params, state, frame)
    finally:
        monkeypatch.undo()
    assert _count_primitive(per_block, "cos") == 2 * 2 * config.aggregator.depth  # q and k of every block
    for name in ("pose_enc", "depth", "world_points"):
        np.testing.assert_array_equal(np.asarray(ours[name]), np.asarray(theirs[name]))


def test_step_holds_the_camera_trunk_once_for_all_iterations(model):
    """The camera head's refinement iterations are one loop: the step's program holds the
    trunk's products once, however many iterations there are (the weights are the same in
    each; tests/test_parity.py checks every iteration's pose against the reference)."""
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)

    def step_jaxpr(iterations):
        cfg = dataclasses.replace(
            config, camera_head=dataclasses.replace(config.camera_head, num_iterations=iterations)
        )
        state = xsv_jax.init_state(cfg, cache, image_hw=HW)
        return jax.make_jaxpr(lambda p, s, f: stream_mod.chunk_step(p, s, f[None], cfg))(params, state, video[:1]).jaxpr

    assert _count_primitive(step_jaxpr(4), "dot_general") == _count_primitive(step_jaxpr(1), "dot_general")


def test_init_state_quantizes_the_empty_caches_in_one_program_per_family(model, monkeypatch):
    """The empty packed caches come from one compiled program per cache family (the global
    blocks', the camera trunk's), traced once, not quantized op by op for every layer."""
    from xsv_jax.kvcache import cache as kvcache
    from xsv_jax.kvcache import quant

    config, _, _ = model
    kvcache._empty_stored.clear_cache()
    quantized = [count_calls(monkeypatch, fmt, "quantize") for fmt in (quant.PerChannelQuant, quant.PerTokenQuant)]
    state = xsv_jax.init_state(config, xsv_jax.CacheConfig(max_tokens=20, pool_size=4), image_hw=HW)
    families = (state.global_kv, state.camera_kv)
    assert all(layer.spec.packed for family in families for layer in family)
    assert min(len(family) for family in families) > 1
    assert sum(c["n"] for c in quantized) == 2 * len(families)  # K and V, once per family
    float_state = xsv_jax.init_state(config, xsv_jax.CacheConfig(max_tokens=20, quant=None), image_hw=HW)
    for st in (state, float_state):  # each K and V its own buffers (steps donate them)
        leaves = [
            leaf
            for family in (st.global_kv, st.camera_kv)
            for layer in family
            for leaf in jax.tree.leaves((layer.k, layer.v))
        ]
        assert len({leaf.unsafe_buffer_pointer() for leaf in leaves}) == len(leaves)


def test_empty_packed_caches_are_quantized_at_run_time(monkeypatch):
    """The empty-cache program quantizes at run time: over constant zeros (and a constant
    valid length) XLA evaluates the quantizer while it compiles, a cost that grows with the
    cache (20 s for 100 000 tokens), and the compiled program is left without its reductions."""
    from xsv_jax.kvcache import cache as kvcache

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
    hlo = xsv_jax.compile_scan(params, video[:1], config=config, cache=cache, chunk=1).compiled.as_text()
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
    cache = xsv_jax.CacheConfig(max_tokens=2048)  # paper default: xstream + KCVT INT4
    state = jax.eval_shape(lambda: xsv_jax.init_state(config, cache, image_hw=(392, 518)))
    from xsv_jax.kvcache.cache import kv_elements, tree_nbytes

    per_element = tree_nbytes(state.global_kv) / kv_elements(state.global_kv)
    assert per_element <= 0.6
    full = jax.eval_shape(lambda: xsv_jax.init_state(config, cache.replace(quant=None), image_hw=(392, 518)))
    assert tree_nbytes(full.global_kv) / kv_elements(full.global_kv) == pytest.approx(4.0, rel=1e-6)
    nb = xsv_jax.cache_nbytes(state)
    assert nb["total"] == nb["global"] + nb["camera"] and nb["global"] < 0.16 * xsv_jax.cache_nbytes(full)["global"]
    assert "B per stored K/V element" in xsv_jax.memory_summary(state)


def test_bfloat16_compute_stays_bfloat16(model):
    config, params, video = model
    params16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)
    out = xsv_jax.forward(params16, video[:3].astype(jnp.bfloat16), config=config)
    for name in ("pose_enc", "depth", "world_points"):
        assert out[name].dtype == jnp.bfloat16, name
    ref = xsv_jax.forward(params, video[:3], config=config, causal=True)  # as in test_forward_shapes_both_modes
    assert rel_err(out["depth"], ref["depth"]) < 0.1  # bf16 keeps ~3 significant digits


def test_compiled_step_equals_stream_step_and_outlives_jax_caches(model, monkeypatch):
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)

    def fresh():
        return xsv_jax.init_state(config, cache, image_hw=HW)

    step = xsv_jax.compile_step(params, jax.eval_shape(fresh), video[0], config=config, cache=cache)
    traces = count_calls(monkeypatch, stream_mod, "chunk_step")  # called once per trace
    assert xsv_jax.release_host_memory(clear_jax_caches=True) >= 0
    again = xsv_jax.compile_step(params, fresh(), video[0], config=config, cache=cache)
    assert again.compiled is step.compiled and traces["n"] == 0  # same shapes: kept, not compiled
    a, b, outs_a = fresh(), fresh(), []
    for t in range(4):
        a, out_a = step(params, a, video[t])
        outs_a.append(out_a)
    assert traces["n"] == 0  # the compiled step ran after the clear without tracing
    for t in range(4):
        b, out_b = xsv_jax.stream_step(params, b, video[t], config=config, cache=cache)
        assert outs_a[t].keys() == out_b.keys()
        for k in out_b:  # the same program
            np.testing.assert_array_equal(outs_a[t][k], out_b[k], err_msg=k)
    assert traces["n"] == 1  # stream_step traced again after the clear
    with pytest.raises(ValueError, match="frame size changed"):
        step(params, a, video[0, :14])


# Handlers run last-registered first: this one, registered after jax's and before xsv_jax's,
# runs between them and sees what xsv_jax still holds when JAX drops its backends.
_EXIT_PROBE = """
import atexit
import jax
atexit.register(lambda: print("kept when jax shuts down:", len(core._COMPILED), flush=True))
import numpy as np, xsv_jax
from xsv_jax.stream import core
config = xsv_jax.ModelConfig.tiny(depth=1)
cache = xsv_jax.CacheConfig()
state = xsv_jax.init_state(config, cache, image_hw=(28, 28), max_frames=2)
step = xsv_jax.compile_step(xsv_jax.random_params(config, seed=0), state, np.zeros((28, 28, 3), np.float32),
                            config=config, cache=cache)
print("kept after the compile:", len(core._COMPILED), flush=True)
"""


def test_kept_programs_are_released_before_jax_shuts_down():
    """The programs compile_step keeps (stream.core._COMPILED) are dropped by an exit handler
    that runs before JAX's, which drops its backends: none is left to the interpreter's
    teardown."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(pathlib.Path(__file__).parents[1]))
    proc = subprocess.run([sys.executable, "-c", _EXIT_PROBE], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "kept after the compile: 1" in proc.stdout and "kept when jax shuts down: 0" in proc.stdout, proc.stdout


def test_compiled_scan_equals_stream_scan_and_compiles_once(model, monkeypatch):
    """compile_scan: the program of stream_scan (the 6-frame clip and cache compiled above), bit for
    bit; a second call traces nothing; a video of another shape is one line of error."""
    config, params, video = model
    cache = xsv_jax.CacheConfig(max_tokens=20, pool_size=4)
    clip = video[:6]
    traces = count_calls(monkeypatch, stream_mod, "scan_frames")  # called once per trace
    scan = xsv_jax.compile_scan(params, clip, config=config, cache=cache)
    compiled = traces["n"]
    assert compiled <= 1  # traced once (or not: stream_scan compiled it above)
    ours = scan(params, clip)
    again = scan(params, clip * 0.5)
    assert traces["n"] == compiled  # the calls run the program: nothing traced
    assert xsv_jax.compile_scan(params, clip, config=config, cache=cache).compiled is scan.compiled
    assert traces["n"] == compiled  # the same shapes: kept, not compiled again
    theirs = xsv_jax.stream_scan(params, clip, config=config, cache=cache)
    assert ours.keys() == theirs.keys() and again.keys() == theirs.keys()
    for k in theirs:
        np.testing.assert_array_equal(np.asarray(ours[k]), np.asarray(theirs[k]), err_msg=k)
    with pytest.raises(ValueError, match="compiled for a video of") as err:
        scan(params, video[:5])
    assert "\n" not in str(err.value)
