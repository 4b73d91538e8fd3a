"""Structure-aware fuzzing of the pickle reader: grammar-built opcode programs over the
object kinds the reader creates (``xsv_jax.testing.pickle_grammar``), driven by Hypothesis
(a few hundred cases in the default tier, 20 000 in the slow one) and, where it is installed,
by atheris (coverage-guided, in a subprocess with a memory limit). Every outcome must be a
load that keeps the reader's invariants or a documented ``CheckpointError``."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from xsv_jax.testing import pickle_grammar as grammar
from xsv_jax.testing.pth_writer import ops as o


def chooser(data: bytes) -> grammar.Choose:
    """``choose(n)`` reading the choices from ``data`` (0 once it is used up), so that
    Hypothesis shrinks a failing program by shrinking bytes."""
    pos = [0]

    def choose(n: int) -> int:
        if n <= 1 or pos[0] >= len(data):
            return 0
        pos[0] += 1
        return data[pos[0] - 1] % n

    return choose


_PROGRAMS = st.binary(min_size=1, max_size=400)
_SETTINGS = dict(deadline=None, database=None, suppress_health_check=list(HealthCheck))


@settings(max_examples=300, derandomize=True, **_SETTINGS)
@given(_PROGRAMS)
def test_fuzzed_programs_load_or_are_refused(choices):
    grammar.check(grammar.generate(chooser(choices)))


@pytest.mark.slow
@settings(max_examples=20_000, **_SETTINGS)
@given(_PROGRAMS)
def test_fuzzed_programs_load_or_are_refused_many(choices):
    grammar.check(grammar.generate(chooser(choices)))


def test_the_grammar_reaches_every_kind_and_outcome():
    import random

    rng = random.Random(7)
    programs = [grammar.generate(lambda n: rng.randrange(n)) for _ in range(400)]
    outcomes = {grammar.check(p) for p in programs}
    assert outcomes == {"loaded", "refused"}
    joined = b"".join(programs)
    for needle in (
        o.ordered_dict(),
        o.BUILD,
        o.BINPERSID,
        b"_rebuild_tensor_v2",
        o.str("items"),
        o.str("_metadata"),
        b"\x81",
    ):
        assert needle in joined, needle


def test_the_oracle_flags_what_the_masquerade_needs():
    class Shady(dict):
        pass

    fake = Shady(w=1)
    fake.items = lambda: ()  # what BUILD could do to a real OrderedDict
    with pytest.raises(AssertionError, match="carries attributes the file set"):
        grammar.reader_objects_ok(fake, strict_types=False)
    with pytest.raises(AssertionError, match="the reader made a Shady"):
        grammar.reader_objects_ok(Shady(), strict_types=True)


def test_the_oracle_reports_a_fake_tensor_after_a_wrong_type(monkeypatch):
    import collections

    from xsv_jax.loading import pth

    # a reader fooled twice: it made a real OrderedDict, and takes it for a tensor
    monkeypatch.setattr(grammar, "unpickle", lambda *a, **k: {"w": collections.OrderedDict()})
    monkeypatch.setattr(pth, "_select_state_dict", lambda obj: obj)
    with pytest.raises(AssertionError) as err:
        grammar.check(o.PROTO2 + o.EMPTY_DICT + o.STOP)
    assert "the reader made a OrderedDict" in str(err.value)
    assert "'w': a OrderedDict is taken for a tensor" in str(err.value)


def test_the_oracle_flags_a_stand_in_given_attributes_and_puts_it_back():
    from xsv_jax.loading import pth

    pth._rebuild_tensor_v2.items = "planted"  # what a BUILD on the global would leave
    with pytest.raises(AssertionError, match="reader's stand-ins: .*_rebuild_tensor_v2: .*items"):
        grammar.check(o.PROTO2 + o.NONE + o.STOP)
    assert not hasattr(pth._rebuild_tensor_v2, "items")
    assert grammar.check(o.PROTO2 + o.NONE + o.STOP) == "refused"


_ATHERIS = textwrap.dedent("""
    import sys
    import atheris

    # The libraries are imported first, uninstrumented: instrumenting jax and flax takes
    # gigabytes of memory (over the run's limit) and covers nothing of the reader.
    import flax, jax, ml_dtypes, numpy  # noqa: F401

    with atheris.instrument_imports(include=["xsv_jax"]):
        from xsv_jax.loading import pth, unpickler
        from xsv_jax.testing import pickle_grammar as grammar

    def one(data):
        fdp = atheris.FuzzedDataProvider(data)
        grammar.check(grammar.generate(
            lambda n: fdp.ConsumeIntInRange(0, n - 1) if n > 1 else 0))

    atheris.Setup(sys.argv, one)
    atheris.Fuzz()
""")


@pytest.mark.slow
def test_atheris_fuzzes_the_grammar(tmp_path):
    pytest.importorskip("atheris")
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([os.getcwd(), *sys.path]))
    # libFuzzer's memory limit reads the process's peak RSS, which Linux carries across
    # exec: a child exec'd straight from a big test worker starts "over the limit". A shell
    # that forks the fuzzer (the command is not its last) gives it a fresh peak.
    proc = subprocess.run(
        [
            "/bin/sh",
            "-c",
            '"$@"; exit $?',
            "sh",
            sys.executable,
            "-c",
            _ATHERIS,
            "-runs=20000",
            "-rss_limit_mb=2048",
            "-max_len=512",
            "-seed=1",
            f"-artifact_prefix={tmp_path}/",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
        cwd=os.getcwd(),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Done 20000 runs" in proc.stderr
