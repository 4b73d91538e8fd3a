"""The mutation check (``tools/mutants.py``) in the slow tier: every one-line change to a core
rule that it lists makes at least one of the tests named beside it fail (slow tier); the table
itself (each mutant's text found once, its tests where it names them) in the default tier."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO_ROOT


def test_the_table_names_at_least_fifteen_rules_each_with_tests():
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import mutants

    assert len(mutants.MUTANTS) >= 15
    assert len({m.name for m in mutants.MUTANTS}) == len(mutants.MUTANTS)
    for m in mutants.MUTANTS:
        assert m.tests and m.old != m.new, m.name
        assert (REPO_ROOT / m.path).read_text().count(m.old) == 1, f"{m.name}: its text moved"
        for test in m.tests:  # a test that moved would make its mutant 'survive'
            path, _, name = test.partition("::")
            assert (REPO_ROOT / path).is_file(), f"{m.name}: {path} moved"
            if name:
                assert f"def {name.split('[')[0]}(" in (REPO_ROOT / path).read_text(), f"{m.name}: {test} moved"


@pytest.mark.slow  # each mutant runs its tests in a scratch copy
def test_every_mutant_is_caught(tmp_path):
    report = tmp_path / "mutants.json"
    proc = subprocess.run(
        [sys.executable, str(REPO_ROOT / "tools" / "mutants.py"), "--json", str(report)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=3600,
    )
    print(proc.stdout)
    results = json.loads(report.read_text())
    survivors = [r for r in results if not r["caught"]]
    assert not survivors, proc.stdout + proc.stderr[-2000:]
    assert proc.returncode == 0
