"""``xsv-train`` and the loop of :mod:`xsv_jax.training`: exact resume after a kill, determinism,
config errors, the files a run writes, and training that lowers the loss.

Every run here uses ``examples/train_tiny.toml`` (a 1-layer model of width 32 on 28x28 images,
3 frames a sequence, 30 steps); the runs share one compiled train step and one evaluation
program (:func:`xsv_jax.training._programs` keeps them per process), so after the first run's
compilation (about a minute on two cores, most of this module's time) each further run costs
a few seconds (30 steps, three evaluations, four checkpoints, the PNG). The tests of the loop's
own work (resume, refusals, the files written) run twice: with the model (slow tier) and, in
the default tier, with a stand-in for the model (:func:`_install_stand_in`: the real optimizer
on a gradient drawn from the batch, no model to compile), which leaves the loop's data
position, optimizer state, checkpoints and log to reproduce; the tests that make whole runs of
their own are in the slow tier.
"""

import dataclasses
import functools
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from xsv_jax import train, training
from xsv_jax.cli import train as train_cli

REPO = pathlib.Path(__file__).resolve().parents[1]
TINY = REPO / "examples" / "train_tiny.toml"
SMALL = REPO / "examples" / "train_small.toml"


class Killed(Exception):
    """Raised by a test's ``on_step`` hook: the run stops there as a killed process would."""


def tiny(out, **changes) -> training.TrainConfig:
    return dataclasses.replace(training.load_config(TINY, output_dir=str(out)), **changes)


def checkpoint_steps(out) -> list:
    return sorted(int(p.name) for p in (pathlib.Path(out) / training.CHECKPOINTS).iterdir() if p.name.isdigit())


def leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The tiny run from start to end in one go: (config, result)."""
    cfg = tiny(tmp_path_factory.mktemp("train") / "whole")
    return cfg, training.run(cfg, progress=False)


#: Held-out metrics the stand-in evaluation reports (the keys :func:`training.evaluate` gives).
EVAL_KEYS = ("loss", "abs_rel", "delta_1.25", "ate", "rpe_trans", "rpe_rot", "depth_l1")


def _install_stand_in(patch) -> None:
    """The loop with a stand-in for the model: a train step that is the real AdamW update of a
    gradient drawn from the batch (one small compiled program, no model) and an evaluation read
    from the params. What it leaves to test is the loop's own work -- the data position, the
    optimizer state, the checkpoints, the log and resuming from them -- which a resumed run
    must reproduce bit for bit as with the model."""

    def evaluate(cfg, params, scenes=None):
        first = float(np.sum(np.asarray(jax.tree.leaves(params)[0])))
        return {k: abs(first) * (i + 1) % 1.0 for i, k in enumerate(EVAL_KEYS)}

    patch.setattr(training, "_programs_of", _stand_in_programs)
    patch.setattr(training, "evaluate", evaluate)


_REAL_PROGRAMS = training._programs_of


@functools.lru_cache(maxsize=4)
def _stand_in_programs(cfg):
    """(the real optimizer, the stand-in step, no evaluation program), once per config."""
    import jax.numpy as jnp
    import optax

    optimizer = _REAL_PROGRAMS(cfg)[0]

    @jax.jit
    def step(params, opt_state, batch):
        x = jnp.mean(batch["images"]) + 0.1 * jnp.mean(batch["depth"])
        grads = jax.tree.map(lambda p: jnp.full_like(p, x), params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        loss = x + 1e-3 * jnp.sum(jax.tree.leaves(params)[0])
        return params, opt_state, {k: loss for k in training._TRAIN_KEYS}

    return optimizer, step, None


@pytest.fixture(
    params=[pytest.param("stand_in", id="stand_in"), pytest.param("model", id="model", marks=pytest.mark.slow)]
)
def whole(request, tmp_path_factory):
    """An uninterrupted tiny run ``(config, result)`` and, for the test's own runs, the loop it
    ran: with the model (``model``, slow tier: its train step compiles for most of a minute) or
    with :func:`_install_stand_in`'s stand-in step (``stand_in``, active during the test)."""
    if request.param == "model":
        yield request.getfixturevalue("uninterrupted")
        return
    with pytest.MonkeyPatch.context() as patch:
        _install_stand_in(patch)
        if not _STAND_IN_RUN:  # one uninterrupted stand-in run for the module (the tests read or copy it)
            cfg = tiny(tmp_path_factory.mktemp("stand_in") / "whole")
            _STAND_IN_RUN["run"] = cfg, training.run(cfg, progress=False)
        yield _STAND_IN_RUN["run"]


_STAND_IN_RUN: dict = {}


# ---------------------------------------------------------------------------------- resume
def test_a_killed_run_resumed_equals_the_uninterrupted_run(whole, tmp_path):
    """Killed after step 13 (its last checkpoint is step 8, steps 9-13 are in its log), then
    started again with the same config: it resumes from step 8, and its params, optimizer state
    and whole metrics log (every loss of every step, every evaluation) equal the uninterrupted
    run's bit for bit (with the model, and with a stand-in step: :func:`whole`)."""
    cfg_whole, whole = whole
    cfg = tiny(tmp_path / "killed")

    def kill(step, record):
        if step == 13:
            raise Killed

    with pytest.raises(Killed):
        training.run(cfg, progress=False, on_step=kill)
    assert checkpoint_steps(cfg.output_dir) == [8]
    assert [r["step"] for r in training.read_metrics(tmp_path / "killed" / training.METRICS_FILE)][-1] == 13
    resumed = training.run(cfg, progress=False)
    assert resumed["resumed_from"] == 8
    assert resumed["records"] == whole["records"]
    assert (tmp_path / "killed" / training.METRICS_FILE).read_text() == (
        pathlib.Path(cfg_whole.output_dir) / training.METRICS_FILE
    ).read_text()
    assert leaves_equal(resumed["params"], whole["params"])
    assert leaves_equal(resumed["opt_state"], whole["opt_state"])
    assert checkpoint_steps(cfg.output_dir) == [24, 30]  # keep_checkpoints = 2
    # a finished run started again trains nothing and changes nothing
    again = training.run(cfg, progress=False)
    assert again["resumed_from"] == 30 and again["records"] == whole["records"]
    assert leaves_equal(again["params"], whole["params"])


def _checkpoint_arrays(path) -> dict:
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as checkpointer:
        return checkpointer.restore(pathlib.Path(path).absolute())


@pytest.mark.slow  # three processes of the command, 200 steps each
def test_a_process_killed_mid_run_and_started_again_equals_the_uninterrupted_run(uninterrupted, tmp_path):
    """The command as a user runs it: a process killed (SIGKILL) after its checkpoint of step 50
    or later, mid-run, and the same command started again give the uninterrupted process's
    metrics log byte for byte and its final params bit for bit."""
    d = uninterrupted[0].to_dict()
    d["optim"]["steps"], d["run"]["checkpoint_every"], d["run"]["eval_every"] = 200, 50, 100
    config = tmp_path / "long.json"
    config.write_text(json.dumps(d))
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "xsv_jax.cli.train", str(config), "--no-progress", "-q", "--output-dir"]
    whole, part = tmp_path / "whole", tmp_path / "part"
    subprocess.run(cmd + [str(whole)], env=env, check=True, timeout=900, capture_output=True)
    proc = subprocess.Popen(cmd + [str(part)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 900  # a safety stop only
    while proc.poll() is None and time.monotonic() < deadline:
        if any(r["step"] >= 60 for r in training.read_metrics(part / training.METRICS_FILE)):
            proc.kill()
            break
        time.sleep(0.01)
    proc.wait()
    last = max(r["step"] for r in training.read_metrics(part / training.METRICS_FILE))
    assert 60 <= last < 200 and 50 <= checkpoint_steps(part)[-1] < last, (last, checkpoint_steps(part))
    subprocess.run(cmd + [str(part)], env=env, check=True, timeout=900, capture_output=True)
    assert (part / training.METRICS_FILE).read_bytes() == (whole / training.METRICS_FILE).read_bytes()
    a = _checkpoint_arrays(whole / training.CHECKPOINTS / "200" / "state")
    b = _checkpoint_arrays(part / training.CHECKPOINTS / "200" / "state")
    assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)


def test_resume_refuses_another_config_and_an_unreadable_checkpoint(whole, tmp_path, capsys):
    cfg_whole, _ = whole
    run_dir = tmp_path / "copy"
    shutil.copytree(cfg_whole.output_dir, run_dir)
    with pytest.raises(training.TrainError, match=r"optim\.lr was 0\.002, is 0\.003"):
        training.run(tiny(run_dir, lr=3e-3), progress=False)
    # through the command line: one line, exit code 2
    changed = tmp_path / "changed.json"
    d = cfg_whole.to_dict()
    d["data"]["batch"] = 2
    changed.write_text(json.dumps(d))
    assert train_cli.main([str(changed), "--output-dir", str(run_dir), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "data.batch was 1, is 2" in err
    # the newest checkpoint's arrays damaged
    for f in (run_dir / training.CHECKPOINTS / "30").rglob("*"):
        if f.is_file() and "state" in f.parts:
            f.write_bytes(b"\0" * 7)
    with pytest.raises(training.TrainError, match="checkpoint 30 in .* cannot be read"):
        training.run(tiny(run_dir), progress=False)
    # checkpoints without the config they were made with
    (run_dir / training.CONFIG_FILE).unlink()
    with pytest.raises(training.TrainError, match="holds checkpoints but no config.json"):
        training.run(tiny(run_dir), progress=False)


# ----------------------------------------------------------------------------- determinism
@pytest.mark.slow  # further whole runs of the tiny config
def test_same_config_and_seed_give_the_same_curve(uninterrupted, tmp_path):
    cfg_whole, whole = uninterrupted
    again = training.run(tiny(tmp_path / "again"), progress=False)
    assert again["records"] == whole["records"]
    assert leaves_equal(again["params"], whole["params"])
    other = training.run(tiny(tmp_path / "seed1", seed=1), progress=False)
    assert [r["loss"] for r in other["records"]] != [r["loss"] for r in whole["records"]]


def test_batches_are_a_function_of_the_seed_and_the_step():
    cfg = tiny("unused", batch=3, train_seeds=(10, 20))
    draws = [training.batch_seeds(cfg, step) for step in range(50)]
    assert draws == [training.batch_seeds(cfg, step) for step in range(50)]
    assert all(len(d) == 3 and all(10 <= s < 20 for s in d) for d in draws)
    assert len({tuple(d) for d in draws}) > 40
    assert draws != [training.batch_seeds(dataclasses.replace(cfg, seed=1), step) for step in range(50)]
    batch = training.make_batch(cfg, [10, 11])
    assert batch["images"].shape == (2, 3, 28, 28, 3) and batch["extrinsic"].shape == (2, 3, 3, 4)
    np.testing.assert_array_equal(batch["extrinsic"][:, 0], np.broadcast_to(np.eye(3, 4), (2, 3, 4)))


def test_spans_give_each_scene_the_first_frames_of_a_longer_path():
    """``data.spans``: scene ``seed``'s sequence is the first ``frames`` frames of its path run
    once over ``frames * spans[(seed // T) % len(spans)]`` frames (T trajectories), so the
    trajectories and spans pair up across the seeds and the larger spans move the camera less."""
    from xsv_jax.scene import procedural_scene

    cfg = tiny("unused", trajectories=("walk", "orbit"), spans=(1, 4))
    pairs = {training.scene_path(cfg, seed) for seed in range(10, 14)}
    assert pairs == {("walk", 3), ("orbit", 3), ("walk", 12), ("orbit", 12)}
    assert training.scene_path(cfg, 10) == ("walk", 12) and training.scene_path(cfg, 12) == ("walk", 3)
    for seed in (10, 12):
        traj, span = training.scene_path(cfg, seed)
        batch = training.make_batch(cfg, [seed])
        scene = procedural_scene(seed, 3, (28, 28), trajectory=traj, rooms=cfg.rooms, span=span)
        np.testing.assert_array_equal(batch["extrinsic"][0], scene["extrinsic"])
        np.testing.assert_array_equal(batch["images"][0], scene["images"])
    one = training.make_batch(dataclasses.replace(cfg, spans=(1,)), [10])["extrinsic"][0, -1, :, 3]
    four = training.make_batch(cfg, [10])["extrinsic"][0, -1, :, 3]
    assert np.linalg.norm(four) < np.linalg.norm(one)  # a quarter of the path in the same frames


def test_ground_truth_targets_are_at_unit_scene_scale():
    """The targets of the supervised loss: points at mean distance 1 from the first camera
    (the world origin), depth and camera translations divided by the same scale, frame 0's
    pose encoding the identity."""
    cfg = tiny("unused")
    batch = training.make_batch(cfg, [0, 1])
    target, valid = jax.jit(train.ground_truth_targets)(batch)
    assert np.asarray(valid).all()
    points = np.asarray(target["world_points"])
    np.testing.assert_allclose(np.linalg.norm(points, axis=-1).mean(axis=(1, 2, 3)), 1.0, rtol=1e-5)
    scale = np.linalg.norm(batch["points"], axis=-1) / np.linalg.norm(points, axis=-1)  # one per sequence
    scale = scale.reshape(2, -1)
    np.testing.assert_allclose(scale, scale[:, :1] * np.ones_like(scale), rtol=1e-4)
    np.testing.assert_allclose(
        batch["depth"] / np.asarray(target["depth"])[..., 0], scale.reshape(batch["depth"].shape), rtol=1e-4
    )
    pose = np.asarray(target["pose_enc"])
    np.testing.assert_allclose(pose[:, 0, :7], np.tile([0, 0, 0, 0, 0, 0, 1.0], (2, 1)), atol=1e-6)
    np.testing.assert_allclose(
        pose[:, 1:, :3] * scale[:, :1, None], batch["extrinsic"][:, 1:, :, 3], rtol=1e-4, atol=1e-6
    )


# ---------------------------------------------------------------------------------- output
def test_the_run_writes_its_config_metrics_log_and_curves(whole):
    cfg, result = whole
    out = pathlib.Path(cfg.output_dir)
    assert json.loads((out / training.CONFIG_FILE).read_text()) == cfg.to_dict()
    records = training.read_metrics(out / training.METRICS_FILE)
    assert records == result["records"]
    train_r = [r for r in records if r["split"] == "train"]
    eval_r = [r for r in records if r["split"] == "eval"]
    assert [r["step"] for r in train_r] == list(range(1, 31))
    assert [r["step"] for r in eval_r] == [0, 15, 30]
    for r in eval_r:
        for key in ("loss", "abs_rel", "delta_1.25", "ate", "rpe_trans", "rpe_rot", "depth_l1"):
            assert np.isfinite(r[key]), key
        assert 0 <= r["delta_1.25"] <= 1 and r["abs_rel"] >= 0 and r["ate"] >= 0
    assert all(np.isfinite(r["loss"]) and r["lr"] >= 0 for r in train_r)
    png = (out / training.CURVES_FILE).read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000


def test_without_matplotlib_the_curves_are_skipped_and_the_command_says_so(whole, tmp_path, monkeypatch, capsys):
    cfg, result = whole
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ImportError
    assert training.plot_curves(result["records"], tmp_path / "c.png") is False
    assert not (tmp_path / "c.png").exists()
    run_dir = tmp_path / "done"
    shutil.copytree(cfg.output_dir, run_dir)
    assert train_cli.main([str(TINY), "--output-dir", str(run_dir), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "matplotlib is not installed: no curves.png" in captured.err
    out = captured.out
    assert json.loads(out[out.index("{") : out.rindex("}") + 1]) == result["records"][-1]


@pytest.mark.slow  # further whole runs of the tiny config
def test_the_command_trains_and_prints_the_last_evaluation(uninterrupted, tmp_path, capsys):
    _, whole = uninterrupted
    assert train_cli.main([str(TINY), "--output-dir", str(tmp_path / "cli"), "--no-progress", "-q"]) == 0
    out = capsys.readouterr().out
    assert json.loads(out[out.index("{") : out.rindex("}") + 1]) == whole["records"][-1]
    assert training.read_metrics(tmp_path / "cli" / training.METRICS_FILE) == whole["records"]


# ---------------------------------------------------------------------------------- export
def test_export_writes_a_model_directory_that_the_loader_reads(whole, tmp_path, capsys):
    """``--export`` writes the newest checkpoint (or ``--step``'s) as a model directory: the
    loader's params equal the run's at that step, and ``training.json`` names the step, the
    run's config (without its folder) and the evaluation logged at that step."""
    import xsv_jax

    cfg, result = whole
    dest = tmp_path / "model"
    assert train_cli.main([str(TINY), "--output-dir", cfg.output_dir, "--export", str(dest), "-q"]) == 0
    params, config = xsv_jax.load_pretrained(dest)
    assert config == training.model_config(cfg)
    assert leaves_equal(params, result["params"])
    info = json.loads((dest / training.TRAINING_FILE).read_text())
    expected_config = {k: v for k, v in cfg.to_dict().items() if k != "output_dir"}
    assert info["step"] == cfg.steps and info["run_config"] == expected_config
    assert info["eval"] == [r for r in result["records"] if r["split"] == "eval"][-1]
    assert info["num_params"] == sum(int(np.prod(x.shape)) for x in jax.tree.leaves(result["params"]))

    # an earlier checkpoint: its params differ from the final ones, and no evaluation was logged at it
    earlier = [s for s in checkpoint_steps(cfg.output_dir) if s != cfg.steps][-1]
    older = training.export_model(cfg.output_dir, tmp_path / "older", step=earlier)
    assert older["step"] == earlier and older["eval"] is None
    assert not leaves_equal(xsv_jax.load_pretrained(tmp_path / "older")[0], result["params"])


def test_export_refusals_are_one_line(whole, tmp_path, capsys):
    cfg, _ = whole
    run = ["--output-dir", cfg.output_dir]
    cases = [
        (["--output-dir", str(tmp_path / "nothing"), "--export", str(tmp_path / "a")], "is not a training run"),
        (run + ["--export", str(tmp_path / "b"), "--step", "7"], "has no checkpoint of step 7"),
        (run + ["--step", "8"], "--step goes with --export"),
        (run + ["--export", str(pathlib.Path(cfg.output_dir))], "exists and is not an empty folder"),
    ]
    for argv, message in cases:
        assert train_cli.main([str(TINY), *argv, "-q"]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, (argv, err)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


# ------------------------------------------------------------------------------ behaviour
@pytest.mark.slow  # further whole runs of the tiny config
def test_the_loss_goes_down_on_one_scene(uninterrupted, tmp_path):
    """30 steps on one scene (AdamW, lr 2e-3): the loss and the confidence-free errors drop."""
    result = training.run(tiny(tmp_path / "one", train_seeds=(0, 1)), progress=False)
    train_r = [r for r in result["records"] if r["split"] == "train"]
    first, last = train_r[:3], train_r[-3:]

    def mean(rs, key):
        return float(np.mean([r[key] for r in rs]))

    assert mean(last, "loss") < 0.6 * mean(first, "loss"), (mean(first, "loss"), mean(last, "loss"))
    assert mean(last, "camera_unweighted") < 0.6 * mean(first, "camera_unweighted")
    assert mean(last, "depth_l1") < mean(first, "depth_l1")


def test_a_non_finite_loss_stops_the_run_with_an_error(tmp_path, monkeypatch):
    """(A train step that returns NaN losses stands in for a diverging run; no compilation.)"""
    optimizer = training._programs_of(tiny(tmp_path))[0]

    def nan_step(params, opt_state, batch):
        return params, opt_state, {k: float("nan") for k in training._TRAIN_KEYS}

    monkeypatch.setattr(training, "_programs_of", lambda cfg: (optimizer, nan_step, None))
    metrics = {"loss": 1.0, "abs_rel": 0.5, "delta_1.25": 0.5, "ate": 1.0}
    monkeypatch.setattr(training, "evaluate", lambda cfg, params, scenes=None: metrics)
    with pytest.raises(training.TrainError, match="the loss is not finite at step 1 "):
        training.run(tiny(tmp_path / "nan"), progress=False)


# ---------------------------------------------------------------------------------- config
def _base() -> dict:
    return training.load_config(TINY).to_dict()


def _set(d: dict, dotted: str, value):
    *path, key = dotted.split(".")
    for k in path:
        d = d.setdefault(k, {})
    d[key] = value


BAD = [
    ("colour", "red", "config key colour: unknown key"),
    ("optim.learning_rate", 1e-3, "config key optim.learning_rate: unknown key"),
    ("optim.lr", -1.0, "config key optim.lr: must be a number in (0, 10]"),
    ("optim.steps", 2.5, "config key optim.steps: must be an integer"),
    ("optim.warmup_steps", 30, "config key optim.warmup_steps: must be an integer in [0, 29]"),
    ("optim.freeze", "aggregator", "config key optim.freeze"),
    ("data.image_size", [30, 28], "config key data.image_size: must be [H, W], positive multiples of 14"),
    ("data.frames", 1, "config key data.frames"),
    ("data.batch", 0, "config key data.batch"),
    ("data.train_seeds", [5, 5], "config key data.train_seeds"),
    ("data.eval_seeds", [2, 6], "config key data.eval_seeds: [2, 6] overlaps data.train_seeds [0, 4]"),
    ("data.trajectories", ["fly"], "config key data.trajectories"),
    ("data.spans", [0], "config key data.spans: must be a non-empty list of whole numbers in [1, 1024]"),
    ("data.rooms", 4, "config key data.rooms"),
    ("model.preset", "huge", "config key model.preset: must be one of tiny, released"),
    ("model.width", 48, "config key model.width"),
    ("model.overrides", {"aggregator": {"depthh": 2}}, "config key model.overrides.aggregator.depthh: unknown key"),
    ("model.overrides", {"aggregator": {"num_heads": 3}}, "config key model.overrides: aggregator"),
    ("model", 3, "config key model: must be a table"),
    ("run.keep_checkpoints", 0, "config key run.keep_checkpoints"),
    ("run.eval_every", True, "config key run.eval_every"),
    ("output_dir", "", "config key output_dir"),
]


@pytest.mark.parametrize("key, value, message", BAD, ids=[f"{k}={v!r}" for k, v, _ in BAD])
def test_a_bad_config_is_one_line_naming_the_key(key, value, message, tmp_path, capsys):
    d = _base()
    d["output_dir"] = str(tmp_path / "runs" / "bad")
    _set(d, key, value)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    assert train_cli.main([str(path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("xsv-train: error: ") and err.count("\n") == 1, err
    assert message in err, err
    assert not (tmp_path / "runs").exists()


def test_unreadable_config_files(tmp_path, capsys):
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[optim\nlr = 1\n")
    for path, message in (
        (tmp_path / "missing.toml", "does not exist"),
        (bad_toml, "is not valid TOML"),
    ):
        assert train_cli.main([str(path)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
    assert train_cli.main(["--help"]) == 0


def test_the_shipped_configs_are_valid():
    small = training.load_config(SMALL)
    assert small.steps > 1000 and small.eval_seeds[0] >= small.train_seeds[1]
    assert training.model_config(small).aggregator.embed_dim == 128
    assert training.load_config(TINY).to_dict() == training.parse_config(training.load_config(TINY).to_dict()).to_dict()
