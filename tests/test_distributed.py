"""Two processes on localhost (127.0.0.1, a free port) through ``jax.distributed``: each
streams its share of a batch and the gathered outputs equal one process streaming the whole
batch; ``xsv-stream`` and ``xsv-eval`` with ``--distributed`` split their inputs / a benchmark's
sequences and write what one process writes (the merged metrics of ``xsv-eval`` included)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import xsv_jax
from xsv_jax.cli import stream as stream_cli
from xsv_jax.parallel import distributed

# the smallest model whose global and camera caches are both quantized (heads of 64) and pruned
CONFIG = xsv_jax.ModelConfig.tiny(width=64, depth=1, camera_heads=2)
CACHE = xsv_jax.CacheConfig(policy="xstream", max_tokens=24, pool_size=4, quant="KCVT", group_size=16)
BATCH, FRAMES, HW = 4, 3, (28, 42)
OUTPUTS = ("pose_enc", "depth", "world_points")
SCENE_FRAMES = 3

WORKER = r"""
import sys
import numpy as np
from xsv_jax.parallel import distributed
distributed.initialize(sys.argv[1], num_processes=2, process_id=int(sys.argv[2]))
import jax
jax.config.update("jax_default_matmul_precision", "highest")   # as the test suite
import xsv_jax
sys.path.insert(0, sys.argv[4])
from test_distributed import BATCH, CACHE, CONFIG, OUTPUTS, make_video
assert jax.process_count() == 2
params = xsv_jax.random_params(CONFIG, seed=0)
mine = make_video()[distributed.share(BATCH)]
out = xsv_jax.stream_scan(params, mine, config=CONFIG, cache=CACHE)
full = distributed.gather({k: out[k] for k in OUTPUTS})
if jax.process_index() == 0:
    np.savez(sys.argv[3], **{k: np.asarray(v) for k, v in full.items()})
distributed.barrier("done")
"""


def _env() -> dict:
    """The children's environment: CPU, this checkout first on the path, one device each."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]),
    )
    flags = [f for f in env.pop("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
    if flags:  # the run's compile flags (the default tier's optimization level), not its devices
        env["XLA_FLAGS"] = " ".join(flags)
    return env


def _run_together(commands: list) -> list:
    """Runs the ``commands`` (argv lists) at the same time; returns their logs (each must exit 0)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    procs = [
        subprocess.Popen(cmd, env=_env(), cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for cmd in commands
    ]
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=600)[0])
        finally:
            p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(x[-3000:] for x in logs)
    return logs


def _launch(script: str, args_of) -> None:
    """Runs ``script`` in 2 processes joined through a coordinator on 127.0.0.1 (a free port)."""
    addr = f"127.0.0.1:{_free_port()}"
    _run_together([[sys.executable, "-c", script, addr, str(i), *args_of(i)] for i in range(2)])


def _job_flags(addr: str, i: int) -> list:
    return ["--distributed", "--coordinator", addr, "--num-processes", "2", "--process-id", str(i)]


def make_video() -> np.ndarray:
    return np.random.default_rng(3).random((BATCH, FRAMES, *HW, 3), dtype=np.float32)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_share_splits_into_contiguous_blocks():
    blocks = [distributed.share(10, i, 3) for i in range(3)]
    assert [list(range(10))[b] for b in blocks] == [[0, 1, 2, 3], [4, 5, 6], [7, 8, 9]]
    assert distributed.share(5, 0, 1) == slice(0, 5)


def test_two_processes_split_a_batch_and_gather_the_same_outputs(tmp_path):
    result = tmp_path / "gathered.npz"
    tests_dir = os.path.dirname(os.path.abspath(__file__))
    _launch(WORKER, lambda i: [str(result), tests_dir])
    gathered = np.load(result)
    # one process running each share in turn (XLA's rounding depends on the batch size, so the
    # same blocks; tests/test_sharding.py says more)
    params, video = xsv_jax.random_params(CONFIG, seed=0), make_video()
    runs = [
        xsv_jax.stream_scan(params, video[distributed.share(BATCH, i, 2)], config=CONFIG, cache=CACHE) for i in range(2)
    ]
    for k in OUTPUTS:
        ref = np.concatenate([np.asarray(r[k]) for r in runs])
        assert gathered[k].shape == ref.shape
        err = np.max(np.abs(gathered[k] - ref)) / np.max(np.abs(ref))
        assert err <= 1e-6, (k, err)


# ------------------------------------------------------------------------- the command lines
STREAM_INPUTS = {"a": 2, "b": 3, "c": 2}  # name -> frames; a GIF for "c", image folders else


def _stream_inputs(tmp_path) -> list:
    """Three small inputs (two image folders and an animated GIF of 28 x 42 frames)."""
    rng = np.random.default_rng(5)
    paths = []
    for name, frames in STREAM_INPUTS.items():
        images = [Image.fromarray(rng.integers(0, 255, (28, 42, 3), dtype=np.uint8)) for _ in range(frames)]
        if name == "c":
            path = tmp_path / "in" / "c.gif"
            path.parent.mkdir(parents=True, exist_ok=True)
            images[0].save(path, save_all=True, append_images=images[1:], duration=40, loop=0)
        else:
            path = tmp_path / "in" / name
            path.mkdir(parents=True)
            for i, im in enumerate(images):
                im.save(path / f"{i:03d}.png")
        paths.append(str(path))
    return paths


def test_xsv_stream_splits_its_inputs_over_two_processes(tmp_path):
    from xsv_jax.io.store import load_store, read_manifest

    inputs = _stream_inputs(tmp_path)
    (tmp_path / "list.txt").write_text("# the inputs\n" + "\n".join(inputs[1:]) + "\n\n")
    config = tmp_path / "tiny.json"
    config.write_text(CONFIG.to_json())
    base = [
        sys.executable,
        "-m",
        "xsv_jax.cli.stream",
        "--config",
        str(config),
        "--size",
        "42",
        "--max-tokens",
        "24",
        "--group-size",
        "16",
        "--no-progress",
    ]
    addr = f"127.0.0.1:{_free_port()}"
    logs = _run_together(
        [
            base
            + [
                inputs[0],
                "--input-list",
                str(tmp_path / "list.txt"),
                "--out",
                str(tmp_path / "two"),
                *_job_flags(addr, i),
            ]
            for i in range(2)
        ]
        + [base + inputs + ["--out", str(tmp_path / "one")]]
    )  # one process, the three in turn
    shares = {0: ["a", "b"], 1: ["c"]}  # distributed.share(3, i, 2)
    for i, names in shares.items():
        assert f"process {i} of 2: {len(names)} of 3 inputs" in logs[i], logs[i]
    for name, frames in STREAM_INPUTS.items():
        two, one = tmp_path / "two" / name, tmp_path / "one" / name
        for out in (two, one):
            manifest = read_manifest(out / "frames")
            assert manifest["complete"] and manifest["frames"] == frames, (out, manifest)
            assert (out / "points.ply").stat().st_size > 0 and (out / "trajectory.txt").exists()
        job = json.loads((two / "summary.json").read_text())["job"]
        assert job == {
            "inputs": 3,
            "process_index": next(i for i, n in shares.items() if name in n),
            "process_count": 2,
        }
        assert json.loads((one / "summary.json").read_text())["job"]["process_count"] == 1
        got, want = load_store(two / "frames"), load_store(one / "frames")
        assert set(got) == set(want)
        for key in set(want) - {"latency_ms"}:  # the same program on the same inputs: the same bits
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"{name}/{key}")
        assert (two / "trajectory.txt").read_text() == (one / "trajectory.txt").read_text()
        assert (two / "points.ply").read_bytes() == (one / "points.ply").read_bytes()
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(STREAM_INPUTS)


def test_xsv_eval_splits_the_sequences_over_two_processes(tmp_path):
    from test_eval_datasets import _write_bonn
    from xsv_jax.evaluation.datasets import BONN_SEQUENCES
    from xsv_jax.scene import synthetic_scene

    _write_bonn(tmp_path / "bonn", synthetic_scene(num_frames=SCENE_FRAMES, image_hw=HW))
    config = tmp_path / "tiny.json"
    config.write_text(CONFIG.to_json())
    base = [
        sys.executable,
        "-m",
        "xsv_jax.cli.eval",
        "video-depth",
        "--dataset",
        "bonn",
        "--root",
        str(tmp_path / "bonn"),
        "--config",
        str(config),
        "--size",
        "42",
        "--max-tokens",
        "24",
        "--no-progress",
    ]
    addr = f"127.0.0.1:{_free_port()}"
    logs = _run_together(
        [base + ["--out", str(tmp_path / "two"), *_job_flags(addr, i)] for i in range(2)]
        + [base + ["--out", str(tmp_path / "one")]]
    )
    two = json.loads((tmp_path / "two" / "per_sequence.json").read_text())
    one = json.loads((tmp_path / "one" / "per_sequence.json").read_text())
    assert len(one) == len(BONN_SEQUENCES) and list(two) == list(one)
    assert two == one  # each sequence's prediction and metrics, whichever process ran it
    names = list(one)
    for i, block in enumerate((names[:3], names[3:])):  # distributed.share(5, i, 2)
        assert f"process {i} of 2 evaluated {len(block)} of 5 sequences: {', '.join(block)}" in logs[i], logs[i]
    for name in ("result_scale.json", "table.md"):
        assert (tmp_path / "two" / name).read_text() == (tmp_path / "one" / name).read_text()
    assert not list((tmp_path / "two").glob("per_sequence.process*.json"))  # the parts are merged
    for seq in one:  # every sequence's predicted depth, written by the process that ran it
        for f in sorted((tmp_path / "one" / seq).glob("*.npy")):
            np.testing.assert_array_equal(np.load(tmp_path / "two" / seq / f.name), np.load(f))


@pytest.mark.parametrize(
    "flags, message",
    [
        (
            ["--distributed", "--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"],
            "--process-id 2 is out of range for --num-processes 2",
        ),
        (["--distributed", "--num-processes", "0"], "--num-processes must be >= 1"),
        (["--distributed", "--coordinator", "nohost"], "--coordinator must be HOST:PORT"),
        (["--distributed", "--coordinator", "127.0.0.1:1"], "--coordinator needs --num-processes and --process-id"),
        (["--process-id", "1"], "--process-id need --distributed"),
    ],
)
def test_bad_distributed_flags_are_one_line_errors(tmp_path, capsys, flags, message):
    from xsv_jax.cli import eval as eval_cli

    folder = tmp_path / "in"
    folder.mkdir()
    assert stream_cli.main([str(folder), "--out", str(tmp_path / "out"), *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
    assert eval_cli.main(["pose", "--dataset", "tum", "--root", str(folder), *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_xsv_stream_input_list_errors(tmp_path, capsys):
    (tmp_path / "a").mkdir()
    (tmp_path / "x" / "a").mkdir(parents=True)
    cases = [
        ([str(tmp_path / "a"), str(tmp_path / "x" / "a")], "would both write"),
        ([str(tmp_path / "a"), str(tmp_path / "nope")], "input not found"),
        (["--input-list", str(tmp_path / "missing.txt")], "cannot read --input-list"),
        (["--camera", "0", str(tmp_path / "a")], "not both"),
    ]
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    cases.append((["--input-list", str(tmp_path / "empty.txt")], "lists no input"))
    for argv, message in cases:
        assert stream_cli.main(argv + ["--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (argv, err)
