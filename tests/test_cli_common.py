"""What every command line shares: one-line argument errors (exit code 2, the usage only on
--help), -q/-v, xsv-convert's exit codes, and the persistent compilation cache."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

from convert.cli import main as convert_main
from xsv_jax.cli import Console, bench, compile_cache_dir
from xsv_jax.cli import demo as demo_cli
from xsv_jax.cli import eval as eval_cli
from xsv_jax.cli import stream as stream_cli
from xsv_jax.cli import train as train_cli

MAINS = {
    "xsv-stream": stream_cli.main,
    "xsv-convert": convert_main,
    "xsv-bench": bench.main,
    "xsv-eval": eval_cli.main,
    "xsv-demo": demo_cli.main,
    "xsv-train": train_cli.main,
}  # each refuses these before any model or server
REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("prog", sorted(MAINS))
def test_argument_errors_are_one_line_and_help_prints_the_usage(prog, capsys):
    main = MAINS[prog]
    for argv in (["--bogus-flag"], ["-q", "-v"]):
        assert main(argv) == 2
        captured = capsys.readouterr()
        err = captured.err.strip()
        assert err.startswith(f"{prog}: error: ") and "\n" not in err and "usage" not in err.split(":")[1], err
        assert captured.out == ""
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: {prog}") and "-q, --quiet" in out and "-v, --verbose" in out


def test_convert_errors_exit_2_in_one_line_with_the_config_hint(tmp_path, capsys):
    from conftest import tiny_path

    out = tmp_path / "out"
    assert convert_main([str(tiny_path("weights.safetensors")), str(out), "-q"]) == 2  # the released architecture
    err = capsys.readouterr().err.strip()
    assert err.startswith("xsv-convert: error: checkpoint does not match the model") and "\n" not in err, err
    assert "pass --config ARCH.json" in err and not out.exists()
    assert convert_main([str(tmp_path / "missing.pth"), str(out), "-q"]) == 2
    assert capsys.readouterr().err.startswith("xsv-convert: error: ")


def test_console_levels(capsys):
    for level, shown in ((-2, []), (-1, ["result"]), (0, ["result", "info"]), (1, ["result", "info", "debug"])):
        console = Console(level)
        console.result("result")
        console.info("info")
        console.debug("debug")
        assert capsys.readouterr().out.split() == shown
        assert console.progress == (level >= 0) and console.warnings == (level >= -1)


def test_stream_quiet_and_verbose(tmp_path, capsys):
    """-q: the result lines only (the accuracy on the built-in scene, what was written), no
    progress bar; -v adds the settings and the chunks written."""
    common = [
        "--frames",
        "2",
        "--random-weights",
        "--size",
        "84",
        "--chunk-frames",
        "1",
    ]  # the program of test_cli_stream.py
    assert stream_cli.main(common + ["--out", str(tmp_path / "q"), "-q"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    assert lines[0].startswith("WARNING: the model has RANDOM weights") and lines[-1].startswith(
        f"wrote {tmp_path / 'q'}"
    )
    assert lines[1].startswith("accuracy vs the scene's ground truth") and lines[1].endswith("-- of RANDOM weights")
    assert len(lines) == 3 and captured.err == ""
    assert stream_cli.main(common + ["--out", str(tmp_path / "v"), "-v", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "compilation cache:" in out and "settings:" in out and "wrote frames 1..1" in out
    assert json.loads((tmp_path / "v" / "summary.json").read_text())["compile_cache"]["enabled"]


def _stream_process(tmp_path, name, *extra):
    """xsv-stream in a process of its own with XSV_CACHE in tmp_path and no compilation cache
    inherited (the default a user gets); returns its summary."""
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("JAX_COMPILATION_CACHE") and not k.startswith("JAX_PERSISTENT_CACHE")
    }
    env.update(
        XSV_CACHE=str(tmp_path / "cache"),
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]),
    )
    out = tmp_path / name
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "xsv_jax.cli.stream",
            "--frames",
            "2",
            "--random-weights",
            "--size",
            "28",
            "-q",
            "--out",
            str(out),
            *extra,
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads((out / "summary.json").read_text())


def _fresh_then_warm(tmp_path, monkeypatch):
    """Two runs in processes of their own with an empty $XSV_CACHE: the compile cache's folder,
    its entries after the first run and the two runs' compile_cache records."""
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XSV_CACHE", str(tmp_path / "cache"))
    folder = compile_cache_dir()
    assert folder == tmp_path / "cache" / "jax_compilation_cache"
    first = _stream_process(tmp_path, "first")["compile_cache"]
    entries = sorted(p.name for p in folder.iterdir())
    return folder, entries, first, _stream_process(tmp_path, "second")["compile_cache"]


def test_compilation_cache_is_persistent(tmp_path, monkeypatch):
    """The first run compiles into $XSV_CACHE/jax_compilation_cache, the second reads every
    program back (hits, no misses)."""
    folder, entries, first, second = _fresh_then_warm(tmp_path, monkeypatch)
    assert first["enabled"] and first["dir"] == str(folder) and first["hits"] == 0 and first["misses"] > 0
    assert entries
    assert second["hits"] >= 1 and second["misses"] == 0, second


@pytest.mark.slow
def test_no_compile_cache_neither_reads_nor_writes_it(tmp_path, monkeypatch):
    folder, entries, _, _ = _fresh_then_warm(tmp_path, monkeypatch)
    off = _stream_process(tmp_path, "off", "--no-compile-cache")["compile_cache"]
    assert not off["enabled"] and off["hits"] == off["misses"] == 0
    assert sorted(p.name for p in folder.iterdir()) == entries


def test_make_stream_installs_the_video_extra():
    """`make stream` streams an .mp4 on a fresh machine: its install line has the video extra."""
    makefile = (REPO / "Makefile").read_text()
    install = [line for line in makefile.splitlines() if "pip install" in line]
    assert install and all('".[test,video]"' in line for line in install), install
