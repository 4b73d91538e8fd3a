"""Sharded runs on 4 host devices against the one-device run.

The rest of the suite sees one device, so ``test_suite_on_forced_host_devices`` runs this
module again in a child pytest process with ``XLA_FLAGS=--xla_force_host_platform_device_count=4``;
there (and only there) the mesh tests run.
"""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

import xsv_jax
from conftest import count_calls
from xsv_jax.kvcache import quant
from xsv_jax.loading.converted import CONFIG_FILE, PARAMS_FILE, save_params
from xsv_jax.parallel import sharding
from xsv_jax.stream import core as stream

DEVICES = 4  # every mesh below fits: data x model <= 4
CHILD_ENV = "XSV_SHARDING_CHILD"
IN_CHILD = os.environ.get(CHILD_ENV) == "1"
on_mesh = pytest.mark.skipif(not IN_CHILD, reason="runs in the child process of test_suite_on_forced_host_devices")

# 4 aggregator heads of 64 (the head_dim that quantizes) and 4 camera-trunk heads of 128, so
# 4-way model parallel splits heads; one block of each kind (DINO, frame, global, camera trunk)
# runs every sharded code path, and 3 frames of 11 tokens overflow the 24-token budget (the
# third step prunes and every step re-quantizes).
CONFIG = xsv_jax.ModelConfig.tiny(width=256, depth=1, camera_heads=4)
HW = (28, 42)  # 2 x 3 patches: 11 tokens per frame
BATCH, FRAMES = 4, 3
CACHES = {
    "unbounded": xsv_jax.CacheConfig(policy="unbounded", record_ids=True),
    "xstream": xsv_jax.CacheConfig(policy="xstream", max_tokens=24, pool_size=4, quant=None, record_ids=True),
    "xstream_int4": xsv_jax.CacheConfig(
        policy="xstream", max_tokens=24, pool_size=4, quant="KCVT", group_size=16, record_ids=True
    ),
}
# Each cache on a data axis alone, a model axis alone and both. (A (1, 2) mesh is not run: its
# blocks are those of data2_model2's model axis, two heads a device, with the batch unsplit as
# on model4; it would be held to 1e-5, as these two are.)
MESHES = {"data4": (4, 1), "model4": (1, 4), "data2_model2": (2, 2)}
#: The default tier runs every cache on the mesh with both axes; the axes alone are the slow
#: tier's (the child process is given the parent's marker expression).
DEFAULT_MESHES = ("data2_model2",)
RTOL = {"data4": 1e-6, "model4": 1e-5, "data2_model2": 1e-5}  # relative, against one device
# INT4 caches on a model axis. Why they differ from one device by more than float rounding:
# the row-split attn.proj / mlp.fc2 end in an all-reduce of per-device partial sums, so the
# residual stream, and with it every K/V the quantizer sees, differs from the one-device run in
# the last bits (~6e-7 relative, as for float caches). The quantizer itself is exact under any
# sharding: its groups lie within one head (one device) and min / max do not depend on order.
# But each step re-quantizes the dequantized cache, whose values lie on the previous step's grid;
# when the new group's step is a simple multiple of the old one they land EXACTLY on half-integers
# (x / scale = k + 0.5, and -min / scale likewise for the zero point), where round-half-to-even
# decides and a one-ulp difference rounds the other way: a code (or a zero point, moving a group
# of codes) changes by one. Both runs are correct roundings of the same tie; they then hold
# caches that differ by one quantization step in those elements, and the later frames differ by
# whatever that step does downstream, which depends on the data, not on the sharding (a few
# 1e-5 on the pose within a few frames, on a 2-layer model). So a
# model axis with INT4 is held to: (1) step by step, from the same incoming cache, the float
# bound RTOL on every output, identical kept ids, and caches whose elements differ by float
# rounding or by exactly one quantization step (test_int4_on_a_model_axis_steps_as_one_device);
# (2) streamed freely, identical kept ids (the pruning scores are far from ties here), caches
# within one step per element, the float bound on the first frame (nothing quantized before it)
# and no bound on the later frames' outputs. Constraining the quantizer or the scores to run
# replicated cannot remove the ties: their inputs already differ in the last bits.
FLOAT_OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def test_suite_on_forced_host_devices(request):
    if IN_CHILD:  # the child runs the tests below; returning keeps its summary skip-free
        return
    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={DEVICES}").strip()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}  # not an xdist worker
    env.update(XLA_FLAGS=flags, JAX_PLATFORMS="cpu", **{CHILD_ENV: "1"})
    markexpr = request.config.getoption("markexpr")
    select = ["-m", markexpr] if markexpr else []
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *select, __file__],
        env=env,
        capture_output=True,
        text=True,
        cwd=os.path.dirname(os.path.dirname(__file__)),
    )
    report = proc.stdout[-8000:] + proc.stderr[-2000:]
    assert proc.returncode == 0, report
    summary = proc.stdout.strip().splitlines()[-1]
    assert "passed" in summary and "skipped" not in summary, report
    assert markexpr or "deselected" not in summary, report  # nothing left out but by a marker


def _rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


def _assert_same(out, ref, rtol):
    for name in FLOAT_OUTPUTS:
        assert np.all(np.isfinite(np.asarray(ref[name]))), name
        assert _rel_err(out[name], ref[name]) <= rtol, (name, _rel_err(out[name], ref[name]))
    np.testing.assert_array_equal(np.asarray(out["cache_len"]), np.asarray(ref["cache_len"]))


def _kept_ids(state) -> list[np.ndarray]:
    return [np.asarray(layer.ids) for layer in state.global_kv + state.camera_kv]


def _values_and_steps(stored):
    """A stored K or V as float ``[B, heads, K, D]`` and each element's quantization step
    (None for float storage)."""
    if not isinstance(stored, (quant.PerChannelQuant, quant.PerTokenQuant)):
        return np.asarray(stored), None
    stored = jax.tree.map(jax.numpy.asarray, stored)
    values = np.asarray(quant.dequantize(stored))
    if isinstance(stored, quant.PerChannelQuant):
        steps = quant.gather_tokens(stored.scale, stored.group_id.astype(jax.numpy.int32))
    else:
        steps = np.repeat(np.asarray(stored.scale), values.shape[-1] // stored.scale.shape[-1], axis=-1)
    return values, np.asarray(steps)


def _assert_caches_differ_at_most_one_step(state, ref_state, rtol):
    """Every cached K/V element equals the reference's to float rounding (``rtol`` of the
    leaf's largest value) or, for quantized storage, is exactly one quantization step away
    (a code or zero point rounded the other way at a tie); the lengths are equal."""
    for got, want in zip(state.global_kv + state.camera_kv, ref_state.global_kv + ref_state.camera_kv):
        n = int(want.length)
        assert int(got.length) == n
        for g, w in ((got.k, want.k), (got.v, want.v)):
            (gv, _), (wv, step) = _values_and_steps(g), _values_and_steps(w)
            gv, wv = gv[:, :, :n], wv[:, :, :n]
            tol = rtol * np.max(np.abs(wv))
            diff = np.abs(gv - wv)
            ok = diff <= tol
            if step is not None:
                ok |= np.abs(diff - step[:, :, :n]) <= tol
            assert ok.all(), (np.argwhere(~ok)[:5], diff[~ok][:5])


@pytest.fixture(scope="module")
def params():
    return xsv_jax.random_params(CONFIG, seed=0)


@pytest.fixture(scope="module")
def video():
    return np.random.default_rng(1).random((BATCH, FRAMES, *HW, 3), dtype=np.float32)


@pytest.fixture(scope="module")
def baselines(params, video):
    """One-device runs, computed on demand: ``get(cache_name)`` streams each of the ``BATCH``
    streams alone and gives the outputs, the kept ids of every layer and the final state,
    concatenated over the batch (one compilation per cache).

    XLA compiles a different program for each batch size, whose rounding differs in the last
    bits; a ``data = 4`` run is this one-stream program on each device, so it is held to 1e-6
    (bit-equal in practice). A model axis (or ``data = 2``, two streams a device) adds rounding
    of its own and is held to the float bound RTOL."""
    done = {}

    def get(cache_name):
        if cache_name not in done:
            runs = [
                stream.stream_scan(params, video[i : i + 1], config=CONFIG, cache=CACHES[cache_name], return_state=True)
                for i in range(BATCH)
            ]
            out = {k: np.concatenate([np.asarray(o[k]) for o, _ in runs]) for k in FLOAT_OUTPUTS}
            out["cache_len"] = runs[0][0]["cache_len"]
            ids = [np.concatenate(layer_ids) for layer_ids in zip(*[_kept_ids(s) for _, s in runs])]
            state = jax.tree.map(
                lambda *xs: np.concatenate(xs) if np.ndim(xs[0]) else np.asarray(xs[0]),
                *[jax.tree.map(np.asarray, s) for _, s in runs],
            )
            done[cache_name] = out, ids, state
        return done[cache_name]

    return get


@on_mesh
def test_child_sees_eight_devices():
    assert jax.device_count() == DEVICES


@on_mesh
@pytest.mark.parametrize(
    "mesh_name", [m if m in DEFAULT_MESHES else pytest.param(m, marks=pytest.mark.slow) for m in MESHES]
)
@pytest.mark.parametrize("cache_name", list(CACHES))
def test_stream_scan_on_mesh_equals_one_device(params, video, baselines, cache_name, mesh_name):
    data, model = MESHES[mesh_name]
    ref, ref_ids, ref_state = baselines(cache_name)
    mesh = xsv_jax.make_mesh(data, model)
    out, state = xsv_jax.stream_scan(
        params, video, config=CONFIG, cache=CACHES[cache_name], return_state=True, mesh=mesh
    )
    for got, want in zip(_kept_ids(state), ref_ids):
        np.testing.assert_array_equal(got, want)
    if CACHES[cache_name].quant is not None and model > 1:  # see the INT4 note at the top
        _assert_same(
            {k: np.asarray(out[k])[:, :1] for k in FLOAT_OUTPUTS} | {"cache_len": out["cache_len"]},
            {k: ref[k][:, :1] for k in FLOAT_OUTPUTS} | {"cache_len": ref["cache_len"]},
            RTOL[mesh_name],
        )
        for name in FLOAT_OUTPUTS:
            assert np.all(np.isfinite(np.asarray(out[name]))), name
        _assert_caches_differ_at_most_one_step(state, ref_state, RTOL[mesh_name])
    else:
        _assert_same(out, ref, RTOL[mesh_name])
    # the final caches stay laid out on the mesh: batch over data, heads over model
    k = state.global_kv[0].k
    leaf = k if isinstance(k, jax.Array) else k.codes
    want = NamedSharding(mesh, sharding.fit_spec(leaf.shape, P("data", "model"), dict(mesh.shape)))
    assert leaf.sharding.is_equivalent_to(want, leaf.ndim)


@on_mesh
def test_stream_scan_on_mesh_compiles_once_per_shape(params, video, monkeypatch):
    mesh = xsv_jax.make_mesh(2, 2)
    cache = CACHES["xstream_int4"]
    xsv_jax.stream_scan(params, video, config=CONFIG, cache=cache, mesh=mesh, return_state=True)  # as above
    traces = count_calls(monkeypatch, stream, "scan_frames")  # called once per trace
    xsv_jax.stream_scan(params, video[:, ::-1].copy(), config=CONFIG, cache=cache, mesh=mesh, return_state=True)
    xsv_jax.stream_scan(
        params, video * 0.5, config=CONFIG, cache=cache, mesh=xsv_jax.make_mesh(2, 2), return_state=True
    )
    assert traces["n"] == 0


def _kv_leaves(state):
    return [(layer.k, layer.v) for layer in state.global_kv + state.camera_kv]


def _assert_kv_split(state, mesh):
    """Each device holds ``1 / (data * model)`` of the K/V (batch over data, heads over
    model), under half of the caches' bytes, laid out as ``P("data", "model")``."""
    data, model = mesh.shape["data"], mesh.shape["model"]
    kv = [x for x in jax.tree.leaves(_kv_leaves(state)) if x.ndim == 4]
    kv_total = sum(x.nbytes for x in kv)
    assert kv_total > 0 and sum(sharding.per_device_nbytes(x) for x in kv) * data * model == kv_total
    assert sharding.per_device_nbytes((state.global_kv, state.camera_kv)) < xsv_jax.cache_nbytes(state)["total"] / 2
    for x in kv:
        assert x.sharding.is_equivalent_to(NamedSharding(mesh, P("data", "model")), x.ndim)


@on_mesh
def test_stream_step_on_mesh_equals_one_device(params, video):
    cache = CACHES["xstream"]
    mesh = xsv_jax.make_mesh(2, 2)

    def run(mesh):
        state = xsv_jax.init_state(CONFIG, cache, image_hw=HW, batch=BATCH, mesh=mesh)
        if mesh is not None:
            _assert_kv_split(state, mesh)
        outs = []
        for t in range(FRAMES):
            state, out = xsv_jax.stream_step(params, state, video[:, t], config=CONFIG, cache=cache, mesh=mesh)
            outs.append(jax.tree.map(np.asarray, out))
        return outs, state

    ref, ref_state = run(None)
    before = stream.compiled_programs()
    got, state = run(mesh)
    assert stream.compiled_programs() == before + 1  # one compilation for every frame
    for o, r in zip(got, ref):
        _assert_same(o, r, RTOL["data2_model2"])
    for g, w in zip(_kept_ids(state), _kept_ids(ref_state)):
        np.testing.assert_array_equal(g, w)
    _assert_kv_split(state, mesh)  # the steps keep the caches split
    # compiled ahead of time on the mesh: the same program, placed the same way
    state = xsv_jax.init_state(CONFIG, cache, image_hw=HW, batch=BATCH, mesh=mesh)
    step = xsv_jax.compile_step(params, state, video[:, 0], config=CONFIG, cache=cache, mesh=mesh)
    for t in range(FRAMES):
        state, out = step(params, state, video[:, t])
        for k in out:
            np.testing.assert_array_equal(np.asarray(out[k]), got[t][k], err_msg=k)
    _assert_kv_split(state, mesh)


@on_mesh
def test_stream_chunk_on_mesh_equals_one_device(params, video, baselines):
    """All the frames in one stream_chunk call on both axes: the one-device scan's outputs."""
    cache, mesh = CACHES["xstream"], xsv_jax.make_mesh(2, 2)
    ref, ref_ids, _ = baselines("xstream")
    # sized by the stream as the scan sizes its state (the budget-sized state: the step test above)
    state = xsv_jax.init_state(CONFIG, cache, image_hw=HW, batch=BATCH, mesh=mesh, max_frames=FRAMES)
    state, out = xsv_jax.stream_chunk(params, state, video, config=CONFIG, cache=cache, mesh=mesh)
    _assert_same(out, ref, RTOL["data2_model2"])
    for got, want in zip(_kept_ids(state), ref_ids):
        np.testing.assert_array_equal(got, want)
    _assert_kv_split(state, mesh)


@on_mesh
def test_int4_on_a_model_axis_steps_as_one_device(params, video):
    """Each step from the same incoming INT4 cache: the float bound, the same kept ids, and
    caches within one quantization step per element (the INT4 note at the top)."""
    cache = CACHES["xstream_int4"]
    mesh = xsv_jax.make_mesh(2, 2)
    state = xsv_jax.init_state(CONFIG, cache, image_hw=HW, batch=BATCH)
    for t in range(FRAMES):
        state = jax.tree.map(np.asarray, state)  # the steps donate (delete) their input
        got_state, got = xsv_jax.stream_step(params, state, video[:, t], config=CONFIG, cache=cache, mesh=mesh)
        ref_state, ref = xsv_jax.stream_step(params, state, video[:, t], config=CONFIG, cache=cache)
        _assert_same(got, ref, RTOL["data2_model2"])
        for g, w in zip(_kept_ids(got_state), _kept_ids(ref_state)):
            np.testing.assert_array_equal(g, w)
        _assert_caches_differ_at_most_one_step(got_state, ref_state, RTOL["data2_model2"])
        state = ref_state  # the next step starts from the same cache
    _assert_kv_split(got_state, mesh)


@on_mesh
def test_forward_on_mesh_equals_one_device(params, video):
    mesh_name = "data2_model2"  # both axes: the batch split and the Megatron blocks
    data, model = MESHES[mesh_name]
    n = BATCH // data  # one-device calls on the block of streams of each data device
    runs = [xsv_jax.forward(params, video[i : i + n], config=CONFIG, causal=True) for i in range(0, BATCH, n)]
    ref = {k: np.concatenate([np.asarray(r[k]) for r in runs]) for k in FLOAT_OUTPUTS}
    mesh = xsv_jax.make_mesh(data, model)
    out = xsv_jax.forward(params, video, config=CONFIG, causal=True, mesh=mesh)
    for name in FLOAT_OUTPUTS:
        assert _rel_err(out[name], ref[name]) <= RTOL[mesh_name], name
    assert out["depth"].sharding.is_equivalent_to(NamedSharding(mesh, P("data")), out["depth"].ndim)


def test_rule_table_splits_blocks_megatron_style():
    def spec(path, shape):
        return sharding.param_spec(path, shape, {"data": 2, "model": 4})

    # Dense kernels are [out, in]: qkv / fc1 split their rows (outputs), proj / fc2 their columns.
    assert spec("aggregator/global_blocks_1/attn/qkv/kernel", (768, 256)) == P("model")
    assert spec("aggregator/global_blocks_1/attn/qkv/bias", (768,)) == P("model")
    assert spec("camera_head/trunk_0/attn/proj/kernel", (512, 512)) == P(None, "model")
    assert spec("aggregator/patch_embed/blocks_1/mlp/fc1/kernel", (512, 256)) == P("model")
    assert spec("aggregator/frame_blocks_0/mlp/fc2/kernel", (256, 512)) == P(None, "model")
    assert spec("aggregator/frame_blocks_0/mlp/fc2/bias", (256,)) == P()  # added after the reduce
    assert spec("aggregator/frame_blocks_0/norm1/scale", (256,)) == P()
    assert spec("depth_head/projects_0/kernel", (1, 1, 512, 12)) == P()
    assert spec("aggregator/frame_blocks_0/mlp/fc1/kernel", (6, 256)) == P()  # 4 does not divide 6


@on_mesh
def test_load_pretrained_places_each_leaf_on_the_mesh(tmp_path, params):
    save_params(params, tmp_path / PARAMS_FILE)
    (tmp_path / CONFIG_FILE).write_text(CONFIG.to_json())
    mesh = xsv_jax.make_mesh(1, 4)
    loaded, config = xsv_jax.load_pretrained(tmp_path, mesh=mesh)
    assert config == CONFIG
    qkv = loaded["aggregator"]["global_blocks_0"]["attn"]["qkv"]["kernel"]
    assert qkv.sharding.spec == P("model")
    assert {s.data.shape for s in qkv.addressable_shards} == {(768 // 4, 256)}
    norm = loaded["aggregator"]["global_blocks_0"]["norm1"]["scale"]
    assert norm.sharding.is_fully_replicated and len(norm.sharding.device_set) == DEVICES
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@on_mesh
def test_make_mesh_shapes_and_errors():
    assert dict(xsv_jax.make_mesh().shape) == {"data": DEVICES, "model": 1}
    assert dict(xsv_jax.make_mesh(model=2).shape) == {"data": 2, "model": 2}
    with pytest.raises(ValueError, match="needs"):
        xsv_jax.make_mesh(4, 2)
