"""Saving a stream's state and continuing from it: ``xsv_jax.save_state`` / ``load_state`` and
``xsv-stream --resume``, whose outputs equal an uninterrupted run's bit for bit."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import xsv_jax
from xsv_jax.cli import cache_config
from xsv_jax.cli import stream as cli
from xsv_jax.io.state_io import StateMismatchError, read_state_meta
from xsv_jax.io.store import load_store, read_manifest

REPO = pathlib.Path(__file__).resolve().parents[1]
# 84 x 84 frames of the built-in scene, random weights, 4 a call (the program of tests/test_cli_stream.py),
# chunks of 4, the state saved every 8 frames
COMMON = ["--random-weights", "--size", "84", "--chunk-frames", "4", "--save-state-every", "8", "--no-progress", "-q"]


def _same_outputs(a: pathlib.Path, b: pathlib.Path) -> None:
    """Every stored array (but the timings) bit for bit, the trajectory and the point cloud byte for byte."""
    x, y = load_store(a / "frames"), load_store(b / "frames")
    assert set(x) == set(y)
    for key in x:
        if key != "latency_ms":
            assert x[key].dtype == y[key].dtype and np.array_equal(x[key], y[key], equal_nan=True), key
    assert (a / "trajectory.txt").read_bytes() == (b / "trajectory.txt").read_bytes()
    assert (a / "points.ply").read_bytes() == (b / "points.ply").read_bytes()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("resume") / "whole"
    assert cli.main(COMMON + ["--max-frames", "16", "--out", str(out)]) == 0
    return out


def test_resume_after_ctrl_c_equals_the_uninterrupted_run(uninterrupted, tmp_path, monkeypatch, capsys):
    real, calls = xsv_jax.compile_chunk, []

    def compile_interrupted(*args, **kwargs):
        step = real(*args, **kwargs)

        def interrupted(*step_args, **step_kwargs):
            calls.append(1)
            if len(calls) == 3:  # frames 8 to 11 never run
                raise KeyboardInterrupt
            return step(*step_args, **step_kwargs)

        return interrupted

    out = tmp_path / "stopped"
    with monkeypatch.context() as m:
        m.setattr(xsv_jax, "compile_chunk", compile_interrupted)
        assert cli.main(COMMON + ["--max-frames", "16", "--out", str(out)]) == 130
    meta = read_state_meta(out / "stream_state.npz")
    assert meta["frames"] == 8 and meta["extra"]["frames"] == 8 and meta["frame_hw"] == [84, 84]
    assert cli.main(["--resume", str(out), "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 16 and summary["resumed_from"] == 8 and not summary["interrupted"]
    _same_outputs(uninterrupted, out)
    # a finished run resumes to the same outputs (nothing left to stream)
    assert cli.main(["--resume", str(out), "-q"]) == 0
    _same_outputs(uninterrupted, out)
    capsys.readouterr()


def test_resume_refusals_are_one_line(uninterrupted, tmp_path, capsys):
    for argv, text in (
        (["--resume", str(tmp_path)], "no saved state"),
        (["--resume", str(uninterrupted), "--size", "56"], "give no --size with it"),
        (["--resume", str(uninterrupted), "--save-state-every", "-1"], "give no --save-state-every"),
    ):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("xsv-stream: error: ") and text in err and "\n" not in err, err


def test_state_round_trip_and_refusals(tmp_path):
    """save_state / load_state restore every leaf bit for bit (packed INT4 codes, scales, the
    policy's bookkeeping) and refuse another model, cache policy or frame size in one line."""
    config = xsv_jax.ModelConfig.tiny().replace(track_head=None)
    params = xsv_jax.random_params(config, 0)
    cache = cache_config("xstream", max_tokens=64)
    state = xsv_jax.init_state(config, cache, image_hw=(28, 42))
    rng = np.random.default_rng(0)

    def fill(x):
        x = np.asarray(x)
        if x.dtype == np.bool_:
            return rng.random(x.shape) < 0.5
        if x.dtype.kind in "iu":
            return rng.integers(0, 7, x.shape).astype(x.dtype)
        return rng.standard_normal(x.shape).astype(x.dtype)

    state = jax.tree.map(fill, state)
    path = xsv_jax.save_state(tmp_path / "s.npz", state, params, config, cache, extra={"note": 1})
    assert not list(tmp_path.glob(".*tmp"))  # written under a temporary name, then renamed
    back = xsv_jax.load_state(path, params, config, cache, image_hw=(28, 42))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(back)):
        assert np.asarray(a).dtype == np.asarray(b).dtype and np.array_equal(np.asarray(a), np.asarray(b))
    assert read_state_meta(path)["extra"] == {"note": 1}
    for kwargs, text in (
        (dict(params=xsv_jax.random_params(config, 1)), "another model"),
        (dict(cache=cache_config("sliding_window", max_tokens=64)), "policy 'xstream', not 'sliding_window'"),
        (dict(image_hw=(42, 42)), "frames of 28x42, not 42x42"),
    ):
        args = {"params": params, "cache": cache, "image_hw": (28, 42), **kwargs}
        with pytest.raises(StateMismatchError, match=text) as err:
            xsv_jax.load_state(path, args["params"], config, args["cache"], image_hw=args["image_hw"])
        assert "\n" not in str(err.value)
    (tmp_path / "junk.npz").write_bytes(b"not a state")
    with pytest.raises(StateMismatchError, match="not a saved stream state"):
        read_state_meta(tmp_path / "junk.npz")


@pytest.mark.slow
def test_resume_after_sigkill_at_a_random_frame(uninterrupted, tmp_path):
    """A process killed (SIGKILL) at some frame of a longer stream: --resume from its last saved
    state gives the uninterrupted run's outputs, bit for bit."""
    frames = 240
    whole = tmp_path / "whole"
    assert cli.main(COMMON + ["--max-frames", str(frames), "--out", str(whole)]) == 0
    out = tmp_path / "killed"
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "xsv_jax.cli.stream", *COMMON, "--max-frames", str(frames), "--out", str(out)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    target = int(np.random.default_rng().integers(8, frames // 2))
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if read_manifest(out / "frames")["frames"] >= target:
                    break
            except (FileNotFoundError, ValueError):
                pass
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    saved = read_state_meta(out / "stream_state.npz")["extra"]["frames"]
    assert 0 < saved < frames, saved  # killed in the middle, after a state was saved
    assert cli.main(["--resume", str(out), "-q"]) == 0
    _same_outputs(whole, out)


@pytest.mark.parametrize(
    "policy, options",
    [
        ("infinite", ()),
        # coverage anchors: the most state a policy carries (the latest anchor's depth and pose, the count)
        (
            "ovggt",
            (("anchors", "coverage"), ("coverage_threshold", 0.5), ("max_anchors", 3), ("anchor_keep_ratio", 0.25)),
        ),
    ],
)
def test_family_policies_continue_bit_for_bit_from_a_saved_state(policy, options, tmp_path):
    """A stream under InfiniteVGGT's or OVGGT's policy saved mid-way (tokens evicted, the policy's
    bookkeeping moved off its initial values) and loaded continues exactly as the uninterrupted
    stream: every output and, at the end, every leaf of the state (the model and frames of
    test_state_round_trip_and_refusals)."""
    config = xsv_jax.ModelConfig.tiny().replace(track_head=None)
    params = xsv_jax.random_params(config, 0)
    hw = (28, 42)
    n = config.tokens_per_frame(hw)
    cache = xsv_jax.CacheConfig(policy=policy, max_tokens=2 * n, policy_options=options)  # frame 0 + a choice
    video = np.asarray(jax.random.uniform(jax.random.PRNGKey(3), (6, *hw, 3)))
    saved_at = 3

    def leaves(state):
        return [np.array(leaf) for leaf in jax.tree.leaves(state)]  # copies: the next step donates

    def bookkeeping(state):
        return leaves([layer.policy_state for layer in state.global_kv])

    state, whole = xsv_jax.init_state(config, cache, image_hw=hw), []
    initial = bookkeeping(state)
    for t, frame in enumerate(video):
        if t == saved_at:
            xsv_jax.save_state(tmp_path / "s.npz", state, params, config, cache)
            evicted = int(state.global_kv[0].length) < saved_at * n
            moved = [i for i, (a, b) in enumerate(zip(initial, bookkeeping(state))) if not np.array_equal(a, b)]
        state, out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
        whole.append(jax.tree.map(np.array, out))
    end = leaves(state)
    assert evicted and moved  # the saved state is one the policy has worked on
    state = xsv_jax.load_state(tmp_path / "s.npz", params, config, cache, image_hw=hw)
    for t in range(saved_at, len(video)):
        state, out = xsv_jax.stream_step(params, state, video[t], config=config, cache=cache)
        for key, value in out.items():
            assert np.array_equal(np.asarray(value), whole[t][key], equal_nan=True), (t, key)
    resumed = leaves(state)
    assert len(resumed) == len(end)
    for i, (a, b) in enumerate(zip(end, resumed)):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), i
