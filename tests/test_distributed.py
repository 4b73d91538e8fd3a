"""Two processes on localhost through ``jax.distributed``: each streams its share of a batch
and the gathered outputs equal one process streaming the whole batch."""

from __future__ import annotations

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
    addr = f"127.0.0.1:{_free_port()}"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join(
        [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    env.pop("XLA_FLAGS", None)
    result = tmp_path / "gathered.npz"
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, addr, str(i), str(result), os.path.join(root, "tests")], env=env, cwd=root,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=600)[0])
        finally:
            p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(x[-3000:] for x in logs)

    gathered = np.load(result)
    ref = xsv_jax.stream_scan(xsv_jax.random_params(CONFIG, seed=0), make_video(), config=CONFIG, cache=CACHE)
    for k in OUTPUTS:
        assert gathered[k].shape == ref[k].shape
        err = np.max(np.abs(gathered[k] - np.asarray(ref[k]))) / np.max(np.abs(np.asarray(ref[k])))
        assert err <= 1e-6, (k, err)
