"""Two processes on localhost (127.0.0.1, a free port) through ``jax.distributed``: each
streams its share of a batch and the gathered outputs equal one process streaming the whole
batch; each evaluates its share of a benchmark's sequences and the merged metrics equal one
process evaluating them all."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np

import xsv_jax
from xsv_jax import distributed

CONFIG = xsv_jax.ModelConfig.tiny(width=128, depth=2)
CACHE = xsv_jax.CacheConfig(policy="xstream", max_tokens=24, pool_size=4, quant="KCVT", group_size=16)
BATCH, FRAMES, HW = 4, 3, (28, 42)
OUTPUTS = ("pose_enc", "depth", "world_points")
SCENE_FRAMES = 3

WORKER = r"""
import sys
import numpy as np
from xsv_jax import distributed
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


EVAL_WORKER = r"""
import json, sys
from xsv_jax import distributed
distributed.initialize(sys.argv[1], num_processes=2, process_id=int(sys.argv[2]))
import jax
from xsv_jax.evaluation.runner import oracle_predictor, run_benchmark
seen = []

def predict(seq, images):
    seen.append(seq.name)
    return oracle_predictor(seq, images)

run_benchmark("video-depth", "sintel", sys.argv[3], sys.argv[4], predict, long_side=42, progress=False,
              process_index=jax.process_index(), processes=jax.process_count())
with open(f"{sys.argv[4]}/seen{jax.process_index()}.json", "w") as f:
    json.dump(seen, f)
"""


def _launch(script: str, args_of) -> None:
    """Runs ``script`` in 2 processes joined through a coordinator on 127.0.0.1 (a free port)."""
    addr = f"127.0.0.1:{_free_port()}"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join(
        [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, "-c", script, addr, str(i), *args_of(i)], env=env, cwd=root,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=600)[0])
        finally:
            p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(x[-3000:] for x in logs)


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
    runs = [xsv_jax.stream_scan(params, video[distributed.share(BATCH, i, 2)], config=CONFIG, cache=CACHE)
            for i in range(2)]
    for k in OUTPUTS:
        ref = np.concatenate([np.asarray(r[k]) for r in runs])
        assert gathered[k].shape == ref.shape
        err = np.max(np.abs(gathered[k] - ref)) / np.max(np.abs(ref))
        assert err <= 1e-6, (k, err)


def test_two_processes_split_the_sequences_of_a_benchmark(tmp_path):
    from test_eval_datasets import _write_sintel

    from xsv_jax.evaluation.datasets import SINTEL_SEQUENCES
    from xsv_jax.evaluation.runner import oracle_predictor, run_benchmark
    from xsv_jax.scene import synthetic_scene

    _write_sintel(tmp_path / "sintel", synthetic_scene(num_frames=SCENE_FRAMES, image_hw=HW))
    out = tmp_path / "out"
    _launch(EVAL_WORKER, lambda i: [str(tmp_path / "sintel"), str(out)])
    seen = [json.loads((out / f"seen{i}.json").read_text()) for i in range(2)]
    assert sorted(seen[0] + seen[1]) == sorted(SINTEL_SEQUENCES) and not set(seen[0]) & set(seen[1])
    assert seen[0] and seen[1]
    merged = json.loads((out / "per_sequence.json").read_text())
    single = run_benchmark("video-depth", "sintel", tmp_path / "sintel", tmp_path / "one", oracle_predictor,
                           long_side=42, progress=False)
    assert merged == json.loads(json.dumps(single["per_sequence"]))
    assert (out / "table.md").exists() and not list(out.glob("per_sequence.process*.json"))
