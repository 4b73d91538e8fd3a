"""Sharded runs on 8 host devices against the one-device run.

The rest of the suite sees one device, so ``test_suite_on_forced_host_devices`` runs this
module again in a child pytest process with ``XLA_FLAGS=--xla_force_host_platform_device_count=8``;
there (and only there) the mesh tests run.
"""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec as P

import xsv_jax
from xsv_jax import sharding, stream
from xsv_jax.loading.converted import CONFIG_FILE, PARAMS_FILE, save_params

DEVICES = 8
CHILD_ENV = "XSV_SHARDING_CHILD"
IN_CHILD = os.environ.get(CHILD_ENV) == "1"
on_mesh = pytest.mark.skipif(not IN_CHILD, reason="runs in the child process of test_suite_on_forced_host_devices")

# 4 aggregator heads of 64 and 4 camera-trunk heads of 128, so 4-way model parallel splits heads
CONFIG = xsv_jax.ModelConfig.tiny(width=256, depth=2, camera_heads=4)
HW = (28, 42)                  # 2 x 3 patches: 11 tokens per frame
BATCH, FRAMES = 4, 4
CACHES = {
    "unbounded": xsv_jax.CacheConfig(policy="unbounded", record_ids=True),
    "xstream": xsv_jax.CacheConfig(policy="xstream", max_tokens=24, pool_size=4, quant=None, record_ids=True),
    "xstream_int4": xsv_jax.CacheConfig(policy="xstream", max_tokens=24, pool_size=4, quant="KCVT",
                                        group_size=16, record_ids=True),
}
MESHES = {"data4": (4, 1), "model2": (1, 2), "model4": (1, 4), "data2_model2": (2, 2)}
RTOL = {"data4": 1e-6, "model2": 1e-5, "model4": 1e-5, "data2_model2": 1e-5}   # the bounds
# Under a model axis the all-reduces after attn.proj and mlp.fc2 change the last bits of the
# residual stream; an INT4 code at a rounding boundary then flips by one quantization step,
# which moves a near-tie of the pruning scores and the outputs by ~1e-5 (as a different batch
# size does on one device). For INT4 caches on a model axis: this bound, and no id check.
RTOL_INT4_MODEL = 1e-4
FLOAT_OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def test_suite_on_forced_host_devices():
    if IN_CHILD:          # the child runs the tests below; returning keeps its summary skip-free
        return
    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={DEVICES}").strip()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}    # not an xdist worker
    env.update(XLA_FLAGS=flags, JAX_PLATFORMS="cpu", **{CHILD_ENV: "1"})
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__],
                          env=env, capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    report = proc.stdout[-8000:] + proc.stderr[-2000:]
    assert proc.returncode == 0, report
    summary = proc.stdout.strip().splitlines()[-1]
    assert "passed" in summary and "skipped" not in summary and "deselected" not in summary, report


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


@pytest.fixture(scope="module")
def params():
    return xsv_jax.random_params(CONFIG, seed=0)


@pytest.fixture(scope="module")
def video():
    return np.random.default_rng(1).random((BATCH, FRAMES, *HW, 3), dtype=np.float32)


@pytest.fixture(scope="module")
def baselines(params, video):
    """One-device runs, computed on demand: ``get(cache_name, blocks)`` streams the batch in
    ``blocks`` calls of ``BATCH // blocks`` streams (the block each ``data`` device holds) and
    gives the outputs and the kept ids of every layer, concatenated over the batch.

    XLA compiles a different program for each batch size, whose rounding differs in the last
    bits (amplified by INT4 codes near a rounding boundary); a data-parallel run is the
    one-device program on each block, so it is compared with the same blocks."""
    done = {}

    def get(cache_name, blocks):
        if (cache_name, blocks) not in done:
            n = BATCH // blocks
            runs = [stream.stream_scan(params, video[i:i + n], config=CONFIG, cache=CACHES[cache_name],
                                       return_state=True) for i in range(0, BATCH, n)]
            out = {k: np.concatenate([np.asarray(o[k]) for o, _ in runs]) for k in FLOAT_OUTPUTS}
            out["cache_len"] = runs[0][0]["cache_len"]
            ids = [np.concatenate(layer_ids) for layer_ids in zip(*[_kept_ids(s) for _, s in runs])]
            done[cache_name, blocks] = out, ids
        return done[cache_name, blocks]
    return get


@on_mesh
def test_child_sees_eight_devices():
    assert jax.device_count() == DEVICES


@on_mesh
@pytest.mark.parametrize("mesh_name", list(MESHES))
@pytest.mark.parametrize("cache_name", list(CACHES))
def test_stream_scan_on_mesh_equals_one_device(params, video, baselines, cache_name, mesh_name):
    data, model = MESHES[mesh_name]
    ref, ref_ids = baselines(cache_name, data)
    mesh = xsv_jax.make_mesh(data, model)
    out, state = xsv_jax.stream_scan(params, video, config=CONFIG, cache=CACHES[cache_name],
                                     return_state=True, mesh=mesh)
    int4_on_model = CACHES[cache_name].quant is not None and model > 1
    _assert_same(out, ref, RTOL_INT4_MODEL if int4_on_model else RTOL[mesh_name])
    if not int4_on_model:
        for got, want in zip(_kept_ids(state), ref_ids):
            np.testing.assert_array_equal(got, want)
    # the final caches stay laid out on the mesh: batch over data, heads over model
    k = state.global_kv[0].k
    leaf = k if isinstance(k, jax.Array) else k.codes
    want = NamedSharding(mesh, sharding.fit_spec(leaf.shape, P("data", "model"), dict(mesh.shape)))
    assert leaf.sharding.is_equivalent_to(want, leaf.ndim)


@on_mesh
def test_stream_scan_on_mesh_compiles_once_per_shape(params, video):
    mesh = xsv_jax.make_mesh(2, 2)
    cache = CACHES["xstream_int4"]
    xsv_jax.stream_scan(params, video, config=CONFIG, cache=cache, mesh=mesh)
    before = stream._scan_jit._cache_size()
    xsv_jax.stream_scan(params, video[:, ::-1].copy(), config=CONFIG, cache=cache, mesh=mesh)
    xsv_jax.stream_scan(params, video * 0.5, config=CONFIG, cache=cache, mesh=mesh)
    assert stream._scan_jit._cache_size() == before


@on_mesh
def test_stream_step_on_mesh_equals_one_device(params, video):
    cache = CACHES["xstream"]
    mesh = xsv_jax.make_mesh(2, 2)

    def run(mesh):
        state = xsv_jax.init_state(CONFIG, cache, image_hw=HW, batch=BATCH, mesh=mesh)
        outs = []
        for t in range(FRAMES):
            state, out = xsv_jax.stream_step(params, state, video[:, t], config=CONFIG, cache=cache, mesh=mesh)
            outs.append(jax.tree.map(np.asarray, out))
        return outs, state

    ref, ref_state = run(None)
    before = stream._step_jit._cache_size()
    got, state = run(mesh)
    assert stream._step_jit._cache_size() == before + 1         # one compilation for every frame
    for o, r in zip(got, ref):
        _assert_same(o, r, RTOL["data2_model2"])
    for g, w in zip(_kept_ids(state), _kept_ids(ref_state)):
        np.testing.assert_array_equal(g, w)
    k = state.global_kv[0].k
    assert k.sharding.is_equivalent_to(NamedSharding(mesh, P("data", "model")), k.ndim)


@on_mesh
@pytest.mark.parametrize("mesh_name", ["data4", "data2_model2"])
def test_forward_on_mesh_equals_one_device(params, video, mesh_name):
    data, model = MESHES[mesh_name]
    n = BATCH // data                      # one-device calls on each data device's block (see baselines)
    runs = [xsv_jax.forward(params, video[i:i + n], config=CONFIG, causal=True) for i in range(0, BATCH, n)]
    ref = {k: np.concatenate([np.asarray(r[k]) for r in runs]) for k in FLOAT_OUTPUTS}
    mesh = xsv_jax.make_mesh(data, model)
    out = xsv_jax.forward(params, video, config=CONFIG, causal=True, mesh=mesh)
    for name in FLOAT_OUTPUTS:
        assert _rel_err(out[name], ref[name]) <= RTOL[mesh_name], name
    assert out["depth"].sharding.is_equivalent_to(NamedSharding(mesh, P("data")), out["depth"].ndim)


def _kv_leaves(state):
    return [(layer.k, layer.v) for layer in state.global_kv + state.camera_kv]


@on_mesh
@pytest.mark.parametrize("cache_name", ["unbounded", "xstream_int4"])
def test_model_axis_divides_per_device_cache_bytes(params, video, cache_name):
    cache = CACHES[cache_name]
    mesh = xsv_jax.make_mesh(1, 4)
    state = xsv_jax.init_state(CONFIG, cache, image_hw=HW, batch=1, max_frames=FRAMES, mesh=mesh)
    total = xsv_jax.cache_nbytes(state)
    kv_total = sum(x.nbytes for x in jax.tree.leaves(_kv_leaves(state)) if x.ndim == 4)
    kv_device = sum(sharding.per_device_nbytes(x) for x in jax.tree.leaves(_kv_leaves(state)) if x.ndim == 4)
    assert kv_total > 0 and kv_device * 4 == kv_total
    assert sharding.per_device_nbytes((state.global_kv, state.camera_kv)) < total["total"] / 2
    state, _ = xsv_jax.stream_step(params, state, video[0, 0], config=CONFIG, cache=cache, mesh=mesh)
    kv_after = sum(sharding.per_device_nbytes(x) for x in jax.tree.leaves(_kv_leaves(state)) if x.ndim == 4)
    assert kv_after == kv_device                                  # the step keeps the cache split


def test_rule_table_splits_blocks_megatron_style():
    def spec(path, shape):
        return sharding.param_spec(path, shape, {"data": 2, "model": 4})

    assert spec("aggregator/global_blocks_1/attn/qkv/kernel", (256, 768)) == P(None, "model")
    assert spec("aggregator/global_blocks_1/attn/qkv/bias", (768,)) == P("model")
    assert spec("camera_head/trunk_0/attn/proj/kernel", (512, 512)) == P("model")
    assert spec("aggregator/patch_embed/blocks_1/mlp/fc1/kernel", (256, 512)) == P(None, "model")
    assert spec("aggregator/frame_blocks_0/mlp/fc2/kernel", (512, 256)) == P("model")
    assert spec("aggregator/frame_blocks_0/mlp/fc2/bias", (256,)) == P()         # added after the reduce
    assert spec("aggregator/frame_blocks_0/norm1/scale", (256,)) == P()
    assert spec("depth_head/projects_0/kernel", (1, 1, 512, 12)) == P()
    assert spec("aggregator/frame_blocks_0/mlp/fc1/kernel", (256, 6)) == P()     # 4 does not divide 6


@on_mesh
def test_load_pretrained_places_each_leaf_on_the_mesh(tmp_path, params):
    save_params(params, tmp_path / PARAMS_FILE)
    (tmp_path / CONFIG_FILE).write_text(CONFIG.to_json())
    mesh = xsv_jax.make_mesh(2, 4)
    loaded, config = xsv_jax.load_pretrained(tmp_path, mesh=mesh)
    assert config == CONFIG
    qkv = loaded["aggregator"]["global_blocks_0"]["attn"]["qkv"]["kernel"]
    assert qkv.sharding.spec == P(None, "model")
    assert {s.data.shape for s in qkv.addressable_shards} == {(256, 768 // 4)}
    norm = loaded["aggregator"]["global_blocks_0"]["norm1"]["scale"]
    assert norm.sharding.is_fully_replicated and len(norm.sharding.device_set) == DEVICES
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@on_mesh
def test_make_mesh_shapes_and_errors():
    assert dict(xsv_jax.make_mesh().shape) == {"data": DEVICES, "model": 1}
    assert dict(xsv_jax.make_mesh(model=4).shape) == {"data": 2, "model": 4}
    with pytest.raises(ValueError, match="needs"):
        xsv_jax.make_mesh(4, 4)
