"""The shipped model (:mod:`xsv_jax.weights`, ``docs/model_card.md``): a model directory the loader
reads, ``make stream``'s default, whose accuracy on the built-in scene beats a prediction that
sees nothing; on held-out scenes (slow tier) it beats both that and random weights by the card's
margin, and its COLMAP export reads back in pycolmap."""

import json
import pathlib

import jax
import numpy as np
import pytest

import xsv_jax
from xsv_jax import training, weights
from xsv_jax.cli import stream as cli
from xsv_jax.evaluation import synthetic
from xsv_jax.io.sources import BUILTIN_SCENE_SPAN, builtin_scene
from xsv_jax.io.store import load_store

#: docs/model_card.md's claim: the shipped model's depth abs_rel and its ATE are at most this
#: share of those of either baseline (the static one, random weights), and its delta<1.25 above theirs
MARGIN = 0.8
#: the shipped model's file, at most (the issue's ~50 MB)
MAX_BYTES = 50 << 20


def test_the_shipped_model_is_a_model_directory_the_loader_reads():
    info = weights.builtin_training_info()
    assert info is not None, "the shipped model is missing from xsv_jax/weights"
    folder = weights.builtin_model_dir()
    assert (folder / "params.safetensors").stat().st_size <= MAX_BYTES
    params, config = xsv_jax.load_pretrained(folder)
    cfg = training.parse_config(info["run_config"], output_dir="unused")
    assert config == training.model_config(cfg)
    assert info["num_params"] == sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    assert weights.builtin_image_hw() == tuple(cfg.image_size)
    assert info["eval"]["step"] == info["step"] and np.isfinite(info["eval"]["abs_rel"])
    shipped, shipped_config = xsv_jax.load_shipped_model()  # the public API's way to it
    assert shipped_config == config and all(
        np.array_equal(a, b) for a, b in zip(jax.tree.leaves(shipped), jax.tree.leaves(params))
    )


def _store_prediction(out: pathlib.Path) -> dict:
    arrays = load_store(out / "frames")
    return {"depth": arrays["depth"][..., 0], "extrinsic": arrays["extrinsic"], "points": arrays["world_points"]}


def _beats(model: dict, baseline: dict, margin: float = MARGIN) -> list:
    """The metrics where ``model`` misses the margin over ``baseline`` (empty: it beats it)."""
    missed = [k for k in ("abs_rel", "ate") if not model[k] <= margin * baseline[k]]
    return missed + ([] if model["delta_1.25"] > baseline["delta_1.25"] else ["delta_1.25"])


def test_make_stream_streams_the_shipped_model_and_prints_its_accuracy(tmp_path, capsys):
    """``make stream`` (xsv-stream without arguments but the output folder): the shipped model on
    8 frames of the built-in scene; it prints its accuracy against the scene's ground truth, and
    that accuracy beats the prediction that sees nothing (constant depth, a static camera) on the
    same frames by the card's margin."""
    out = tmp_path / "out"
    assert cli.main(["--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"]["builtin"] and not summary["model"]["random"] and "RANDOM" not in printed
    assert f"model: built-in {weights.BUILTIN_MODEL}" in printed
    assert cli.format_accuracy(summary["ground_truth"]) in printed
    frames, hw = summary["frames"], tuple(summary["image_hw"])
    assert frames == cli.DEFAULT_SCENE_FRAMES and hw == weights.builtin_image_hw()
    seq = builtin_scene().sequence(frames, hw, BUILTIN_SCENE_SPAN)
    model = synthetic.sequence_metrics(_store_prediction(out), seq)
    assert not _beats(model, synthetic.static_baseline(seq)), model


@pytest.mark.slow  # streams 2 held-out sequences of 32 frames through the shipped and a random model
def test_the_shipped_model_beats_both_baselines_on_held_out_scenes():
    """On held-out procedural scenes (never trained or evaluated on), 32 frames of a video-like
    path (a walk and an orbit, a quarter of each path: the motion between frames is half the
    smallest the model was trained on, the sequence 8 times as long), with the unbounded cache: better than random
    weights of the same architecture and than the static prediction, by the card's margin, on
    every scene."""
    params, config = xsv_jax.load_shipped_model()
    random = xsv_jax.random_params(config, 0)
    hw = weights.builtin_image_hw()
    cache = synthetic.parse_run("unbounded").cache(config.tokens_per_frame(hw))
    for seed, trajectory in ((synthetic.SEED_START, "walk"), (synthetic.SEED_START + 1, "orbit")):
        seq = synthetic.render_sequence(seed, 32, hw, trajectory, span=128)
        shipped = synthetic.sequence_metrics(synthetic.stream_sequence(params, config, cache, seq["images"]), seq)
        noise = synthetic.sequence_metrics(synthetic.stream_sequence(random, config, cache, seq["images"]), seq)
        static = synthetic.static_baseline(seq)
        assert not _beats(shipped, noise), (seed, shipped, noise)
        assert not _beats(shipped, static), (seed, shipped, static)


@pytest.mark.slow  # a further run of the shipped model's stream (the export reads the store)
def test_the_shipped_models_colmap_export_reads_back_in_pycolmap(tmp_path):
    """Trained cameras are finite: ``--export colmap`` writes a model that pycolmap reads, with
    cameras that pass COLMAP's own checks (random weights give infinite focal lengths)."""
    pycolmap = pytest.importorskip("pycolmap")
    out = tmp_path / "out"
    assert cli.main(["--out", str(out), "--no-progress", "--export", "colmap", "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["files"]["colmap"] == "colmap/" and "refused" not in summary
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    h, w = summary["image_hw"]
    assert len(rec.images) == summary["frames"] and len(rec.points3D) == summary["point_cloud"]["points"]
    for camera in rec.cameras.values():
        assert camera.verify_params() and camera.width == w and camera.height == h
        assert all(np.isfinite(camera.params)) and camera.params[0] > 0
