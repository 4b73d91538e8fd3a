"""Run the notebooks top to bottom and save them with their outputs (what the repository shows).

    python tools/run_notebooks.py [notebooks/NAME.ipynb ...]      # default: every notebook

Without ``XSV_CHECKPOINT`` they use the tiny random model (as the tests do). The kernel is this
interpreter; matplotlib draws with Agg; the per-cell execution timestamps are left out, so a
rerun changes only what the cells print and draw.
"""

from __future__ import annotations

import os
import pathlib
import sys
import tempfile

import nbclient
import nbformat
from ipykernel.kernelspec import write_kernel_spec

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"


def run(path: pathlib.Path, kernel_root: str) -> None:
    nb = nbformat.read(path, as_version=4)
    with tempfile.TemporaryDirectory() as cwd:
        nbclient.NotebookClient(
            nb, kernel_name="python3", timeout=1800, resources={"metadata": {"path": cwd}}
        ).execute()
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
    nbformat.write(nb, path)
    print(f"wrote {path.name}")


def main(argv=None) -> int:
    paths = [pathlib.Path(p) for p in (argv if argv is not None else sys.argv[1:])] or sorted(NOTEBOOKS.glob("*.ipynb"))
    with tempfile.TemporaryDirectory() as root:
        write_kernel_spec(path=os.path.join(root, "kernels", "python3"))
        os.environ["JUPYTER_PATH"] = os.pathsep.join(filter(None, [root, os.environ.get("JUPYTER_PATH")]))
        os.environ.setdefault("MPLBACKEND", "Agg")
        os.environ.pop("XSV_CHECKPOINT", None)
        for path in paths:
            run(path, root)
    return 0


if __name__ == "__main__":
    sys.exit(main())
