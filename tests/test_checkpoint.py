"""Checkpoint conversion: the key map, strict reports, xsv-convert and load_pretrained."""

import json
import math
import os
import re
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

import xsv_jax
from conftest import fixture_path, load_json, load_npz, rel_err, tiny_path
from convert.cli import main as convert_main
from xsv_jax.loading import (
    CheckpointMismatchError,
    CorruptCheckpointError,
    flatten,
    load_params,
    open_checkpoint,
    params_to_state_dict,
    read_pth,
    read_safetensors,
    save_params,
    state_dict_to_params,
)
from xsv_jax.loading.converted import remove_stale_partials
from xsv_jax.loading.keymap import TRANSFORMS, flax_path_to_torch, torch_key_to_flax
from xsv_jax.testing.pth_writer import write_state_dict_pth


@pytest.fixture(scope="module")
def tiny_config():
    return xsv_jax.ModelConfig.from_reference(load_json("config.json"))


@pytest.fixture(scope="module")
def tiny_sd():
    return read_pth(tiny_path("weights.pth"))


def test_keymap_table_rules():
    t = torch_key_to_flax("aggregator.frame_blocks.3.attn.qkv.weight", 2)
    assert t.path == ("aggregator", "frame_blocks_3", "attn", "qkv", "kernel")  # held per layer
    w = np.arange(6.0).reshape(3, 2)  # nn.Linear [out, in], kept as it is
    np.testing.assert_array_equal(t.transform(w), w)
    t = torch_key_to_flax("depth_head.resize_layers.0.weight", 4)
    assert t.path == ("depth_head", "resize_layers_0", "kernel")
    w = np.arange(2 * 3 * 4 * 4).reshape(2, 3, 4, 4)  # ConvTranspose [in, out, kh, kw]
    assert t.transform(w).shape == (4, 4, 2, 3)
    t = torch_key_to_flax("depth_head.scratch.output_conv2.2.weight", 4)
    assert t.path == ("depth_head", "scratch", "output_conv2_2", "kernel")
    assert t.transform(np.zeros((4, 32, 1, 1))).shape == (1, 1, 32, 4)  # Conv [out,in,kh,kw] -> HWIO
    t = torch_key_to_flax("camera_head.trunk_norm.weight", 1)
    assert t.path[-1] == "scale"
    t = torch_key_to_flax("aggregator.patch_embed.blocks.1.ls2.gamma", 1)
    assert t.path == ("aggregator", "patch_embed", "blocks_1", "ls2", "gamma")
    assert flax_path_to_torch(t.path, 1)[0] == "aggregator.patch_embed.blocks.1.ls2.gamma"
    assert len(TRANSFORMS) <= 8  # one small table


def test_full_manifest_maps_to_released_model_without_allocating():
    manifest = json.loads(fixture_path("streamvggt_full_keys.json").read_text())
    shapes = {e["name"]: jax.ShapeDtypeStruct(tuple(e["shape"]), np.float32) for e in manifest["keys"]}
    assert len(shapes) == manifest["num_keys"]
    expected = xsv_jax.abstract_params(xsv_jax.ModelConfig())
    params, report = state_dict_to_params(shapes, expected, shapes_only=True)
    assert report["num_params"] == manifest["total_params"]
    assert len(report["loaded"]) == manifest["num_keys"] and not report["missing"] and not report["unexpected"]
    covered = {p for p in flatten(params)}
    assert covered == set(flatten(expected))  # every parameter of the model is covered
    without_track = xsv_jax.abstract_params(xsv_jax.ModelConfig(track_head=None))
    _, rep = state_dict_to_params(shapes, without_track, skip=("track_head",), shapes_only=True)
    assert rep["num_params"] == sum(math.prod(s.shape) for k, s in shapes.items() if not k.startswith("track_head."))


def test_pth_and_safetensors_convert_to_identical_params(tiny_config, tiny_sd):
    expected = xsv_jax.abstract_params(tiny_config)
    a, _ = state_dict_to_params(tiny_sd, expected)
    b, _ = state_dict_to_params(read_safetensors(tiny_path("weights.safetensors")), expected)
    fa, fb = flatten(a), flatten(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k])


def test_state_dict_round_trip_is_exact(tiny_config, tiny_sd):
    params, _ = state_dict_to_params(tiny_sd, xsv_jax.abstract_params(tiny_config))
    back = params_to_state_dict(params)
    assert set(back) == set(tiny_sd)
    for k, v in tiny_sd.items():
        np.testing.assert_array_equal(back[k], v)


def test_params_safetensors_round_trip_is_exact(tmp_path, tiny_config, tiny_sd):
    params, _ = state_dict_to_params(tiny_sd, xsv_jax.abstract_params(tiny_config))
    save_params(params, tmp_path / "p.safetensors")
    again = load_params(tmp_path / "p.safetensors")
    fa, fb = flatten(params), flatten(again)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k])
        assert fb[k].dtype == fa[k].dtype


def _dense_kernels(flat):
    return [k for k, v in flat.items() if k[-1] == "kernel" and v.ndim == 2]


def test_params_file_of_the_old_layout_loads_transposed(tmp_path, tiny_config, tiny_sd):
    """A params file of xsv_jax 0.1 (no layout metadata, dense kernels [in, out]) loads into
    the same params as the current layout, shape-checked against the model before reading."""
    from safetensors import safe_open
    from safetensors.numpy import save_file

    from xsv_jax.loading.converted import LAYOUT, LAYOUT_KEY

    params, _ = state_dict_to_params(tiny_sd, xsv_jax.abstract_params(tiny_config))
    flat = flatten(params)
    dense = _dense_kernels(flat)
    assert dense and any(flat[k].shape[0] != flat[k].shape[1] for k in dense)
    save_params(params, tmp_path / "new.safetensors")
    with safe_open(str(tmp_path / "new.safetensors"), framework="np") as f:
        assert f.metadata() == {LAYOUT_KEY: LAYOUT}
    old = {"/".join(k): np.ascontiguousarray(v.T if k in dense else v) for k, v in flat.items()}
    save_file(old, str(tmp_path / "old.safetensors"))
    again = flatten(load_params(tmp_path / "old.safetensors", xsv_jax.abstract_params(tiny_config)))
    assert again.keys() == flat.keys()
    for k in flat:
        np.testing.assert_array_equal(again[k], flat[k])
    # Read as the current layout, the same file would not match the model's shapes.
    save_file(old, str(tmp_path / "mislabelled.safetensors"), metadata={LAYOUT_KEY: LAYOUT})
    with pytest.raises(CheckpointMismatchError):
        load_params(tmp_path / "mislabelled.safetensors", xsv_jax.abstract_params(tiny_config))
    save_file(old, str(tmp_path / "future.safetensors"), metadata={LAYOUT_KEY: "blocked"})
    with pytest.raises(CorruptCheckpointError, match="layout 'blocked'"):
        load_params(tmp_path / "future.safetensors")


def _mismatch(sd, config, **kw):
    with pytest.raises(CheckpointMismatchError) as err:
        state_dict_to_params(sd, xsv_jax.abstract_params(config), **kw)
    return err.value


def test_missing_extra_and_misshaped_keys_are_all_reported_together(tiny_config, tiny_sd):
    sd = dict(tiny_sd)
    del sd["camera_head.embed_pose.bias"]
    del sd["aggregator.global_blocks.2.attn.proj.weight"]
    sd["depth_head.extra.weight"] = np.zeros((3, 3), np.float32)
    sd["point_head.norm.weight"] = np.zeros((7,), np.float32)
    e = _mismatch(sd, tiny_config)
    assert "camera_head.embed_pose.bias" in e.missing
    assert "aggregator.global_blocks.2.attn.proj.weight" in e.missing
    assert e.unexpected == ["depth_head.extra.weight"]
    assert len(e.mismatched) == 1 and "point_head.norm.weight" in e.mismatched[0]
    assert "2 missing, 1 unexpected, 1 mis-shaped" in str(e)


def test_skip_and_non_strict(tiny_config, tiny_sd):
    sd = {k: v for k, v in tiny_sd.items() if not k.startswith("track_head.")}
    _mismatch(sd, tiny_config)  # strict: the track head is missing
    params, report = state_dict_to_params(
        sd, xsv_jax.abstract_params(tiny_config.replace(track_head=None)), skip=("track_head",)
    )
    assert "track_head" not in params and not report["missing"]
    params, report = state_dict_to_params(sd, xsv_jax.abstract_params(tiny_config), strict=False)
    assert report["missing"] and all(k.startswith("track_head.") for k in report["missing"])
    assert "aggregator" in params


def test_convert_cli_and_load_pretrained_stream_parity(tmp_path, tiny_config):
    out = tmp_path / "converted"
    rc = convert_main([str(tiny_path("weights.pth")), str(out), "--config", str(tiny_path("config.json")), "--quiet"])
    assert rc == 0
    assert {p.name for p in out.iterdir()} == {"params.safetensors", "config.json", "report.json"}
    report = json.loads((out / "report.json").read_text())
    summary = load_json("summary.json")
    assert report["num_keys_loaded"] == summary["n_state_dict_keys"] and report["num_params"] == summary["n_params"]
    assert re.fullmatch(r"[0-9a-f]{64}", report["sha256"])
    params, config = xsv_jax.load_pretrained(out)
    assert config == tiny_config
    direct, config2 = xsv_jax.load_pretrained(tiny_path("weights.safetensors"), tiny_config)
    for k, v in flatten(direct).items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(flatten(params)[k]))
    images = load_npz("inputs.npz")["images"].transpose(0, 2, 3, 1)[:3]
    ours = xsv_jax.stream_scan(params, images, config=config, cache=xsv_jax.CacheConfig(policy="unbounded"))
    ref = load_npz("streamvggt_stream.npz")
    assert rel_err(ours["depth"], ref["depth"][:3]) <= 1e-5
    assert rel_err(ours["pose_enc"], ref["pose_enc"][:3]) <= 1e-5


def test_load_pretrained_skip_drops_head(tmp_path, tiny_config):
    params, config = xsv_jax.load_pretrained(tiny_path("weights.pth"), tiny_config, skip=("track_head",))
    assert "track_head" not in params and config.track_head is None
    with pytest.raises(ValueError, match="only heads"):
        xsv_jax.load_pretrained(tiny_path("weights.pth"), tiny_config, skip=("aggregator",))


def _convert_fails(tmp_path, capsys, checkpoint, *extra):
    out = tmp_path / "out"
    rc = convert_main([str(checkpoint), str(out), "--quiet", *extra])
    err = capsys.readouterr().err
    assert rc != 0
    assert not out.exists(), "a failed conversion must not leave a partial OUT_DIR"
    assert not list(tmp_path.glob(".out.*")), "temporary directory left behind"
    first = err.strip().splitlines()[0]
    assert first.startswith("xsv-convert: error: ")
    return first


def test_cli_bad_inputs(tmp_path, capsys, monkeypatch, tiny_sd):
    cfg = str(tiny_path("config.json"))
    # a malicious pickle is refused and never executed. pickle names os.system by its
    # defining module, posix (nt on Windows): that is what a live payload calls, so patch it
    import pickle
    import zipfile

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    payload = pickle.dumps({"w": Evil()}, protocol=2)
    evil = tmp_path / "evil.pth"
    with zipfile.ZipFile(evil, "w") as zf:
        zf.writestr("archive/data.pkl", payload)
        zf.writestr("archive/version", "3\n")
    called = []
    monkeypatch.setattr(sys.modules[os.system.__module__], "system", lambda *a: called.append(a))
    pickle.loads(payload)
    assert called == [("echo pwned",)]  # the payload is live
    called.clear()
    msg = _convert_fails(tmp_path, capsys, evil, "--config", cfg)
    assert f"'{os.system.__module__}.system', which a tensor state_dict never needs" in msg and not called
    # truncated zip
    raw = tiny_path("weights.pth").read_bytes()
    (tmp_path / "trunc.pth").write_bytes(raw[: len(raw) // 2])
    _convert_fails(tmp_path, capsys, tmp_path / "trunc.pth", "--config", cfg)
    # not a checkpoint
    (tmp_path / "notes.txt").write_text("hello")
    _convert_fails(tmp_path, capsys, tmp_path / "notes.txt", "--config", cfg)
    # missing key, extra key, mis-shaped tensor
    for name, change in (
        ("missing", lambda sd: sd.pop("depth_head.norm.bias")),
        ("extra", lambda sd: sd.__setitem__("depth_head.foo", np.zeros(2, np.float32))),
        ("shape", lambda sd: sd.__setitem__("depth_head.norm.bias", np.zeros(5, np.float32))),
    ):
        sd = dict(tiny_sd)
        change(sd)
        write_state_dict_pth(sd, tmp_path / f"{name}.pth")
        msg = _convert_fails(tmp_path, capsys, tmp_path / f"{name}.pth", "--config", cfg)
        assert "does not match" in msg
    # wrong --config: the released architecture does not fit the tiny weights; a broken JSON file
    _convert_fails(tmp_path, capsys, tiny_path("weights.pth"))
    (tmp_path / "bad.json").write_text("{not json")
    msg = _convert_fails(tmp_path, capsys, tiny_path("weights.pth"), "--config", str(tmp_path / "bad.json"))
    assert "JSON" in msg
    # a missing checkpoint path
    _convert_fails(tmp_path, capsys, tmp_path / "nope.pth", "--config", cfg)


def test_cli_safetensors_input_with_skip(tmp_path, tiny_config):
    out = tmp_path / "converted"
    stale = tmp_path / f".converted.xsv-partial-{_dead_pid()}-abc"
    stale.mkdir()
    (stale / "params.safetensors").write_bytes(b"partial")
    rc = convert_main(
        [
            str(tiny_path("weights.safetensors")),
            str(out),
            "--config",
            str(tiny_path("config.json")),
            "--skip",
            "track_head",
            "--quiet",
        ]
    )
    assert rc == 0
    assert not stale.exists(), "the partial directory of a killed conversion is removed"
    keys = list(open_checkpoint(tiny_path("weights.safetensors")))
    track = [k for k in keys if k.startswith("track_head.")]
    assert track
    report = json.loads((out / "report.json").read_text())
    assert report["num_keys_loaded"] == len(keys) - len(track) and report["skipped"] == track
    params, config = xsv_jax.load_pretrained(out)
    assert config == tiny_config.replace(track_head=None) and "track_head" not in params


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", ""])
    proc.wait()
    return proc.pid


def test_stale_partials_of_dead_conversions_only_are_removed(tmp_path):
    out = tmp_path / "out"
    dead = tmp_path / f".out.xsv-partial-{_dead_pid()}-x1"
    alive = tmp_path / f".out.xsv-partial-{os.getpid()}-x2"
    other = tmp_path / f".other.xsv-partial-{_dead_pid()}-x3"
    for d in (dead, alive, other):
        d.mkdir()
    assert remove_stale_partials(out) == [dead]
    assert not dead.exists() and alive.exists() and other.exists()


_SIGTERM_MIDWAY = """
import os, signal, sys, time
import xsv_jax.loading.converted as converted
from convert.cli import main

save = converted.save_params

def save_then_terminate(params, path):
    save(params, path)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(120)

converted.save_params = save_then_terminate
sys.exit(main(sys.argv[1:]))
"""


def test_sigterm_during_conversion_leaves_no_partial_directory(tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([os.getcwd(), *sys.path]))
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            _SIGTERM_MIDWAY,
            str(tiny_path("weights.pth")),
            str(out),
            "--config",
            str(tiny_path("config.json")),
            "--quiet",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr[-2000:]
    assert "terminated by signal" in proc.stderr
    assert not out.exists() and not list(tmp_path.glob(".out.*"))


@pytest.mark.parametrize(
    "change,match",
    [
        (lambda c: c["aggregator"].__setitem__("num_heads", 0), r"aggregator\.num_heads must be an integer in \[1, "),
        (lambda c: c["aggregator"].__setitem__("depth", 10**9), r"aggregator\.depth must be an integer in \[1, "),
        (lambda c: c["patch_embed"].__setitem__("embed_dim", 2**70), r"patch_embed\.embed_dim must be an integer"),
        (
            lambda c: c["camera_head"].__setitem__("mystery", 1),
            r"config section 'camera_head' has unknown keys \['mystery'\]",
        ),
        (lambda c: c.__setitem__("extra", {}), r"model config has unknown sections \['extra'\]"),
        (lambda c: c["depth_head"].__setitem__("features", "wide"), r"depth_head\.features must be an integer"),
    ],
)
def test_converted_directory_config_is_validated_first(tmp_path, tiny_config, change, match):
    d = tmp_path / "converted"
    d.mkdir()
    (d / "params.safetensors").write_bytes(b"never read: the config fails first")
    cfg = json.loads(tiny_config.to_json())
    change(cfg)
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CorruptCheckpointError, match="config.json' is not a valid model config: " + match):
        xsv_jax.load_pretrained(d)
