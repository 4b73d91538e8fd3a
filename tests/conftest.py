"""Shared test helpers: where the reference fixtures live, and loading them.

The golden outputs of the PyTorch reference are read from ``$XSV_FIXTURES``
(default: ``../shared/fixtures`` next to the repository). Tests that need them
skip with that reason when they are absent; every other test still runs.
"""

from __future__ import annotations

import json
import os
import pathlib

import jax
import numpy as np
import pytest

jax.config.update("jax_default_matmul_precision", "highest")

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
FIXTURES = pathlib.Path(
    os.environ.get("XSV_FIXTURES", REPO_ROOT.parent / "shared" / "fixtures")
)
TINY = FIXTURES / "tiny"


def tiny_path(name: str) -> pathlib.Path:
    """Path of a file in the tiny fixture set; skips the test when it is absent."""
    path = TINY / name
    if not path.exists():
        pytest.skip(f"reference fixture {path} not found (set XSV_FIXTURES)")
    return path


def load_npz(name: str) -> dict[str, np.ndarray]:
    with np.load(tiny_path(name), allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def load_json(name: str) -> dict:
    return json.loads(tiny_path(name).read_text())


def rel_err(ours, ref) -> float:
    """max |ours - ref| / max |ref|, the parity figure used throughout the tests."""
    ours = np.asarray(ours, np.float64)
    ref = np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    return float(np.max(np.abs(ours - ref)) / max(np.max(np.abs(ref)), 1e-30))


@pytest.fixture(scope="session")
def tiny_model():
    """(config, params, images [S,H,W,3], query_points) of the tiny reference model."""
    import jax.numpy as jnp
    from safetensors.numpy import load_file

    from xsv_jax import ModelConfig
    from xsv_jax.loading.params import state_dict_to_params

    config = ModelConfig.from_reference(load_json("config.json"))
    params, _ = state_dict_to_params(load_file(str(tiny_path("weights.safetensors"))))
    params = jax.tree.map(jnp.asarray, params)
    inputs = load_npz("inputs.npz")
    images = inputs["images"].transpose(0, 2, 3, 1)
    return config, params, images, inputs["query_points"]
