"""Released weights by name (xsv_jax.loading.hub), offline: a Hugging Face cache laid out on disk as
the hub lays it out, holding the tiny fixture checkpoint, read through the real hf_hub_download."""

import json
import os
import pathlib
import shutil

import numpy as np
import pytest

import xsv_jax
from conftest import count_calls, load_json, tiny_path
from xsv_jax.cli import stream as cli
from xsv_jax.loading import CheckpointError, CheckpointMismatchError, HubCheckpointNotFoundError, flatten, hub
from xsv_jax.loading.converted import sha256_of

huggingface_hub = pytest.importorskip("huggingface_hub", reason="the hub extra (huggingface_hub) is not installed")

COMMIT = "0123456789abcdef0123456789abcdef01234567"


def make_hub_cache(cache: pathlib.Path, repo_id: str, filename: str, source: pathlib.Path) -> pathlib.Path:
    """Lays ``source`` out as the hub does: blobs/<sha256>, snapshots/<commit>/<file> -> blob, refs/main."""
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    sha = sha256_of(source)
    (repo / "blobs").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, repo / "blobs" / sha)
    link = repo / "snapshots" / COMMIT / filename
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(os.path.relpath(repo / "blobs" / sha, link.parent))
    (repo / "refs").mkdir(exist_ok=True)
    (repo / "refs" / "main").write_text(COMMIT)
    return link


@pytest.fixture(scope="module")
def tiny_config():
    return xsv_jax.ModelConfig.from_reference(load_json("config.json"))


@pytest.fixture
def offline(tmp_path, monkeypatch):
    """An offline hub cache (empty), this project's cache, and the hub's download counted."""
    hf_cache, xsv_cache = tmp_path / "hf", tmp_path / "xsv"
    hf_cache.mkdir()
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(hf_cache))
    monkeypatch.setenv(hub.CACHE_ENV, str(xsv_cache))
    return {"hf": hf_cache, "xsv": xsv_cache, "downloads": count_calls(monkeypatch, huggingface_hub, "hf_hub_download")}


def test_load_pretrained_by_name_converts_once(offline, monkeypatch, tiny_config):
    make_hub_cache(offline["hf"], "lch01/StreamVGGT", "checkpoints.pth", tiny_path("weights.pth"))
    conversions = count_calls(monkeypatch, hub, "convert_checkpoint")
    params, config = xsv_jax.load_pretrained("lch01/StreamVGGT", tiny_config)
    assert config == tiny_config and conversions["n"] == 1 and offline["downloads"]["n"] == 1
    # keyed by the downloaded file's sha256, under $XSV_CACHE
    out = offline["xsv"] / "converted" / sha256_of(tiny_path("weights.pth"))
    assert {p.name for p in out.iterdir()} == {"params.safetensors", "config.json", "report.json"}
    assert json.loads((out / "report.json").read_text())["sha256"] == out.name
    direct, _ = xsv_jax.load_pretrained(tiny_path("weights.pth"), tiny_config)
    for k, v in flatten(direct).items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(flatten(params)[k]))

    stamp = (out / "params.safetensors").stat().st_mtime_ns
    again, config2 = xsv_jax.load_pretrained("hf:lch01/StreamVGGT", skip=("track_head",))  # config.json
    assert conversions["n"] == 1 and offline["downloads"]["n"] == 2  # looked up again, not reconverted
    assert (out / "params.safetensors").stat().st_mtime_ns == stamp
    assert config2 == tiny_config.replace(track_head=None) and "track_head" not in again
    np.testing.assert_array_equal(
        np.asarray(again["aggregator"]["camera_token"]), np.asarray(params["aggregator"]["camera_token"])
    )


def test_vggt_name_reads_model_pt(offline, tiny_config):
    make_hub_cache(offline["hf"], "facebook/VGGT-1B", "model.pt", tiny_path("weights.pth"))
    params, config = xsv_jax.load_pretrained("facebook/VGGT-1B", tiny_config, skip=("track_head",))
    assert config.track_head is None and "aggregator" in params
    assert (offline["xsv"] / "converted" / sha256_of(tiny_path("weights.pth")) / "params.safetensors").is_file()


def test_name_not_in_offline_cache_is_one_clear_line(offline):
    with pytest.raises(HubCheckpointNotFoundError) as info:
        xsv_jax.load_pretrained("lch01/StreamVGGT")
    message = str(info.value)
    assert isinstance(info.value, CheckpointError) and "\n" not in message
    assert "lch01/StreamVGGT" in message and "checkpoints.pth" in message and "hf download" in message
    assert "HF_HUB_OFFLINE" in message
    assert not (offline["xsv"] / "converted").exists()


def test_parse_hub_spec():
    assert hub.parse_hub_spec("hf:lch01/StreamVGGT") == ("lch01/StreamVGGT", "checkpoints.pth")
    assert hub.parse_hub_spec("facebook/VGGT-1B").filename == "model.pt"
    spec = hub.parse_hub_spec("hf:someone/model/sub/w.safetensors")
    assert spec == ("someone/model", "sub/w.safetensors") and str(spec) == "hf:someone/model/sub/w.safetensors"
    with pytest.raises(HubCheckpointNotFoundError, match="name the file"):
        hub.parse_hub_spec("hf:someone/model")
    for bad in ("hf:justone", "hf:a/b/../c", "hf:/x"):
        with pytest.raises(HubCheckpointNotFoundError, match="not a hub name"):
            hub.parse_hub_spec(bad)


def test_is_hub_spec_prefers_local_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert hub.is_hub_spec("lch01/StreamVGGT") and hub.is_hub_spec("hf:x/y/z.pth")
    assert not hub.is_hub_spec("someone/other") and not hub.is_hub_spec(pathlib.Path("lch01/StreamVGGT"))
    (tmp_path / "lch01" / "StreamVGGT").mkdir(parents=True)
    assert not hub.is_hub_spec("lch01/StreamVGGT")  # an existing local path wins


def test_cache_root_and_blob_hash(tmp_path, monkeypatch):
    monkeypatch.setenv(hub.CACHE_ENV, str(tmp_path / "c"))
    assert hub.cache_root() == tmp_path / "c"
    monkeypatch.delenv(hub.CACHE_ENV)
    assert hub.cache_root() == pathlib.Path("~/.cache/xsv_jax").expanduser()
    # a hub snapshot link names its blob by the content's sha256: read, not recomputed
    name = "ab" * 32
    (tmp_path / "blobs").mkdir()
    (tmp_path / "blobs" / name).write_bytes(b"weights")
    (tmp_path / "snap").mkdir()
    (tmp_path / "snap" / "f.pth").symlink_to(f"../blobs/{name}")
    assert hub.file_sha256(tmp_path / "snap" / "f.pth") == name
    assert hub.file_sha256(tmp_path / "blobs" / name) == sha256_of(tmp_path / "blobs" / name) != name
    with pytest.raises(ValueError):
        hub.converted_dir("../etc")


def test_cli_streams_hub_checkpoint(offline, tmp_path, capsys):
    make_hub_cache(offline["hf"], "lch01/StreamVGGT", "checkpoints.pth", tiny_path("weights.pth"))
    out = tmp_path / "out"
    rc = cli.main(
        [
            "--checkpoint",
            "hf:lch01/StreamVGGT",
            "--config",
            str(tiny_path("config.json")),
            "--frames",
            "2",
            "--size",
            "84",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    assert "RANDOM" not in capsys.readouterr().out
    model = json.loads((out / "summary.json").read_text())["model"]
    assert model["weights"] == "hf:lch01/StreamVGGT" and not model["random"]
    assert pathlib.Path(model["converted"]).parent == offline["xsv"] / "converted"


def test_cli_hub_name_not_cached_prints_one_line(offline, tmp_path, capsys):
    rc = cli.main(["--checkpoint", "hf:lch01/StreamVGGT", "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("xsv-stream: error: hf:lch01/StreamVGGT")
    assert "hf download lch01/StreamVGGT checkpoints.pth" in lines[0]
    assert not (tmp_path / "out").exists()


def test_failed_first_conversion_caches_nothing(offline, tiny_config):
    make_hub_cache(offline["hf"], "lch01/StreamVGGT", "checkpoints.pth", tiny_path("weights.pth"))
    with pytest.raises(CheckpointMismatchError, match="unexpected"):  # a config without the file's track head
        xsv_jax.load_pretrained("lch01/StreamVGGT", tiny_config.replace(track_head=None))
    converted = offline["xsv"] / "converted"
    assert not converted.exists() or not any(converted.iterdir())
