"""Every ``python`` block of the README runs as written.

Each block runs in its own process, in a folder laid out the way the README assumes:
``checkpoints.pth`` (the tiny reference model converted: a directory, which the README's
``load_pretrained`` line accepts as well as a ``.pth``), ``frames/`` (five images), and an
offline Hugging Face cache holding the tiny reference checkpoint under every repository name
the README uses, already converted once into ``$XSV_CACHE`` with the tiny architecture (a hub
name loads that conversion without converting again, as the README says).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import xsv_jax
from conftest import REPO_ROOT, load_json, tiny_path
from test_hub import make_hub_cache

pytestmark = pytest.mark.slow  # the slow tier: the README's examples at 518 pixels wide

README = REPO_ROOT / "README.md"
HUB_FILES = {"lch01/StreamVGGT": "checkpoints.pth", "facebook/VGGT-1B": "model.pt", "OWNER/NAME": "FILE.pth"}


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, re.S)


def test_the_readme_has_python_blocks():
    blocks = python_blocks(README.read_text())
    assert len(blocks) >= 2 and "stream_scan" in blocks[0]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    from xsv_jax.loading import hub

    root = tmp_path_factory.mktemp("readme")
    config = xsv_jax.ModelConfig.from_reference(load_json("config.json"))
    xsv_jax.convert_checkpoint(tiny_path("weights.pth"), root / "checkpoints.pth", config)
    frames = root / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        pixels = (rng.random((112, 518, 3)) * 255).astype(np.uint8)
        Image.fromarray(pixels).save(frames / f"{i:03d}.png")
    env = dict(
        os.environ, HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(root / "hf"), XSV_CACHE=str(root / "xsv"), JAX_PLATFORMS="cpu"
    )
    for repo, name in HUB_FILES.items():
        make_hub_cache(root / "hf", repo, name, tiny_path("weights.pth"))
    saved = {k: os.environ.get(k) for k in ("HF_HUB_OFFLINE", "HF_HUB_CACHE", "XSV_CACHE")}
    os.environ.update({k: env[k] for k in saved})
    try:  # the one conversion each hub name was given
        for repo, name in HUB_FILES.items():
            spec = f"hf:{repo}/{name}" if repo == "OWNER/NAME" else repo
            hub.load_from_hub(spec, config)
    finally:
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    return root, env


@pytest.mark.parametrize("index", range(len(python_blocks(README.read_text()))))
def test_readme_python_block_runs(workdir, index):
    root, env = workdir
    code = python_blocks(README.read_text())[index]
    if "import xsv_jax" not in code:
        code = "import xsv_jax\n" + code
    script = root / f"block_{index}.py"
    script.write_text(code)
    env = dict(env, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]))
    proc = subprocess.run(
        [sys.executable, str(script)], cwd=root, env=env, capture_output=True, text=True, timeout=1500
    )
    assert proc.returncode == 0, f"README block {index} failed:\n{code}\n{proc.stderr[-4000:]}"
