"""The notebooks: committed with their figures, importing only public API, and running top to
bottom (no checkpoint: the tiny random model) to the same figures."""

import ast
import importlib
import os
import pathlib
import re

import pytest

nbformat = pytest.importorskip("nbformat")

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
#: each figure cell is tagged; its output must hold a PNG
FIGURES = {
    "01_quickstart.ipynb": ["figure-depth", "figure-confidence", "figure-point-cloud"],
    "02_memory_latency.ipynb": ["figure-latency-cache", "figure-long-stream"],
}


def _figures(nb) -> dict:
    """tag -> number of PNG outputs of the cells with that tag."""
    found = {}
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        pngs = sum("image/png" in o.get("data", {}) for o in cell.get("outputs", []))
        for tag in cell.get("metadata", {}).get("tags", []):
            found[tag] = found.get(tag, 0) + pngs
    return found


def _errors(nb) -> list:
    return [
        o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"
    ]


@pytest.mark.parametrize("name", sorted(FIGURES))
def test_committed_notebook_shows_its_figures(name):
    """The repository's copy carries its outputs (the plots are seen without running it), no
    error, and nothing of the machine it ran on."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    figures = _figures(nb)
    assert all(figures.get(tag) for tag in FIGURES[name]), figures
    assert not _errors(nb)
    text = nbformat.writes(nb)
    assert not re.search(r"/(tmp|home|work|root)/", text), "a machine path in the committed outputs"


@pytest.mark.parametrize("name", sorted(FIGURES))
def test_notebook_imports_only_public_api(name):
    """Every ``from xsv_jax... import name`` names something in that module's ``__all__``."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        source = "\n".join(line for line in cell.source.splitlines() if not line.startswith("%"))
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.ImportFrom) and node.module.startswith("xsv_jax"):
                public = getattr(importlib.import_module(node.module), "__all__", ())
                for alias in node.names:
                    assert alias.name in public or f"{node.module}.{alias.name}" in _submodules(node.module), (
                        f"{name}: {node.module}.{alias.name} is not public API"
                    )


def _submodules(module: str) -> set:
    mod = importlib.import_module(module)
    folder = pathlib.Path(mod.__file__).parent
    return (
        {f"{module}.{p.stem}" for p in folder.glob("*.py") if not p.stem.startswith("_")}
        if mod.__file__.endswith("__init__.py")
        else set()
    )


@pytest.fixture(scope="session")
def python3_kernel(tmp_path_factory):
    """A ``python3`` kernelspec for this interpreter, found first through ``JUPYTER_PATH``."""
    pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    pytest.importorskip("matplotlib")
    from ipykernel.kernelspec import write_kernel_spec

    root = tmp_path_factory.mktemp("jupyter")
    write_kernel_spec(path=str(root / "kernels" / "python3"))
    saved = {k: os.environ.get(k) for k in ("JUPYTER_PATH", "MPLBACKEND", "XSV_CHECKPOINT")}
    os.environ["JUPYTER_PATH"] = os.pathsep.join(filter(None, [str(root), saved["JUPYTER_PATH"]]))
    os.environ["MPLBACKEND"] = "Agg"
    os.environ.pop("XSV_CHECKPOINT", None)  # the notebooks' no-checkpoint path
    yield "python3"
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


def execute(path: pathlib.Path, kernel: str, cwd) -> "nbformat.NotebookNode":
    """The notebook at ``path``, run top to bottom (raises on the first failing cell)."""
    import nbclient

    nb = nbformat.read(path, as_version=4)
    nbclient.NotebookClient(nb, kernel_name=kernel, timeout=600, resources={"metadata": {"path": str(cwd)}}).execute()
    return nb


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(FIGURES))
def test_notebook_runs_and_draws_its_figures(name, python3_kernel, tmp_path):
    nb = execute(NOTEBOOKS / name, python3_kernel, tmp_path)
    assert not _errors(nb)
    figures = _figures(nb)
    assert all(figures.get(tag) for tag in FIGURES[name]), figures
