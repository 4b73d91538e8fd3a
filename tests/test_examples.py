"""The example scripts run end to end (a few steps, as a user would start them)."""

from __future__ import annotations

import math
import os
import pathlib
import re
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # the slow tier: the distillation example (make test-all)

REPO = pathlib.Path(__file__).resolve().parents[1]
STEP = re.compile(r"^step\s+(\d+)\s+loss\s+(\S+)\s+depth_l1\s+(\S+)\s+pmap_l1\s+(\S+)\s+camera\s+(\S+)")


def test_distill_runs_a_few_steps():
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    )
    cmd = [
        sys.executable,
        str(REPO / "examples" / "distill.py"),
        "--steps",
        "3",
        "--log-every",
        "1",
        "--scenes",
        "2",
        "--frames",
        "2",
    ]
    # the timeout only guards against a hang; the train step's compile dominates the run
    res = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    steps = [m.groups() for m in map(STEP.match, res.stdout.splitlines()) if m]
    assert [int(s[0]) for s in steps] == [1, 2, 3], res.stdout
    values = [[float(v) for v in s[1:]] for s in steps]
    assert all(math.isfinite(v) for row in values for v in row)
    assert values[-1] != values[0]  # the optimizer moved the student
