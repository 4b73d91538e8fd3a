"""Shared test helpers: where the reference fixtures live, and loading them.

The golden outputs of the PyTorch reference are read from ``$XSV_FIXTURES``
(default: ``../shared/fixtures`` next to the repository). Tests that need them
skip with that reason when they are absent; every other test still runs.

With ``--require-fixtures``, or when the ``CI`` environment variable is set (to anything
but ``""``, ``0``, ``false`` or ``no``), absent fixtures are an error instead: the run stops
at start-up if the fixture directory is missing, and a test whose file is missing fails, so
CI cannot pass with the parity tests skipped.

Tests read fixtures only through ``fixture_path``, ``tiny_path``, ``load_npz`` and
``load_json``.
"""

from __future__ import annotations

import atexit
import json
import os
import pathlib
import shutil
import tempfile

import hypothesis
import jax
import numpy as np
import pytest

jax.config.update("jax_default_matmul_precision", "highest")

# The mutation check (tools/mutants.py) runs the property tests without shrinking: it only needs
# to know that a mutant fails them.
hypothesis.settings.register_profile("mutants", phases=[hypothesis.Phase.explicit, hypothesis.Phase.generate])
hypothesis.settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
FIXTURES = pathlib.Path(os.environ.get("XSV_FIXTURES", REPO_ROOT.parent / "shared" / "fixtures"))
TINY = FIXTURES / "tiny"
_REQUIRED = {"fixtures": False}  # set from the command line and CI at configure time


def pytest_addoption(parser):
    parser.addoption(
        "--require-fixtures",
        action="store_true",
        help="fail, instead of skipping, when the reference fixtures are absent "
        "(implied by a set CI environment variable)",
    )


def in_ci() -> bool:
    """Whether ``$CI`` is set to anything but ``""``, ``0``, ``false`` or ``no``: nothing that
    guards a claim may skip there."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def fixtures_required(config) -> bool:
    """Whether absent fixtures fail the run: ``--require-fixtures`` or a truthy ``$CI``."""
    return bool(config.getoption("--require-fixtures")) or in_ci()


def pytest_configure(config):
    _REQUIRED["fixtures"] = fixtures_required(config)
    if not hasattr(config, "workerinput"):  # the main process, before xdist starts workers
        _share_compilations()
        if is_default_tier(config):
            _compile_for_speed()
    if _REQUIRED["fixtures"] and not TINY.is_dir():
        raise pytest.UsageError(
            f"reference fixtures required (--require-fixtures or CI set) but {TINY} is not a "
            f"directory; set XSV_FIXTURES to the fixture root"
        )


#: The slowest test modules (minutes on 2 cores, the whole run's), longest first. With ``--dist
#: loadfile`` xdist hands out whole modules in collection order (:func:`pytest_xdist_make_scheduler`
#: turns off xdist's own order, most tests first, which handed out the run's longest module, the
#: two-test ``test_mutants.py``, last), so starting these first keeps one long module from
#: running alone at the end. Modules not listed follow in their usual order, then
#: :data:`MODULES_LAST`.
SLOW_MODULES_FIRST = (
    "test_config_space.py",
    "test_ovggt.py",
    "test_train_cli.py",
    "test_cache_oracle.py",
    "test_stream.py",
    "test_stream_programs.py",  # one unit with test_stream.py (SAME_WORKER)
    "test_sharding.py",
    "test_train.py",
    "test_compression_parity.py",
    "test_eval_synthetic.py",
    "test_notebooks.py",
    "test_infinite.py",
    "test_resume.py",
    "test_cli_stream.py",
    "test_distributed.py",
    "test_train_stream.py",
    "test_cli_common.py",
    "test_parity.py",
    "test_checkpoint.py",
    "test_readme.py",
    "test_side_by_side.py",
    "test_conftest.py",
    "test_examples.py",
)

#: Modules run after every other: the mutation check's scratch copies run tests whose unmutated
#: programs the run has compiled by then (one compilation cache for the session), in minutes
#: instead of most of an hour, two mutants at a time (the other worker is done or nearly).
MODULES_LAST = ("test_mutants.py",)


def module_rank(name: str) -> int:
    """Where a module runs: :data:`SLOW_MODULES_FIRST` in order, the others, :data:`MODULES_LAST`."""
    if name in SLOW_MODULES_FIRST:
        return SLOW_MODULES_FIRST.index(name)
    if name in MODULES_LAST:
        return len(SLOW_MODULES_FIRST) + 1 + MODULES_LAST.index(name)
    return len(SLOW_MODULES_FIRST)


@pytest.hookimpl(tryfirst=True)  # before ``-m`` deselects by marker
def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: module_rank(item.path.name))  # stable: the order within a module kept
    _mark_the_slow_tier(config, items)


#: Modules that compile the same programs (test_stream.py's small model, frame size, caches and
#: clips) run on one xdist worker, each program compiled once for both: module -> the module
#: whose worker takes it.
SAME_WORKER = {"test_stream_programs.py": "test_stream.py"}


def scheduling_scope(nodeid: str) -> str:
    """The unit xdist hands to a worker for ``nodeid``: its module's path, or that of the module
    :data:`SAME_WORKER` pairs it with."""
    path = nodeid.split("::", 1)[0]
    folder, _, name = path.rpartition("/")
    partner = SAME_WORKER.get(name)
    return path if partner is None else f"{folder}/{partner}" if folder else partner


@pytest.hookimpl(optionalhook=True, tryfirst=True)
def pytest_xdist_make_scheduler(config, log):
    """``--dist loadfile`` (the Makefile's), with :data:`SAME_WORKER`'s modules kept together,
    handed out in collection order (:func:`module_rank`)."""
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    config.option.loadscopereorder = False  # xdist >= 3.6 would hand out the most tests first

    class ModulesSharingPrograms(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return scheduling_scope(nodeid)

    return ModulesSharingPrograms(config, log)


def _mark_the_slow_tier(config, items) -> None:
    """Marks ``slow`` the tests :data:`tiers.SLOW_TESTS` leaves to the slow tier; on a run that
    collects whole folders, an entry naming no collected test stops the run (it would move
    nothing, silently)."""
    import tiers

    for item in items:
        if tiers.slow_reason(item.nodeid) is not None:
            item.add_marker(pytest.mark.slow)
    whole_suite = all(os.path.isdir(str(a)) for a in config.args)  # folders, not modules or ids
    stale = tiers.unmatched(item.nodeid for item in items) if whole_suite and not config.option.keyword else []
    if stale:
        raise pytest.UsageError(f"tests/tiers.py names tests that were not collected: {stale}")


#: The XLA flag of a default-tier run: LLVM's optimization level 0 for the CPU programs. The
#: suite's time is mostly XLA compiling small programs that then run for milliseconds, and
#: level 0 halves the backend's compile (docs/testing.md has the times). The programs compute
#: the same operations in the same order; LLVM's optimizations still change the last bits of
#: some results (about 1e-6 relative), inside every parity bound of the suite. ``make
#: test-all`` (CI) compiles at XLA's default level, as users run.
DEFAULT_TIER_XLA_FLAG = "--xla_backend_optimization_level=0"


def is_default_tier(config) -> bool:
    """Whether this run is the default tier: ``-m "not slow"``, as ``make test`` runs it."""
    return " ".join((config.option.markexpr or "").split()) == "not slow"


def _compile_for_speed() -> None:
    """Adds :data:`DEFAULT_TIER_XLA_FLAG` to ``$XLA_FLAGS`` before JAX starts its CPU backend:
    this process, the xdist workers and every process a test starts read it from there."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise pytest.UsageError("the JAX backend started before the conftest could set XLA_FLAGS")
    flags = os.environ.get("XLA_FLAGS", "").split()
    if DEFAULT_TIER_XLA_FLAG not in flags:
        os.environ["XLA_FLAGS"] = " ".join([*flags, DEFAULT_TIER_XLA_FLAG])


def _share_compilations() -> None:
    """One JAX compilation cache for this test session: the xdist workers and every process
    a test starts (the CLIs, the two-process jobs, the notebooks) compile a program the first
    time any of them needs it and read it back after that. The directory is new for each
    session and removed at its end, so every program is compiled at least once per run."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    path = tempfile.mkdtemp(prefix="xsv-jax-test-compilations-")
    atexit.register(shutil.rmtree, path, True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path  # inherited by every process
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    jax.config.update("jax_compilation_cache_dir", path)  # this one imported JAX already
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"])
    )


def fixture_path(name: str) -> pathlib.Path:
    """Path of a file under the fixture root (e.g. ``streamvggt_full_keys.json``).

    Skips the test when it is absent, or fails it when fixtures are required.
    """
    path = FIXTURES / name
    if not path.exists():
        message = f"reference fixture {path} not found (set XSV_FIXTURES)"
        if _REQUIRED["fixtures"]:
            pytest.fail(message + "; fixtures are required (--require-fixtures or CI)")
        pytest.skip(message)
    return path


def tiny_path(name: str) -> pathlib.Path:
    """Path of a file in the tiny fixture set; skips (or fails, see above) when it is absent."""
    return fixture_path(f"tiny/{name}")


def load_npz(name: str) -> dict[str, np.ndarray]:
    """All arrays of ``tiny/<name>`` (an .npz file), loaded into memory."""
    with np.load(tiny_path(name), allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def load_json(name: str) -> dict:
    """``tiny/<name>`` parsed as JSON."""
    return json.loads(tiny_path(name).read_text())


def rel_err(ours, ref) -> float:
    """max |ours - ref| / max |ref|, the parity figure used throughout the tests."""
    ours = np.asarray(ours, np.float64)
    ref = np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    return float(np.max(np.abs(ours - ref)) / max(np.max(np.abs(ref)), 1e-30))


def jaxpr_eqns(jaxpr):
    """Every equation of ``jaxpr`` (a ``jax.make_jaxpr(...).jaxpr``), those of loop bodies,
    conditionals and nested calls included."""
    import jax.extend.core

    for eqn in jaxpr.eqns:
        yield eqn
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from jaxpr_eqns(sub)


def count_calls(monkeypatch, module, name: str) -> dict:
    """Counts the calls of ``module.name`` from now on (under ``jit``: its traces)."""
    calls = {"n": 0}
    original = getattr(module, name)

    def counted(*args, **kw):
        calls["n"] += 1
        return original(*args, **kw)

    monkeypatch.setattr(module, name, counted)
    return calls


def load_family_fixture(folder: pathlib.Path):
    """``(meta, golden, aggregator params, config)`` of a family policy's fixture folder
    (``tests/data/<policy>``, written by ``tools/make_*_fixtures.py``): its ``meta.json``, its
    golden arrays, the reference's random weights as aggregator params (``weights.npz``, or the
    file its ``meta["weights"]`` names, relative to the folder), and the config of its small
    architecture."""
    import dataclasses

    import jax.numpy as jnp

    from xsv_jax import ModelConfig
    from xsv_jax.loading.params import state_dict_to_params

    meta = json.loads((folder / "meta.json").read_text())
    with np.load(folder / "golden.npz") as g:
        golden = {k: g[k] for k in g.files}
    with np.load(folder / meta.get("weights", "weights.npz")) as w:
        params, report = state_dict_to_params({k: w[k] for k in w.files})
    assert not report["missing"] and not report["unexpected"], report
    arch = meta["architecture"]
    tiny = ModelConfig.tiny(width=arch["embed_dim"], depth=arch["depth"])
    config = dataclasses.replace(
        tiny,
        aggregator=dataclasses.replace(
            tiny.aggregator,
            num_heads=arch["num_heads"],
            mlp_ratio=arch["mlp_ratio"],
            num_register_tokens=arch["num_register_tokens"],
            rope_freq=float(arch["rope_freq"]),
        ),
    )
    return meta, golden, jax.tree.map(jnp.asarray, params["aggregator"]), config


@pytest.fixture(scope="session")
def tiny_model():
    """(config, params, images [S,H,W,3], query_points) of the tiny reference model."""
    import jax.numpy as jnp
    from safetensors.numpy import load_file

    from xsv_jax import ModelConfig
    from xsv_jax.loading.params import state_dict_to_params

    config = ModelConfig.from_reference(load_json("config.json"))
    params, _ = state_dict_to_params(load_file(str(tiny_path("weights.safetensors"))))
    params = jax.tree.map(jnp.asarray, params)
    inputs = load_npz("inputs.npz")
    images = inputs["images"].transpose(0, 2, 3, 1)
    return config, params, images, inputs["query_points"]


@pytest.fixture(autouse=True)
def _cli_keeps_jax_caches(request, monkeypatch):
    """The stream CLI empties JAX's caches after its first step (``release_host_memory(
    clear_jax_caches=True)``): in a test worker that would make every later test trace and
    compile its programs again. Run in-process by a test, the CLI releases host memory but
    keeps the caches; a test marked ``real_release`` (one keeps the CLI's own call) is left alone."""
    if request.node.get_closest_marker("real_release"):
        return
    try:
        from xsv_jax.cli import stream as cli
    except Exception:  # the CLI's optional imports: nothing to patch
        return
    original = cli.release_host_memory

    def keep_caches(*args, clear_jax_caches=False, **kw):
        return original(*args, **kw)

    monkeypatch.setattr(cli, "release_host_memory", keep_caches)
