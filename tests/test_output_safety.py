"""The output folder: planted symlinks are never followed, a foreign non-empty folder is
refused without --overwrite, and no run deletes a file it did not create."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from PIL import Image

from xsv_jax.cli import stream as cli
from xsv_jax.io import safe_files
from xsv_jax.io.export import write_colmap
from xsv_jax.io.pointcloud import write_ply
from xsv_jax.io.store import ChunkWriter, load_store

SIZE = "84"


def _victim(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    return victim


def _error(capsys, argv) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("xsv-stream: error: ")
    return err


def test_a_planted_temporary_symlink_is_not_followed(tmp_path):
    victim = _victim(tmp_path)
    store = tmp_path / "frames"
    store.mkdir()
    # the temporaries' old fixed names, planted as links to a file the user can write
    for name in ("manifest.json", "chunk_000000.npz"):
        os.symlink(victim, store / f".{name}.tmp")
    writer = ChunkWriter(store, chunk_frames=1)
    writer.append({"x": np.arange(3)})
    writer.close()
    assert victim.read_text() == "precious"
    np.testing.assert_array_equal(load_store(store)["x"], [np.arange(3)])
    assert not [
        p for p in os.listdir(store) if p.endswith(".tmp") and not os.path.islink(store / p)
    ]  # no temporary left behind


@pytest.mark.parametrize("writer", ["trajectory", "atomic", "ply", "colmap"])
def test_a_symlinked_output_file_is_refused(tmp_path, writer):
    victim = _victim(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    target = {
        "trajectory": "trajectory.txt",
        "atomic": "summary.json",
        "ply": "points.ply",
        "colmap": "colmap/images.txt",
    }[writer]
    (out / target).parent.mkdir(exist_ok=True)
    os.symlink(victim, out / target)
    with pytest.raises(safe_files.OutputPathError, match="it is a symlink"):
        if writer == "trajectory":
            safe_files.create_new(out / target)
        elif writer == "atomic":
            safe_files.atomic_write(out / target, lambda f: f.write(b"{}"))
        elif writer == "ply":
            write_ply(out / target, np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8))
        else:
            eye = np.eye(3, 4)[None]
            write_colmap(
                out / "colmap", eye, np.eye(3)[None], (4, 4), ["a.png"], np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
            )
    assert victim.read_text() == "precious"


def test_a_hard_link_keeps_its_content(tmp_path):
    victim = _victim(tmp_path)
    os.link(victim, tmp_path / "trajectory.txt")
    with safe_files.create_new(tmp_path / "trajectory.txt") as f:
        f.write("new")
    assert victim.read_text() == "precious"
    assert (tmp_path / "trajectory.txt").read_text() == "new"


def test_a_symlinked_sub_folder_is_refused(tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "out").mkdir()
    os.symlink(elsewhere, tmp_path / "out" / "frames")
    with pytest.raises(safe_files.OutputPathError, match="symlink"):
        safe_files.ensure_dir(tmp_path / "out" / "frames")
    assert not safe_files.is_previous_run(tmp_path / "out")


def test_a_new_store_deletes_only_the_chunks_its_predecessor_listed(tmp_path):
    store = tmp_path / "frames"
    writer = ChunkWriter(store, chunk_frames=1)
    writer.append({"x": np.arange(2)})
    writer.close()
    foreign = store / "chunk_000007.npz"
    foreign.write_bytes(b"not ours")
    manifest = json.loads((store / "manifest.json").read_text())
    manifest["chunks"].append({"file": "../victim.txt", "first": 1, "frames": 1})
    (store / "manifest.json").write_text(json.dumps(manifest))
    victim = _victim(tmp_path)
    ChunkWriter(store, chunk_frames=1).close()
    assert foreign.read_bytes() == b"not ours" and victim.read_text() == "precious"
    assert not (store / "chunk_000000.npz").exists()


def _frame(tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    Image.new("RGB", (84, 56), (90, 120, 30)).save(folder / "000.png")
    return folder


def test_a_foreign_non_empty_out_is_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "home"
    out.mkdir()
    (out / "trajectory.txt").write_text("my notes")
    (out / "frames").mkdir()
    (out / "frames" / "chunk_000000.npz").write_bytes(b"my data")
    err = _error(capsys, [str(_frame(tmp_path)), "--out", str(out), "--size", SIZE])
    assert "is not empty and holds no previous run" in err and "--overwrite" in err
    assert (out / "trajectory.txt").read_text() == "my notes"
    assert (out / "frames" / "chunk_000000.npz").read_bytes() == b"my data"
    assert sorted(os.listdir(out)) == ["frames", "trajectory.txt"]


def test_claim_rules(tmp_path):
    safe_files.claim_output_dir(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    safe_files.claim_output_dir(tmp_path / "empty")
    run = tmp_path / "run"
    ChunkWriter(run / "frames").close()
    (run / "trajectory.txt").write_text("#")
    safe_files.claim_output_dir(run)  # a previous run of ours
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("x")
    with pytest.raises(safe_files.OutputPathError, match="not empty"):
        safe_files.claim_output_dir(foreign)
    safe_files.claim_output_dir(foreign, overwrite=True)
    (foreign / "frames").mkdir()
    (foreign / "frames" / "manifest.json").write_text("[1]")  # not a manifest
    with pytest.raises(safe_files.OutputPathError, match="not empty"):
        safe_files.claim_output_dir(foreign)


def test_a_rerun_refuses_a_planted_trajectory_link_in_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    ChunkWriter(out / "frames").close()  # a previous run of ours: no --overwrite needed
    victim = _victim(tmp_path)
    os.symlink(victim, out / "trajectory.txt")
    err = _error(capsys, [str(_frame(tmp_path)), "--out", str(out), "--size", SIZE, "--no-progress"])
    assert "trajectory.txt: it is a symlink" in err
    assert victim.read_text() == "precious"


@pytest.mark.slow
def test_overwrite_writes_into_a_foreign_folder_and_removes_nothing(tmp_path, capsys):
    out = tmp_path / "home"
    (out / "frames").mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    (out / "frames" / "chunk_000099.npz").write_bytes(b"mine too")
    assert (
        cli.main(
            [
                str(_frame(tmp_path)),
                "--out",
                str(out),
                "--random-weights",
                "--size",
                SIZE,
                "--overwrite",
                "--no-progress",
                "--export",
                "ply",
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "frames" / "chunk_000099.npz").read_bytes() == b"mine too"
    assert load_store(out / "frames")["images"].shape[0] == 1
    assert safe_files.is_previous_run(out)


def test_a_planted_fifo_manifest_neither_blocks_nor_deletes(tmp_path):
    store = tmp_path / "frames"
    store.mkdir()
    (store / "chunk_000000.npz").write_bytes(b"foreign")
    os.mkfifo(store / "manifest.json")
    writer = ChunkWriter(store, chunk_frames=1)  # would block reading the FIFO
    writer.close()
    assert not (store / "manifest.json").is_fifo() and (store / "manifest.json").is_file()
    assert (store / "chunk_000000.npz").read_bytes() == b"foreign"  # listed nowhere: kept


def _two_chunk_store(tmp_path):
    store = tmp_path / "out" / "frames"
    writer = ChunkWriter(store, chunk_frames=1)
    writer.append({"x": np.arange(2)})
    writer.append({"x": np.arange(2) + 1})
    writer.close()
    return store


@pytest.mark.parametrize(
    "plant",
    ["outside the store", "a symlinked chunk", "not a chunk name", "another position's chunk", "frames not an int"],
)
def test_resume_moves_only_the_chunks_its_store_wrote(tmp_path, plant):
    """``--resume`` (``reopen_store``) renames the chunks the manifest lists: each name is
    checked as the store checks it (and must be the chunk of its position) before any moves."""
    store = _two_chunk_store(tmp_path)
    manifest = json.loads((store / "manifest.json").read_text())
    victim = tmp_path / "out" / "victim.npz"
    victim.write_bytes(b"precious")
    first = manifest["chunks"][0]
    if plant == "outside the store":
        (store / ".resume_..").mkdir()  # so that the rename outside the store would succeed
        first["file"] = "../victim.npz"
    elif plant == "a symlinked chunk":
        (store / "chunk_000000.npz").unlink()
        (store / "chunk_000000.npz").symlink_to(victim)
    elif plant == "not a chunk name":
        (store / "notes.txt").write_text("mine")
        first["file"] = "notes.txt"
    elif plant == "another position's chunk":
        first["file"] = "chunk_000001.npz"
    else:
        first["frames"] = "1"
    (store / "manifest.json").write_text(json.dumps(manifest))
    before = {p.name: (p.is_symlink(), p.read_bytes() if p.is_file() else None) for p in store.iterdir()}
    with pytest.raises(cli.UsageError, match="not a chunk file this store wrote .*refusing to resume"):
        cli.reopen_store(store, 1, 2)
    assert victim.read_bytes() == b"precious"
    assert {p.name: (p.is_symlink(), p.read_bytes() if p.is_file() else None) for p in store.iterdir()} == before


def test_resume_reopens_a_store_of_ours(tmp_path):
    store = _two_chunk_store(tmp_path)
    writer = cli.reopen_store(store, 1, 1)  # the second chunk came after the state
    writer.append({"x": np.arange(2) + 5})
    writer.close()
    assert [c["file"] for c in json.loads((store / "manifest.json").read_text())["chunks"]] == [
        "chunk_000000.npz",
        "chunk_000001.npz",
    ]
    np.testing.assert_array_equal(load_store(store)["x"], [[0, 1], [5, 6]])
