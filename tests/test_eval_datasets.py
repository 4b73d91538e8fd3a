"""Benchmark readers and ``xsv-eval`` end to end on tiny data sets written in each layout.

The built-in synthetic scene supplies images with exact depth and poses; each test writes
them in one benchmark's file layout. With the ground truth as the prediction (``--oracle``)
every metric must come out perfect; with a random tiny model they must be finite and in range.
"""

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from xsv_jax.cli.eval import main
from xsv_jax.evaluation.datasets import (
    BONN_SEQUENCES,
    NRGBD_K,
    SINTEL_SEQUENCES,
    iter_sequences,
    load_eval_images,
    read_sintel_dpt,
    write_sintel_dpt,
)
from xsv_jax.evaluation.runner import gt_points
from xsv_jax.scene import synthetic_scene

HW = (28, 42)
FRAMES = 3


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene(num_frames=FRAMES, image_hw=HW)


def _c2w(extrinsic):
    """[S, 3, 4] camera-from-world -> [S, 4, 4] camera-to-world."""
    out = np.tile(np.eye(4), (len(extrinsic), 1, 1))
    out[:, :3, :4] = extrinsic
    return np.linalg.inv(out)


def _save_rgb(path, image):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((image * 255).round().astype(np.uint8)).save(path)


def _save_depth16(path, depth, factor):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.clip(depth * factor, 1, 65534).round().astype(np.uint16)).save(path)


def _write_bonn(root, scene):
    for seq in BONN_SEQUENCES:
        base = root / "rgbd_bonn_dataset" / f"rgbd_bonn_{seq}"
        for i in range(FRAMES):
            _save_rgb(base / "rgb_110" / f"{i:05d}.png", scene["images"][i])
            _save_depth16(base / "depth_110" / f"{i:05d}.png", scene["depth"][i], 5000.0)


def _write_sintel(root, scene):
    for seq in SINTEL_SEQUENCES:
        for i in range(FRAMES):
            _save_rgb(root / "training" / "final" / seq / f"frame_{i + 1:04d}.png", scene["images"][i])
            (root / "training" / "depth" / seq).mkdir(parents=True, exist_ok=True)
            write_sintel_dpt(root / "training" / "depth" / seq / f"frame_{i + 1:04d}.dpt", scene["depth"][i])


def _write_kitti(root, scene):
    base = root / "depth_selection" / "val_selection_cropped"
    for seq in ("2011_09_26_drive_0002_sync_02", "2011_09_26_drive_0005_sync_02"):
        for i in range(FRAMES):
            _save_rgb(base / "image_gathered" / seq / f"{i:010d}.png", scene["images"][i])
            _save_depth16(base / "groundtruth_depth_gathered" / seq / f"{i:010d}.png", scene["depth"][i], 256.0)


def _write_tum(root, scene):
    from scipy.spatial.transform import Rotation

    c2w = _c2w(scene["extrinsic"].astype(np.float64))
    quat = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()
    for seq in ("rgbd_dataset_freiburg3_walking_xyz",):
        for i in range(FRAMES):
            _save_rgb(root / seq / "rgb_90" / f"{i:04d}.png", scene["images"][i])
        rows = np.concatenate([np.arange(FRAMES)[:, None] + 0.5, c2w[:, :3, 3], quat], axis=1)
        np.savetxt(root / seq / "groundtruth_90.txt", rows, header="timestamp tx ty tz qx qy qz qw")
    return c2w


def _write_scannet(root, scene):
    c2w = _c2w(scene["extrinsic"].astype(np.float64))
    for i in range(FRAMES):
        (root / "scene0707_00" / "color_90").mkdir(parents=True, exist_ok=True)
        Image.fromarray((scene["images"][i] * 255).astype(np.uint8)).save(
            root / "scene0707_00" / "color_90" / f"{i:06d}.jpg", quality=95
        )
    np.savetxt(root / "scene0707_00" / "pose_90.txt", c2w.reshape(FRAMES, 16))
    return c2w


def _write_nrgbd(root, scene):
    gl = np.diag([1.0, -1.0, -1.0, 1.0])
    c2w = _c2w(scene["extrinsic"].astype(np.float64)) @ gl  # stored with OpenGL camera axes
    base = root / "kitchen"
    for i in range(len(c2w)):
        _save_rgb(base / "images" / f"img{i}.png", scene["images"][i])
        _save_depth16(base / "depth" / f"depth{i}.png", scene["depth"][i], 1000.0)
    (base / "poses.txt").write_text("\n".join(" ".join(f"{v:.9f}" for v in row) for m in c2w for row in m))


def _write_seven_scenes(root, scene):
    c2w = _c2w(scene["extrinsic"].astype(np.float64))
    (root / "chess").mkdir(parents=True)
    (root / "chess" / "TestSplit.txt").write_text("sequence1\n")
    for i in range(FRAMES):
        base = root / "chess" / "seq-01"
        _save_rgb(base / f"frame-{i:06d}.color.png", scene["images"][i])
        _save_depth16(base / f"frame-{i:06d}.depth.proj.png", scene["depth"][i], 1000.0)
        np.savetxt(base / f"frame-{i:06d}.pose.txt", c2w[i])


def _run(capsys, *argv):
    assert main([*argv, "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out)


# ----------------------------------------------------------------------------- readers


def test_sintel_reader_round_trips_depth(tmp_path, scene):
    _write_sintel(tmp_path, scene)
    seqs = list(iter_sequences("sintel", tmp_path))
    assert [s.name for s in seqs] == list(SINTEL_SEQUENCES)
    np.testing.assert_array_equal(seqs[0].gt_depth(), scene["depth"])
    assert read_sintel_dpt(seqs[0].depth_paths[0]).shape == HW


def test_png_depth_readers_decode_their_units(tmp_path, scene):
    _write_bonn(tmp_path / "bonn", scene)
    _write_kitti(tmp_path / "kitti", scene)
    bonn = next(iter_sequences("bonn", tmp_path / "bonn"))
    kitti = list(iter_sequences("kitti", tmp_path / "kitti"))
    assert bonn.name == BONN_SEQUENCES[0] and len(kitti) == 2
    np.testing.assert_allclose(bonn.gt_depth(), scene["depth"], atol=0.5 / 5000)
    np.testing.assert_allclose(kitti[0].gt_depth(), scene["depth"], atol=0.5 / 256)


def test_pose_readers_give_camera_to_world(tmp_path, scene):
    tum_gt = _write_tum(tmp_path / "tum", scene)
    scannet_gt = _write_scannet(tmp_path / "scannet", scene)
    np.testing.assert_allclose(next(iter_sequences("tum", tmp_path / "tum")).poses_c2w, tum_gt, atol=1e-6)
    np.testing.assert_allclose(next(iter_sequences("scannet", tmp_path / "scannet")).poses_c2w, scannet_gt, atol=1e-6)


def test_nrgbd_points_match_the_scene(tmp_path, scene):
    _write_nrgbd(tmp_path, scene)
    seq = next(iter_sequences("nrgbd", tmp_path))
    np.testing.assert_allclose(seq.intrinsic, NRGBD_K)
    # the reader's poses (OpenGL axes converted) and depth, unprojected with the scene's camera
    seq = dataclasses.replace(seq, intrinsic=scene["intrinsic"][0].astype(np.float64))
    points, valid = gt_points(seq, HW)
    # the reference drops depth beyond 10 m
    np.testing.assert_array_equal(valid, scene["depth"] <= 10.0)
    assert valid.mean() > 0.5
    # millimetre depth quantisation along rays up to ~1.2 x the depth
    np.testing.assert_allclose(points[valid], scene["points"][valid], atol=1e-3)


def test_seven_scenes_keeps_every_200th_frame(tmp_path, scene):
    _write_seven_scenes(tmp_path, scene)
    seq = next(iter_sequences("7scenes", tmp_path))
    assert seq.name == "chess/seq-01" and len(seq.image_paths) == 1


def test_eval_loader_keeps_the_aspect_without_crop(tmp_path):
    _save_rgb(tmp_path / "a.png", np.zeros((480, 640, 3)))
    assert load_eval_images([tmp_path / "a.png"]).shape == (1, 378, 518, 3)


def test_missing_file_is_named(tmp_path, scene, capsys):
    _write_bonn(tmp_path, scene)
    missing = tmp_path / "rgbd_bonn_dataset" / "rgbd_bonn_balloon2" / "depth_110"
    for f in missing.iterdir():
        f.unlink()
    missing.rmdir()
    with pytest.raises(FileNotFoundError, match="depth_110"):
        next(iter_sequences("bonn", tmp_path))
    assert (
        main(
            [
                "video-depth",
                "--dataset",
                "bonn",
                "--root",
                str(tmp_path),
                "--oracle",
                "--no-progress",
                "--out",
                str(tmp_path / "out"),
            ]
        )
        == 2
    )
    assert "depth_110" in capsys.readouterr().err


# ----------------------------------------------------------------------------- end to end


def test_oracle_depth_is_perfect(tmp_path, scene, capsys):
    _write_sintel(tmp_path / "sintel", scene)
    _write_kitti(tmp_path / "kitti", scene)
    video = _run(
        capsys,
        "video-depth",
        "--dataset",
        "sintel",
        "--root",
        str(tmp_path / "sintel"),
        "--oracle",
        "--size",
        "42",
        "--out",
        str(tmp_path / "out_v"),
    )
    mono = _run(
        capsys,
        "mono-depth",
        "--dataset",
        "kitti",
        "--root",
        str(tmp_path / "kitti"),
        "--oracle",
        "--size",
        "42",
        "--out",
        str(tmp_path / "out_m"),
    )
    for res in (video, mono):
        assert res["abs_rel"] == pytest.approx(0.0, abs=1e-9) and res["delta_1.25"] == 1.0
    saved = json.loads((tmp_path / "out_v" / "result_scale.json").read_text())  # the reference's keys
    assert saved["Abs Rel"] == video["abs_rel"]
    assert json.loads((tmp_path / "out_m" / "metric.json").read_text())["δ < 1.25"] == 1.0
    assert len(json.loads((tmp_path / "out_v" / "per_sequence.json").read_text())) == len(SINTEL_SEQUENCES)
    table = (tmp_path / "out_v" / "table.md").read_text()
    # δ in percent in the table (as the paper and docs/evaluation.md), a fraction in the JSON files
    assert "δ < 1.25 (%) ↑" in table and "| ground truth | 0.000 | 100.0 |" in table, table
    run = json.loads((tmp_path / "out_v" / "run.json").read_text())
    assert run["model"]["weights"] == "ground truth (--oracle)" and run["settings"]["size"] == 42
    assert run["sequences"] == list(SINTEL_SEQUENCES) and run["mean"]["delta_1.25"] == 1.0
    assert (tmp_path / "out_v" / "alley_2" / "frame_0000.npy").exists()


def test_oracle_pose_and_recon_are_perfect(tmp_path, scene, capsys):
    _write_tum(tmp_path / "tum", scene)
    _write_nrgbd(tmp_path / "nrgbd", scene)
    pose = _run(
        capsys,
        "pose",
        "--dataset",
        "tum",
        "--root",
        str(tmp_path / "tum"),
        "--oracle",
        "--size",
        "42",
        "--out",
        str(tmp_path / "out_p"),
    )
    assert pose["ate"] == pytest.approx(0.0, abs=1e-6) and pose["rpe_rot"] == pytest.approx(0.0, abs=1e-3)
    recon = _run(
        capsys,
        "recon",
        "--dataset",
        "nrgbd",
        "--root",
        str(tmp_path / "nrgbd"),
        "--oracle",
        "--size",
        "42",
        "--out",
        str(tmp_path / "out_r"),
    )
    assert recon["acc"] == pytest.approx(0.0, abs=1e-6) and recon["comp"] == pytest.approx(0.0, abs=1e-6)
    # the aligned copy differs from the ground truth by rounding, which breaks ties between
    # equally distant grid neighbours differently in the two normal estimates
    assert recon["nc"] > 0.95


def test_max_sequences_reads_only_those_sequences(tmp_path, scene, capsys):
    """Bonn with only its first sequence on disk: --max-sequences 1 needs nothing else."""
    _write_bonn(tmp_path, scene)
    for seq in BONN_SEQUENCES[1:]:
        base = tmp_path / "rgbd_bonn_dataset" / f"rgbd_bonn_{seq}"
        for f in sorted(base.rglob("*"), reverse=True):
            f.unlink() if f.is_file() else f.rmdir()
        base.rmdir()
    res = _run(
        capsys,
        "video-depth",
        "--dataset",
        "bonn",
        "--root",
        str(tmp_path),
        "--oracle",
        "--size",
        "42",
        "--max-sequences",
        "1",
        "--out",
        str(tmp_path / "out"),
    )
    assert res["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert list(json.loads((tmp_path / "out" / "per_sequence.json").read_text())) == [BONN_SEQUENCES[0]]


def test_missing_sequence_is_found_before_streaming(tmp_path, scene):
    """A later sequence's folder is missing: the run stops naming it before predicting anything."""
    from xsv_jax.evaluation.runner import run_benchmark

    _write_bonn(tmp_path, scene)
    missing = tmp_path / "rgbd_bonn_dataset" / f"rgbd_bonn_{BONN_SEQUENCES[2]}" / "depth_110"
    for f in missing.iterdir():
        f.unlink()
    missing.rmdir()
    calls = []

    def predict(seq, images):
        calls.append(seq.name)
        raise AssertionError("streamed before every sequence was found")

    with pytest.raises(FileNotFoundError, match="depth_110"):
        run_benchmark("video-depth", "bonn", tmp_path, tmp_path / "out", predict, progress=False, long_side=42)
    assert calls == []


def test_argument_errors_are_one_line(tmp_path, capsys):
    for argv, text in (
        (["video-depth", "--root", str(tmp_path)], "video-depth needs --dataset"),
        (
            ["video-depth", "--dataset", "bonn", "--root", str(tmp_path), "--max-sequences", "0"],
            "--max-sequences must be >= 1, got 0",
        ),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("xsv-eval: error:") and text in err and "\n" not in err, err


def test_wrong_task_for_dataset_is_refused(tmp_path, capsys):
    assert main(["pose", "--dataset", "bonn", "--root", str(tmp_path), "--oracle", "--no-progress"]) == 2
    assert "pose runs on" in capsys.readouterr().err


def test_model_depth_and_pose_are_finite_and_in_range(tmp_path, scene, capsys):
    _write_bonn(tmp_path / "bonn", scene)
    _write_tum(tmp_path / "tum", scene)
    common = ["--random-weights", "--size", "42", "--cache-policy", "xstream", "--max-tokens", "16"]
    assert (
        main(
            [
                "video-depth",
                "--dataset",
                "bonn",
                "--root",
                str(tmp_path / "bonn"),
                "--max-sequences",
                "1",
                "--out",
                str(tmp_path / "out_v"),
                "--no-progress",
                *common,
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    depth = json.loads(captured.out)
    assert "RANDOM weights" in captured.err  # said, and recorded with the settings
    run = json.loads((tmp_path / "out_v" / "run.json").read_text())
    assert run["model"]["random"] and run["model"]["weights"] == "random" and run["model"]["num_params"] > 0
    assert run["settings"]["cache_policy"] == "xstream" and run["settings"]["max_tokens"] == 16
    assert run["settings"]["max_sequences"] == 1 and run["sequences"] == [BONN_SEQUENCES[0]]
    assert "RANDOM weights" in (tmp_path / "out_v" / "table.md").read_text()
    assert np.isfinite(depth["abs_rel"]) and depth["abs_rel"] >= 0
    assert 0.0 <= depth["delta_1.25"] <= depth["delta_1.25^2"] <= depth["delta_1.25^3"] <= 1.0
    pose = _run(
        capsys, "pose", "--dataset", "tum", "--root", str(tmp_path / "tum"), "--out", str(tmp_path / "out_p"), *common
    )
    assert all(np.isfinite(v) and v >= 0 for v in pose.values())
    assert pose["rpe_rot"] <= 180.0


# ----------------------------------------------------------------------------- untrusted data roots


def test_an_all_nan_ground_truth_ends_in_one_line(tmp_path, scene, capsys):
    """A Sintel sequence whose every depth value is NaN: nothing to score, said in one line."""
    root = tmp_path / "sintel"
    seq = SINTEL_SEQUENCES[0]
    for i in range(FRAMES):
        _save_rgb(root / "training" / "final" / seq / f"frame_{i + 1:04d}.png", scene["images"][i])
        (root / "training" / "depth" / seq).mkdir(parents=True, exist_ok=True)
        write_sintel_dpt(root / "training" / "depth" / seq / f"frame_{i + 1:04d}.dpt", np.full(HW, np.nan, np.float32))
    assert (
        main(
            [
                "video-depth",
                "--dataset",
                "sintel",
                "--root",
                str(root),
                "--oracle",
                "--size",
                "42",
                "--max-sequences",
                "1",
                "--no-progress",
                "--out",
                str(tmp_path / "out"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("xsv-eval: error:") and "valid_pixels" in err, err


def test_a_depth_png_bomb_ends_in_one_escaped_line(tmp_path, scene, capsys):
    """A ground-truth depth PNG whose header says 9000x9000 (a few hundred bytes on disk) under a
    data root whose name holds a newline and an escape sequence: refused from the header, in
    one line with the name escaped."""
    from test_input_bounds import _png

    root = tmp_path / "bonn\x1b[2J\nforged"
    _write_bonn(root, scene)
    bomb = root / "rgbd_bonn_dataset" / f"rgbd_bonn_{BONN_SEQUENCES[0]}" / "depth_110" / "00001.png"
    bomb.write_bytes(_png("I;16", 9000, 9000))
    assert (
        main(
            [
                "video-depth",
                "--dataset",
                "bonn",
                "--root",
                str(root),
                "--oracle",
                "--size",
                "42",
                "--max-sequences",
                "1",
                "--no-progress",
                "--out",
                str(tmp_path / "out"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("xsv-eval: error:"), err
    assert "9000x9000" in err and "downscale it first" in err and "\x1b" not in err
    assert "bonn\\x1b[2J\\x0aforged" in err
