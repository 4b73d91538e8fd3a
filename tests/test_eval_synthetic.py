"""``xsv-eval synthetic`` (:mod:`xsv_jax.evaluation.synthetic`): the metrics are zero for the
ground truth under any similarity, the chunked stream equals ``stream_scan`` (and a padded last
call changes nothing), a bounded run holds less than the unbounded one, and the command writes
its table and refuses bad settings in one line."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import xsv_jax
from xsv_jax.cli import eval as eval_cli
from xsv_jax.evaluation import synthetic
from xsv_jax.model.network import random_params

HW = (28, 28)


@pytest.fixture(scope="module")
def tiny():
    config = xsv_jax.ModelConfig.tiny().replace(track_head=None)
    return random_params(config, 0), config


@pytest.fixture(scope="module")
def sequence():
    return synthetic.render_sequence(synthetic.SEED_START, 7, HW)


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _as_prediction(seq: dict, scale: float, rot: np.ndarray, trans: np.ndarray) -> dict:
    """The ground truth in another similarity frame: world points ``x -> scale R x + t`` and
    each camera moved with them (depth scales with ``scale``)."""
    ext = seq["extrinsic"].astype(np.float64)
    r_new = ext[:, :, :3] @ rot.T
    t_new = scale * ext[:, :, 3] - np.einsum("sij,j->si", r_new, trans)
    points = scale * np.einsum("ij,...j->...i", rot, seq["points"].astype(np.float64)) + trans
    return {
        "depth": scale * seq["depth"].astype(np.float64),
        "extrinsic": np.concatenate([r_new, t_new[:, :, None]], -1),
        "points": points,
    }


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(scale=st.floats(0.2, 5.0), seed=st.integers(0, 2**31 - 1))
def test_the_ground_truth_in_any_similarity_frame_scores_perfectly(sequence, scale, seed):
    """Every metric aligns before it compares (depth by a scale, cameras and points by Sim(3)),
    so the ground truth moved by any similarity scores zero error and delta 1."""
    rng = np.random.default_rng(seed)
    pred = _as_prediction(sequence, scale, _rotation(rng), rng.normal(size=3))
    m = synthetic.sequence_metrics(pred, sequence)
    assert m["delta_1.25"] == 1.0 and m["abs_rel"] < 1e-6
    for key in ("ate", "ate_rel_path", "rpe_trans", "acc", "comp"):
        assert m[key] < 1e-4, (key, m[key])
    assert m["rpe_rot"] < 1e-2


def test_errors_show_in_the_metrics_they_belong_to(sequence):
    """Noise on the depth moves the depth metrics only; a drifting camera moves the pose metrics;
    displaced points move accuracy and completeness."""
    perfect = _as_prediction(sequence, 1.0, np.eye(3), np.zeros(3))
    rng = np.random.default_rng(1)
    noisy = dict(perfect, depth=perfect["depth"] * np.exp(rng.normal(0, 0.3, perfect["depth"].shape)))
    m = synthetic.sequence_metrics(noisy, sequence)
    assert m["abs_rel"] > 0.1 and m["delta_1.25"] < 0.9 and m["ate"] < 1e-4
    drift = perfect["extrinsic"].copy()
    drift[:, :, 3] += np.linspace(0, 1, len(drift))[:, None] * np.array([0.5, -0.3, 0.2])
    m = synthetic.sequence_metrics(dict(perfect, extrinsic=drift), sequence)
    assert m["ate"] > 0.01 and m["rpe_trans"] > 0.01 and m["abs_rel"] < 1e-6
    moved = dict(perfect, points=perfect["points"] + rng.normal(0, 0.2, perfect["points"].shape))
    m = synthetic.sequence_metrics(moved, sequence)
    assert m["acc"] > 0.05 and m["ate"] < 1e-4


def test_the_static_baseline_is_what_a_prediction_that_sees_nothing_scores(sequence):
    """Constant depth and a camera that never moves: its ATE is the ground-truth centres' spread
    (the best a static path reaches after any alignment), its RPE the true relative motion, and
    its depth error no better than the best constant's; the ground truth itself beats it on every metric."""
    base = synthetic.static_baseline(sequence)
    truth = synthetic.sequence_metrics(_as_prediction(sequence, 1.0, np.eye(3), np.zeros(3)), sequence)
    ext = sequence["extrinsic"].astype(np.float64)
    centres = -np.einsum("sji,sj->si", ext[:, :, :3], ext[:, :, 3])
    assert base["ate"] == pytest.approx(np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, 1))))
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert base["rpe_trans"] == pytest.approx(np.sqrt(np.mean(steps**2)))
    gt = sequence["depth"].astype(np.float64)
    best_constant = min(np.mean(np.abs(c - gt) / gt) for c in np.quantile(gt, np.linspace(0, 1, 201)))
    assert best_constant <= base["abs_rel"]
    for key in ("abs_rel", "ate", "rpe_trans", "rpe_rot", "acc", "comp"):
        assert truth[key] < base[key], key
    assert truth["delta_1.25"] > base["delta_1.25"]


def test_a_padded_last_call_leaves_the_frames_it_holds_as_they_are(tiny):
    """7 frames, 4 a call: the last call holds 3 frames and a padding frame; those 3 come out as
    in a run of 8 frames (no padding; the same compiled program, the frames causal), in order."""
    params, config = tiny
    eight = synthetic.render_sequence(synthetic.SEED_START, 8, HW)["images"]
    held = {}
    for name in ("unbounded", "xstream_int4@2f"):
        cache = synthetic.parse_run(name).cache(config.tokens_per_frame(HW))
        seven = synthetic.stream_sequence(params, config, cache, eight[:7], frames_per_step=4)
        whole = synthetic.stream_sequence(params, config, cache, eight, frames_per_step=4)
        assert seven["depth"].shape == (7, *HW) and seven["points"].shape == (7, *HW, 3)
        for key in ("depth", "points", "extrinsic"):
            np.testing.assert_array_equal(seven[key], whole[key][:7], err_msg=f"{name} {key}")
        held[name] = whole["cache_bytes"]
    # the bounded run holds at most 2 frames' tokens, packed: less than the unbounded 8 frames in float
    assert held["xstream_int4@2f"] < held["unbounded"] / 4


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    per_step=st.sampled_from([2, 4]),
    calls=st.integers(1, 2),
    offset=st.sampled_from([-1, 0, 1]),
    run=st.sampled_from(["unbounded", "xstream_int4@2f"]),
)
@example(per_step=4, calls=1, offset=1, run="unbounded")  # a last call of 1 frame and 3 of padding
@example(per_step=4, calls=1, offset=1, run="infinite@2f")  # a shared budget: one frame a call
def test_any_length_streams_as_the_padded_whole(tiny, per_step, calls, offset, run):
    """A sequence of n frames just under, at or just over a multiple of ``frames_per_step``:
    n outputs of each kind, equal to the first n of the run over n rounded up to whole calls
    (the same compiled program; the frames causal, the padding never cached); a policy that
    plans each frame's budgets streams one frame a call. No batch axis: stream_sequence
    streams one sequence."""
    params, config = tiny
    n = max(1, per_step * calls + offset)
    whole_n = -(-n // per_step) * per_step
    images = synthetic.render_sequence(synthetic.SEED_START, whole_n, HW)["images"]
    cache = synthetic.parse_run(run).cache(config.tokens_per_frame(HW))
    part = synthetic.stream_sequence(params, config, cache, images[:n], frames_per_step=per_step)
    whole = synthetic.stream_sequence(params, config, cache, images, frames_per_step=per_step)
    assert part["depth"].shape == (n, *HW) and part["points"].shape == (n, *HW, 3)
    assert part["extrinsic"].shape == (n, 3, 4)
    for key in ("depth", "points", "extrinsic"):
        np.testing.assert_array_equal(part[key], whole[key][:n], err_msg=f"{run} {key}")
    if n == whole_n:
        assert part["cache_bytes"] == whole["cache_bytes"]
    elif run == "unbounded":  # the padding frames are not in the cache: fewer bytes in use
        assert 0 < part["cache_bytes"] < whole["cache_bytes"]
    assert part["frames_per_step"] == (1 if run.startswith("infinite") else per_step)
    assert (part["s_per_frame"] is None) == (n <= part["frames_per_step"])


def test_a_shared_budget_streams_one_frame_a_call(tiny, sequence):
    """``infinite`` plans each frame's budgets from the frame before: asked for 4 frames a call,
    stream_sequence streams it one frame a call, every frame out."""
    params, config = tiny
    cache = synthetic.parse_run("infinite@2f").cache(config.tokens_per_frame(HW))
    pred = synthetic.stream_sequence(params, config, cache, sequence["images"][:3], frames_per_step=4)
    assert pred["frames_per_step"] == 1 and pred["depth"].shape == (3, *HW)
    assert np.isfinite(pred["depth"]).all() and pred["s_per_frame"] > 0


@pytest.mark.slow  # compiles a chunk program for each policy of the default runs (~3 min)
def test_every_default_run_streams(tiny, sequence):
    """What ``xsv-eval synthetic`` runs without ``--runs``: each run streams the sequence (a policy
    that plans each frame's budgets one frame a call) to finite outputs, each bounded run in
    fewer cache bytes than the unbounded one."""
    params, config = tiny
    held = {}
    for run in synthetic.default_runs((2,)):
        cache = run.cache(config.tokens_per_frame(HW))
        pred = synthetic.stream_sequence(params, config, cache, sequence["images"], frames_per_step=4)
        assert pred["depth"].shape == (len(sequence["images"]), *HW), run.name
        assert all(np.isfinite(pred[k]).all() for k in ("depth", "points", "extrinsic")), run.name
        held[run.name] = pred["cache_bytes"]
    assert all(b < held["unbounded"] for name, b in held.items() if name != "unbounded"), held


@pytest.mark.slow  # compiles stream_scan for two caches (~45 s); the default tier's check is the one above
def test_the_chunked_stream_equals_stream_scan(tiny, sequence):
    """7 frames, 4 a call: the outputs of stream_scan (same chunk)."""
    params, config = tiny
    for name in ("unbounded", "xstream_int4@2f"):
        cache = synthetic.parse_run(name).cache(config.tokens_per_frame(HW))
        pred = synthetic.stream_sequence(params, config, cache, sequence["images"], frames_per_step=4)
        ref = xsv_jax.stream_scan(params, jnp.asarray(sequence["images"]), config=config, cache=cache, chunk=4)
        # the same programs on the same frames: float32 rounding only
        np.testing.assert_allclose(pred["depth"], np.asarray(ref["depth"][..., 0]), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(pred["points"], np.asarray(ref["world_points"]), rtol=1e-5, atol=1e-6)
        assert pred["s_per_frame"] > 0 and pred["cache_bytes"] > 0


def test_run_names():
    assert synthetic.parse_run("unbounded") == synthetic.SyntheticRun("unbounded")
    assert synthetic.parse_run("xstream_int4@4f") == synthetic.SyntheticRun("xstream_int4", 4)
    assert synthetic.SyntheticRun("ovggt", 8).name == "ovggt@8f"
    for bad, message in (
        ("nope@4f", "unknown policy"),
        ("unbounded@2f", "takes no budget"),
        ("xstream_prune", "budget in frames"),
        ("xstream_prune@0f", "budget in frames"),
        ("xstream_prune@4", "budget in frames"),
    ):
        with pytest.raises(ValueError, match=message):
            synthetic.parse_run(bad)
    runs = synthetic.default_runs((2, 4, 8))
    names = [r.name for r in runs]
    assert names[0] == "unbounded" and len(set(names)) == len(names)
    assert {f"xstream_{k}@{b}f" for k in ("prune", "int4") for b in (2, 4, 8)} <= set(names)
    assert {"sliding_window@4f", "sink_window@4f", "infinite@4f", "ovggt@4f"} <= set(names)


def test_the_command_writes_rows_means_and_the_table(tmp_path, capsys):
    out = tmp_path / "syn"
    argv = ["synthetic", "--random-weights", "--frames", "5", "--seeds", "2", "--size", "28"]
    # the programs of the test above (5 frames: two calls of 4, as 7 or 8)
    argv += ["--runs", "unbounded", "xstream_int4@2f", "--out", str(out), "--no-progress", "-q"]
    assert eval_cli.main(argv) == 0
    printed = capsys.readouterr().out
    rows = [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines()]
    names = (synthetic.BASELINE, "unbounded", "xstream_int4@2f")
    seeds = (synthetic.SEED_START, synthetic.SEED_START + 1)
    assert [(r["run"], r["seed"]) for r in rows] == [(run, seed) for seed in seeds for run in names]
    results = json.loads((out / "results.json").read_text())
    assert results["model"]["random"] and [m["run"] for m in results["mean"]] == list(names)
    for m in results["mean"]:
        group = [r for r in rows if r["run"] == m["run"]]
        assert m["seeds"] == 2 and m["abs_rel"] == pytest.approx(np.mean([r["abs_rel"] for r in group]))
    table = (out / "table.md").read_text()
    assert table.strip() in printed
    assert "RANDOM weights" in table and "| xstream_int4@2f | 18 |" in table


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--frames", "1"], "--frames must be >= 2"),
        (["--seeds", "0"], "--seeds must be >= 1"),
        (["--runs", "xstream_prune"], "budget in frames"),
        (["--runs", "unbounded", "--budgets", "2"], "--runs or --budgets"),
        (["--budgets", "0"], "--budgets must be >= 1"),
        (["--size", "30"], "multiple of 14"),
        (["--trajectory", "loop"], "--trajectory must be one of"),
        (["--dataset", "bonn"], "synthetic takes no --dataset"),
    ],
)
def test_bad_synthetic_settings_are_one_line(extra, message, tmp_path, capsys):
    assert eval_cli.main(["synthetic", "--random-weights", "--out", str(tmp_path / "o"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_a_benchmark_task_still_needs_its_dataset_and_root(capsys):
    assert eval_cli.main(["pose", "--random-weights"]) == 2
    assert "pose needs --dataset and --root" in capsys.readouterr().err
