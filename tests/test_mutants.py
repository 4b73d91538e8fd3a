"""The mutation check (``tools/mutants.py``) in the slow tier: every one-line change to a core
rule that it lists makes at least one of the tests named beside it fail (slow tier); the table
itself (each mutant's text found once, its tests where it names them) in the default tier."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import conftest
from conftest import REPO_ROOT


def _table():
    """tools/mutants.py, imported."""
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import mutants

    return mutants


def test_the_table_names_at_least_fifteen_rules_each_with_tests():
    mutants = _table()

    assert len(mutants.MUTANTS) >= 15
    assert mutants.LEVEL_0 == conftest.DEFAULT_TIER_XLA_FLAG  # mutants compile as the default tier
    assert len({m.name for m in mutants.MUTANTS}) == len(mutants.MUTANTS)
    for m in mutants.MUTANTS:
        assert m.tests and m.old != m.new, m.name
        assert (REPO_ROOT / m.path).read_text().count(m.old) == 1, f"{m.name}: its text moved"
        for test in m.tests:  # a test that moved would make its mutant 'survive'
            path, _, name = test.partition("::")
            assert (REPO_ROOT / path).is_file(), f"{m.name}: {path} moved"
            if name:
                assert f"def {name.split('[')[0]}(" in (REPO_ROOT / path).read_text(), f"{m.name}: {test} moved"


@pytest.mark.slow  # each mutant runs its tests in a scratch copy; last in the run (conftest.MODULES_LAST)
def test_every_mutant_is_caught(tmp_path):
    report = tmp_path / "mutants.json"
    proc = subprocess.run(
        [sys.executable, str(REPO_ROOT / "tools" / "mutants.py"), "--json", str(report), "--jobs", "2"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=3600,
    )
    print(proc.stdout)
    results = json.loads(report.read_text())
    assert [r["name"] for r in results] == [m.name for m in _table().MUTANTS]  # every mutant run
    survivors = [r for r in results if not r["caught"]]
    assert not survivors, proc.stdout + proc.stderr[-2000:]
    assert proc.returncode == 0
