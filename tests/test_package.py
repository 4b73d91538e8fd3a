"""The package's surface: the documented submodules as attributes of ``xsv_jax``, imported on
first use, and an ``__all__`` in every public module naming what it exports."""

import importlib
import os
import pathlib
import subprocess
import sys

import pytest

import xsv_jax

PACKAGE = pathlib.Path(xsv_jax.__file__).resolve().parent
REPO = PACKAGE.parent


def _run(code: str) -> str:
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO)),
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_documented_submodules_are_attributes_imported_on_first_use():
    """``xsv_jax.geometry.pose_encoding_to_extri_intri`` (as the README writes it) works after a
    bare ``import xsv_jax``, which itself imports none of the lazy submodules (nor Optax) but
    ``geometry``, which the cache policies need (OVGGT's coverage anchors)."""
    out = _run(
        "import sys, xsv_jax\n"
        "print(sorted(m for m in sys.modules if m in ('optax', 'scipy') or m in "
        "{'xsv_jax.' + s for s in xsv_jax.SUBMODULES if s != 'geometry'}))\n"
        "f = xsv_jax.geometry.pose_encoding_to_extri_intri\n"
        "print(xsv_jax.scene.synthetic_scene.__module__, xsv_jax.io.load_store.__module__,\n"
        "      xsv_jax.evaluation.__name__, xsv_jax.train.__name__, 'xsv_jax.train' in sys.modules)\n"
    )
    before, after = out.splitlines()
    assert before == "[]"
    assert after == "xsv_jax.scene xsv_jax.io.store xsv_jax.evaluation xsv_jax.train True"


def test_submodules_are_listed_and_other_names_are_errors():
    assert set(xsv_jax.SUBMODULES) == {"evaluation", "geometry", "io", "scene", "train"}
    assert set(xsv_jax.SUBMODULES) <= set(xsv_jax.__all__) and set(xsv_jax.SUBMODULES) <= set(dir(xsv_jax))
    for name in xsv_jax.SUBMODULES:
        assert getattr(xsv_jax, name) is importlib.import_module(f"xsv_jax.{name}")
    with pytest.raises(AttributeError, match="has no attribute 'geometri'"):
        _ = xsv_jax.geometri


def _public_modules() -> list:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        if any(p.startswith("_") for p in parts if p != "__init__"):
            continue
        names.append(".".join(p for p in parts if p != "__init__"))
    return names


@pytest.mark.parametrize("name", _public_modules())
def test_every_public_module_has_an_all_of_its_own_names(name):
    """``__all__`` exists, has no duplicate, and every entry is an attribute of the module."""
    module = importlib.import_module(name)
    assert isinstance(getattr(module, "__all__", None), (list, tuple)), f"{name} has no __all__"
    entries = list(module.__all__)
    assert len(entries) == len(set(entries)), f"{name}.__all__ lists a name twice"
    missing = [n for n in entries if not hasattr(module, n)]
    assert not missing, f"{name}.__all__ names what the module lacks: {missing}"
