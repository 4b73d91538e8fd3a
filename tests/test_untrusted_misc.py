"""The low-severity holes of the second hostile-input round: forged COLMAP records, terminal
escapes, a public live view, reference-schema configs, xsv-eval's all-NaN ground truth, a
stale partial with an absurd pid, and a checkpoint path that is a symlink to a secret."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest

from conftest import load_json
from xsv_jax.cli import stream as cli
from xsv_jax.evaluation.metrics_depth import depth_metrics, weighted_mean_metrics
from xsv_jax.io.export import write_colmap
from xsv_jax.io.safe_files import printable
from xsv_jax.loading import NotACheckpointError
from xsv_jax.loading.converted import PARAMS_FILE, load_params, remove_stale_partials
from xsv_jax.model.config import ModelConfig


def test_a_name_with_a_newline_cannot_forge_a_colmap_record(tmp_path):
    names = ["a.png\n3 1 0 0 0 9 9 9 1 forged.png", "b\x1b[2J.png"]
    e = np.tile(np.eye(3, 4), (2, 1, 1))
    k = np.tile(np.diag([50.0, 50.0, 1.0]), (2, 1, 1))
    write_colmap(tmp_path, e, k, (8, 8), names, np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    records = [line for line in (tmp_path / "images.txt").read_text().split("\n") if line and not line.startswith("#")]
    assert len(records) == 2 and records[0].startswith("1 ") and records[1].startswith("2 ")
    assert records[0].endswith("a.png\\x0a3 1 0 0 0 9 9 9 1 forged.png")
    assert "\x1b" not in (tmp_path / "images.txt").read_text()


def test_names_are_escaped_before_they_reach_the_terminal(tmp_path, capsys):
    assert printable("ok é name") == "ok é name"
    assert printable("a\nb\x1b[2J\u2028") == "a\\x0ab\\x1b[2J\\u2028"
    evil = str(tmp_path / "x\x1b]0;pwned\x07\nforged line")
    assert cli.main([evil, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "\x1b" not in err and "\x07" not in err
    assert "input not found" in err


def test_a_public_live_view_warns_with_its_network_address():
    with pytest.warns(
        UserWarning,
        match=r"every network interface: anyone who can reach this "
        r"machine can watch it at http://\S+:8080",
    ):
        cli.warn_if_public("0.0.0.0", "http://127.0.0.1:8080")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cli.warn_if_public("127.0.0.1", "http://127.0.0.1:8080")


def _reference(**changes):
    d = load_json("config.json")
    for section, value in changes.items():
        d[section] = value
    return d


@pytest.mark.parametrize(
    "section,value,match",
    [
        ("runtime", [1], "section 'runtime' must be an object"),
        ("aggregator", "x", "section 'aggregator' must be an object"),
        ("track_head_tracker_effective", {"updateformer": 5}, "section 'updateformer' must be an"),
        ("aggregator", None, "section 'aggregator' must be an object"),
    ],
)
def test_a_reference_config_of_the_wrong_shape_is_a_value_error(section, value, match):
    with pytest.raises(ValueError, match=match):
        ModelConfig.from_dict(_reference(**{section: value}))


def test_a_reference_config_checks_keys_and_types():
    base = load_json("config.json")
    typo = dict(base["aggregator"], embed_dm=64)
    with pytest.raises(ValueError, match=r"section 'aggregator' has unknown keys \['embed_dm'\]"):
        ModelConfig.from_dict(_reference(aggregator=typo))
    with pytest.raises(ValueError, match="rope_freq must be a positive number"):
        ModelConfig.from_dict(_reference(aggregator=dict(base["aggregator"], rope_freq="1e4")))
    with pytest.raises(ValueError, match="must be an integer"):
        ModelConfig.from_dict(_reference(aggregator=dict(base["aggregator"], depth="4")))
    assert ModelConfig.from_dict(base).aggregator.depth == base["aggregator"]["depth"]


def test_the_stream_cli_reports_a_bad_reference_config_in_one_line(tmp_path, capsys):
    (tmp_path / "arch.json").write_text(json.dumps(_reference(runtime=[1])))
    assert cli.main(["--config", str(tmp_path / "arch.json"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot read --config" in err and "runtime" in err


def test_an_all_nan_ground_truth_is_a_value_error():
    gt = np.full((2, 4, 4), np.nan)
    metrics = depth_metrics(np.ones((2, 4, 4)), gt, align="median")
    assert metrics["valid_pixels"] == 0
    with pytest.raises(ValueError, match="no item has a positive valid_pixels"):
        weighted_mean_metrics([metrics, dict(metrics)])


def test_a_stale_partial_with_an_absurd_pid_is_kept_without_error(tmp_path):
    out = tmp_path / "o"
    absurd = tmp_path / ".o.xsv-partial-99999999999999999999-x"
    beyond = tmp_path / ".o.xsv-partial-4194305-x"
    dead = tmp_path / ".o.xsv-partial-0-x"
    for d in (absurd, beyond, dead):
        d.mkdir()
    removed = remove_stale_partials(out)
    assert removed == [] and absurd.is_dir() and beyond.is_dir() and dead.is_dir()


def test_a_symlinked_params_file_never_prints_what_it_points_to(tmp_path):
    secret = tmp_path / "id_ed25519"
    secret.write_text("-----BEGIN OPENSSH PRIVATE KEY-----\nb3BlbnNzaC1rZXktdjEAAAA\n")
    converted = tmp_path / "converted"
    converted.mkdir()
    os.symlink(secret, converted / PARAMS_FILE)
    with pytest.raises(NotACheckpointError) as info:
        load_params(converted / PARAMS_FILE)  # what load_pretrained(converted) reads
    assert "OPENSSH" not in str(info.value) and "BEGIN" not in str(info.value)
    assert "matches neither torch.save's zip format nor safetensors (text data)" in str(info.value)
