"""Ruff's lint rules and its formatter (``[tool.ruff]`` in pyproject.toml) hold over the whole tree: the package,
the converter, the tests, the tools, the benchmarks, the examples and the notebooks."""

import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
LINTED = ("xsv_jax", "convert", "tests", "tools", "benchmarks", "examples", "notebooks")


def _ruff(*args: str, cwd: pathlib.Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ruff", *args], cwd=cwd, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def ruff():
    version = _ruff("--version")
    if version.returncode != 0:  # a dependency of the test extra: absent means a broken install
        pytest.fail(f"ruff is not installed (pip install -e '.[test]'): {version.stderr.strip()}")
    return _ruff


def test_the_tree_passes_ruff_check(ruff):
    """No finding, and no ``# noqa`` that suppresses nothing (RUF100)."""
    result = ruff("check", "--no-cache", "--output-format", "concise", *LINTED)
    assert result.returncode == 0, result.stdout + result.stderr


def test_ruff_check_reads_the_project_configuration(ruff, tmp_path):
    """The same configuration finds what it is meant to: an unused import, an unsorted import
    block, a line over the length limit and a ``# noqa`` that is not needed."""
    (tmp_path / "pyproject.toml").write_text((REPO / "pyproject.toml").read_text())
    bad = tmp_path / "bad.py"
    bad.write_text("import sys\nimport os\n\nX = 1  # noqa: E501\nY = '" + "y" * 130 + "'\n")
    result = ruff("check", "--no-cache", "--output-format", "concise", str(bad), cwd=tmp_path)
    assert result.returncode == 1
    for code in ("F401", "I001", "E501", "RUF100"):
        assert code in result.stdout, (code, result.stdout)


def test_the_tree_is_formatted_by_ruff_format(ruff):
    """``ruff format`` (``[tool.ruff.format]``) would change no file: run it to fix a failure."""
    result = ruff("format", "--check", "--no-cache", *LINTED)
    assert result.returncode == 0, result.stdout + result.stderr


def test_ruff_format_check_reads_the_project_configuration(ruff, tmp_path):
    """The same configuration finds a file that is not formatted: single quotes and a
    misplaced space, against the project's double quotes."""
    (tmp_path / "pyproject.toml").write_text((REPO / "pyproject.toml").read_text())
    (tmp_path / "good.py").write_text('X = {"a": 1}\n')
    (tmp_path / "bad.py").write_text("X = { 'a' : 1 }\n")
    assert ruff("format", "--check", "--no-cache", "good.py", cwd=tmp_path).returncode == 0
    result = ruff("format", "--check", "--no-cache", "bad.py", cwd=tmp_path)
    assert result.returncode == 1 and "bad.py" in result.stdout + result.stderr
