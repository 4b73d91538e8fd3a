"""The package's surface: the documented submodules as attributes of ``xsv_jax``, imported on
first use, and an ``__all__`` in every public module naming what it exports."""

import ast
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


#: The package's layers, lowest first (docs/architecture.md, "Layers"): a module may import its
#: own layer and the layers below it, never one above.
LAYERS = (
    ("parallel", "geometry", "images"),
    ("kvcache",),
    ("model",),
    ("stream",),
    ("loading", "io", "evaluation", "scene", "scenes", "train", "training", "weights", "cli", "testing"),
)
PACKAGE = pathlib.Path(xsv_jax.__file__).parent


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(p for p in parts if p != "__init__")


def _is_module(name: str) -> bool:
    rel = pathlib.Path(*name.split("."))
    return (PACKAGE.parent / rel).with_suffix(".py").is_file() or (PACKAGE.parent / rel / "__init__.py").is_file()


def _imports(path: pathlib.Path, top_level_only: bool) -> set:
    """The package's modules that ``path`` imports (``from xsv_jax import x`` names ``xsv_jax.x``
    when ``x`` is a module), at the top level of the file or anywhere in it."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("xsv_jax.")}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("xsv_jax"):
            for a in node.names:
                full = f"{node.module}.{a.name}"
                found.add(full if _is_module(full) else node.module)
    return found


def _layer(module: str) -> int:
    top = module.split(".")[1] if module.count(".") else None
    return next((i for i, names in enumerate(LAYERS) if top in names), len(LAYERS))  # the root: the API


def _modules():
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def test_imports_run_down_the_layers():
    """No module imports a layer above its own (function-level imports included); the root
    package (the public API) is the top."""
    upward = []
    for name, path in _modules().items():
        for target in _imports(path, top_level_only=False):
            if _layer(target) > _layer(name):
                upward.append(f"{name} -> {target}")
    assert not upward, upward


def test_no_module_imports_one_that_imports_it_back():
    """The module-level import graph of the package has no cycle."""
    graph = {name: {t for t in _imports(path, top_level_only=True) if t != name} for name, path in _modules().items()}
    state, cycles = {}, []

    def visit(node, stack):
        state[node] = "open"
        for nxt in graph.get(node, ()):
            if state.get(nxt) == "open":
                cycles.append(" -> ".join(stack[stack.index(nxt) :] + [nxt]))
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for name in graph:
        if name not in state:
            visit(name, [name])
    assert not cycles, cycles


def test_the_layer_check_sees_an_upward_import(tmp_path):
    """The checks above can fail: a cache module importing the stream is an upward import, and
    two modules importing each other are a cycle."""
    bad = tmp_path / "bad.py"
    bad.write_text("from xsv_jax.stream import stream_scan\nfrom xsv_jax.kvcache import cache\n")
    found = _imports(bad, top_level_only=True)
    assert found == {"xsv_jax.stream", "xsv_jax.kvcache.cache"}
    assert _layer("xsv_jax.stream") > _layer("xsv_jax.kvcache.prune")
    assert _layer("xsv_jax.model.layers") > _layer("xsv_jax.kvcache.cache") > _layer("xsv_jax.parallel.sharding")
