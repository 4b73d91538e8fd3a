"""The fixture policy of tests/conftest.py: absent fixtures skip, unless CI requires them.

Each case runs pytest in a subprocess on a two-test probe (one test needs a fixture file, one
does not), with ``XSV_FIXTURES`` pointing at an empty directory.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import types

import pytest

TESTS = pathlib.Path(__file__).resolve().parent
PROBE = """
from conftest import tiny_path


def test_needs_fixture():
    tiny_path("config.json")


def test_plain():
    pass
"""


@pytest.fixture(scope="module")
def probe(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe")
    (root / "test_probe.py").write_text(PROBE)
    return root


def _pytest(probe: pathlib.Path, fixtures: pathlib.Path, *args: str, ci: str | None = None):
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "PYTEST_ADDOPTS", "XLA_FLAGS")}
    env.update(
        XSV_FIXTURES=str(fixtures),
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([str(TESTS), str(TESTS.parent), env.get("PYTHONPATH", "")]),
    )
    if ci is not None:
        env["CI"] = ci
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-p",
        "conftest",
        "-p",
        "no:cacheprovider",
        "-p",
        "no:xdist",
        "--rootdir",
        str(probe),
        str(probe / "test_probe.py"),
        *args,
    ]
    return subprocess.run(cmd, env=env, cwd=probe, capture_output=True, text=True, timeout=120)


def test_missing_fixtures_skip_locally(probe, tmp_path):
    for ci in (None, "", "false", "0"):
        res = _pytest(probe, tmp_path, ci=ci)
        assert res.returncode == 0, res.stdout + res.stderr
        assert "1 passed, 1 skipped" in res.stdout, res.stdout


def test_missing_fixture_directory_fails_the_run_in_ci(probe, tmp_path):
    for args, ci in (((), "true"), (("--require-fixtures",), None)):
        res = _pytest(probe, tmp_path, *args, ci=ci)
        assert res.returncode != 0, res.stdout
        assert "fixtures required" in res.stdout + res.stderr
        assert "passed" not in res.stdout  # stopped before any test ran


def test_missing_fixture_file_fails_the_test_in_ci(probe, tmp_path):
    (tmp_path / "tiny").mkdir()  # the directory exists, the file does not
    res = _pytest(probe, tmp_path, ci="1")
    assert res.returncode == 1, res.stdout + res.stderr
    assert "1 failed, 1 passed" in res.stdout and "fixtures are required" in res.stdout


def test_session_shares_one_compilation_cache():
    """Every process of the session (this one, the xdist workers, the CLIs tests start) is
    pointed at one compilation cache directory, and this process's JAX uses it."""
    import jax

    path = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    assert path and os.path.isdir(path)
    assert jax.config.jax_compilation_cache_dir == path


FLAGS_PROBE = """
import os

print("XLA_FLAGS=" + repr(os.environ.get("XLA_FLAGS", "")))  # at collection, in every tier


def test_flags():
    pass
"""


@pytest.mark.parametrize(
    "markexpr, default_tier",
    [("not slow", True), (" not  slow ", True), ("", False), ("slow", False), ("not x", False)],
)
def test_the_default_tier_is_the_run_that_leaves_out_the_slow_tier(markexpr, default_tier):
    from conftest import is_default_tier

    config = types.SimpleNamespace(option=types.SimpleNamespace(markexpr=markexpr))
    assert is_default_tier(config) == default_tier


def test_the_default_tier_alone_compiles_at_optimization_level_0(tmp_path):
    """``make test`` (``-m "not slow"``) runs with XLA's CPU backend at LLVM level 0, for the
    processes it starts too (``make test-all`` at XLA's default: the test above)."""
    from conftest import DEFAULT_TIER_XLA_FLAG

    (tmp_path / "test_probe.py").write_text(FLAGS_PROBE)
    res = _pytest(tmp_path, tmp_path, "-s", "-m", "not slow")
    assert res.returncode == 0 and DEFAULT_TIER_XLA_FLAG in res.stdout, res.stdout + res.stderr


def test_slow_modules_listed_first_exist_and_run_first(request):
    import conftest

    assert all((TESTS / name).is_file() for name in conftest.SLOW_MODULES_FIRST + conftest.MODULES_LAST)
    order = list(dict.fromkeys(item.path.name for item in request.session.items))
    listed = [name for name in order if name in conftest.SLOW_MODULES_FIRST]
    assert order[: len(listed)] == listed == [n for n in conftest.SLOW_MODULES_FIRST if n in order]
    last = [name for name in order if name in conftest.MODULES_LAST]
    assert order[len(order) - len(last) :] == last


ORDER_PROBE = """
import os

import pytest


@pytest.mark.parametrize("case", range({cases}))
def test_{name}(case):
    with open(os.environ["ORDER_LOG"], "a") as log:
        log.write("{module}\\n")
"""


def _order_probe(root: pathlib.Path, modules: dict[str, int]) -> list[str]:
    """``modules`` (name -> its number of test cases) run under ``-n 1 --dist loadfile`` with the
    conftest: the module of each case, in the order they ran."""
    for module, cases in modules.items():
        (root / module).write_text(ORDER_PROBE.format(cases=cases, name=module[5:-3], module=module))
    log = root / "order.log"
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "PYTEST_ADDOPTS", "PYTEST_XDIST_WORKER")}
    env.update(
        ORDER_LOG=str(log),
        XSV_FIXTURES=str(root),
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([str(TESTS), str(TESTS.parent), env.get("PYTHONPATH", "")]),
    )
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-p", "no:cacheprovider", "--rootdir", str(root)]
    cmd += ["-n", "1", "--dist", "loadfile", *(str(root / m) for m in modules)]
    res = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    return log.read_text().split()


def test_xdist_hands_out_the_slow_modules_first_and_the_last_ones_last(tmp_path):
    """Under ``--dist loadfile`` (the Makefile's) a worker takes the modules in
    :func:`conftest.module_rank`'s order, not xdist's own (most tests first): a listed module of
    one test before an unlisted one of eight, a module of :data:`conftest.MODULES_LAST` after
    both although its file comes first."""
    import conftest

    first, last = conftest.SLOW_MODULES_FIRST[0], conftest.MODULES_LAST[0]
    ran = _order_probe(tmp_path, {last: 1, "test_unlisted.py": 8, first: 1})
    assert ran == [first] + ["test_unlisted.py"] * 8 + [last], ran


def test_the_tier_table_names_whole_tests_or_single_cases(monkeypatch):
    import tiers

    monkeypatch.setattr(
        tiers,
        "SLOW_TESTS",
        {"test_a.py::test_x": "all cases", "test_a.py::test_y[2]": "one case", "test_b.py::test_gone": "renamed"},
    )
    assert tiers.slow_reason("tests/test_a.py::test_x[1-2]") == "all cases"
    assert tiers.slow_reason("tests/test_a.py::test_y[2]") == "one case"
    assert tiers.slow_reason("tests/test_a.py::test_y[3]") is None
    assert tiers.slow_reason("tests/test_a.py::test_xx") is None
    assert tiers.unmatched(["tests/test_a.py::test_x[1]", "tests/test_a.py::test_y[2]"]) == ["test_b.py::test_gone"]


def _tier_probe(root: pathlib.Path, table: dict, *args: str):
    """pytest on a probe with its own ``tiers.py`` (first on the path, so the conftest reads it)."""
    (root / "test_probe.py").write_text("def test_keep():\n    pass\n\n\ndef test_move():\n    pass\n")
    (root / "tiers.py").write_text(
        (TESTS / "tiers.py").read_text().split("SLOW_TESTS: dict[str, str] = {")[0]
        + f"SLOW_TESTS = {table!r}\n"
        + "def slow_reason(nodeid):\n"
        + "    return SLOW_TESTS.get(nodeid.split('[', 1)[0])\n"
        + "def unmatched(nodeids):\n"
        + "    ids = set(nodeids)\n"
        + "    return [k for k in SLOW_TESTS if k not in ids]\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "PYTEST_ADDOPTS")}
    env.update(
        JAX_PLATFORMS="cpu",
        XSV_FIXTURES=str(root),
        PYTHONPATH=os.pathsep.join([str(root), str(TESTS), str(TESTS.parent), env.get("PYTHONPATH", "")]),
    )
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-p",
        "conftest",
        "-p",
        "no:cacheprovider",
        "-p",
        "no:xdist",
        "--rootdir",
        str(root),
        *args,
    ]
    return subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, timeout=120)


def test_the_tier_table_moves_what_it_names_to_the_slow_tier(tmp_path):
    res = _tier_probe(tmp_path, {"test_probe.py::test_move": "test_keep covers it"}, "-m", "not slow")
    assert res.returncode == 0 and "1 passed, 1 deselected" in res.stdout, res.stdout + res.stderr
    res = _tier_probe(tmp_path, {"test_probe.py::test_move": "test_keep covers it"}, "-m", "slow")
    assert res.returncode == 0 and "1 passed, 1 deselected" in res.stdout, res.stdout + res.stderr


def test_a_tier_entry_naming_no_test_stops_a_whole_suite_run(tmp_path):
    res = _tier_probe(tmp_path, {"test_probe.py::test_move": "ok", "test_probe.py::test_renamed": "stale"})
    assert res.returncode != 0 and "test_probe.py::test_renamed" in res.stdout + res.stderr, res.stdout
    assert "passed" not in res.stdout


def test_modules_sharing_programs_go_to_one_worker():
    """xdist hands test_stream.py and test_stream_programs.py out as one unit (they compile the
    same programs); every other module is its own unit."""
    from conftest import scheduling_scope

    stream = scheduling_scope("tests/test_stream.py::test_stream_scan_output_shapes")
    assert scheduling_scope("tests/test_stream_programs.py::test_stream_step_compiles_once_over_a_loop") == stream
    assert scheduling_scope("tests/test_stream_programs.py::test_x[case]") == stream == "tests/test_stream.py"
    assert scheduling_scope("test_stream_programs.py::t") == "test_stream.py"
    assert scheduling_scope("tests/test_train.py::test_a") == "tests/test_train.py"
