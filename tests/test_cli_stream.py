"""xsv-stream, run in-process: outputs, their shapes, the PLY file, and the one-line errors."""

import json
import pathlib

import numpy as np
import pytest
from PIL import Image

import xsv_jax
from conftest import rel_err
from xsv_jax import ModelConfig
from xsv_jax.cli import stream as cli
from xsv_jax.io import open_source
from xsv_jax.io.store import load_store, read_manifest
from xsv_jax.io.trajectory import read_tum
from xsv_jax.kvcache import policies

# All runs use 84 x 84 frames, random weights and the default cache, so the step compiles once per session.
FRAMES, HW, SIZE = 3, (84, 84), "84"


def read_ply(path: pathlib.Path) -> np.ndarray:
    """A small PLY reader: the header, then binary little-endian (or ASCII) vertices."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply"
    fmt = header[1].split()[1]
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    props = [line.split()[1:] for line in header if line.startswith("property")]
    assert [p[1] for p in props] == ["x", "y", "z", "red", "green", "blue"]
    assert [p[0] for p in props] == ["float"] * 3 + ["uchar"] * 3
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    assert fmt == "binary_little_endian"
    vertex = np.frombuffer(data[end:], dtype=dtype)
    assert len(vertex) == count
    return vertex


def check_outputs(out: pathlib.Path, frames: int, hw) -> dict:
    """The store holds every frame with the right shapes; trajectory, PLY and summary agree."""
    h, w = hw
    manifest = read_manifest(out / "frames")
    assert manifest["complete"] and manifest["frames"] == frames
    arrays = load_store(out / "frames")
    expected = {
        "images": (frames, h, w, 3),
        "pose_enc": (frames, 9),
        "extrinsic": (frames, 3, 4),
        "intrinsic": (frames, 3, 3),
        "depth": (frames, h, w, 1),
        "depth_conf": (frames, h, w),
        "world_points": (frames, h, w, 3),
        "world_points_conf": (frames, h, w),
        "cache_len": (frames,),
        "frame_index": (frames,),
        "latency_ms": (frames,),
        "frame_valid": (frames,),
    }
    for key, shape in expected.items():
        assert arrays[key].shape == shape, key
    assert arrays["images"].dtype == np.uint8 and arrays["frame_valid"].all()
    assert np.all(np.diff(arrays["cache_len"]) >= 0) and arrays["cache_len"][0] == 5 + (h // 14) * (w // 14)
    stamps, extr = read_tum(out / "trajectory.txt")
    np.testing.assert_array_equal(stamps, arrays["frame_index"])
    # the world frame is the first camera's: frame 0 is the identity, exactly, in the store and the file
    identity = np.eye(3, 4, dtype=np.float32)
    np.testing.assert_array_equal(arrays["extrinsic"][0], identity)
    first = next(x for x in (out / "trajectory.txt").read_text().splitlines() if not x.startswith("#"))
    assert first.split()[1:] == ["0", "0", "0", "0", "0", "0", "1"], first
    np.testing.assert_allclose(extr, arrays["extrinsic"], atol=1e-4 * (1 + np.abs(arrays["extrinsic"]).max()))
    vertex = read_ply(out / "points.ply")
    assert len(vertex) > 0
    assert all(np.isfinite(vertex[c]).all() for c in "xyz")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == frames and summary["image_hw"] == [h, w] and not summary["interrupted"]
    assert summary["point_cloud"]["points"] == len(vertex)
    assert summary["timings"]["first_frame_s"] > 0
    assert summary["cache_bytes_allocated"]["total"] >= summary["cache_bytes_in_use"]["total"] > 0
    return {"arrays": arrays, "vertex": vertex, "summary": summary}


@pytest.mark.real_release
def test_builtin_scene(tmp_path, capsys, monkeypatch):
    out = tmp_path / "scene"
    released, real = [], cli.release_host_memory
    monkeypatch.setattr(cli, "release_host_memory", lambda *a, **kw: released.append(kw) or real(*a, **kw))
    assert (
        cli.main(["--out", str(out), "--frames", str(FRAMES), "--random-weights", "--size", SIZE, "--no-progress"]) == 0
    )
    assert released == [{"clear_jax_caches": True}]  # once, after the compiling first step
    printed = capsys.readouterr().out
    assert "RANDOM weights" in printed and "includes the jit compile" in printed
    assert "accuracy vs the scene's ground truth over 3 frames" in printed and "-- of RANDOM weights" in printed
    res = check_outputs(out, FRAMES, HW)
    assert res["summary"]["model"]["random"] and not res["summary"]["model"]["builtin"]
    assert res["summary"]["ground_truth"]["frames_compared"] == FRAMES
    # the 50th percentile keeps about half of the points
    assert 0.3 * FRAMES * HW[0] * HW[1] <= len(res["vertex"]) <= 0.7 * FRAMES * HW[0] * HW[1]


def test_image_folder(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(FRAMES):  # 96 x 96 images -> 84 x 84 in crop mode, as the built-in scene's frames
        Image.fromarray(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8)).save(folder / f"{i:03d}.png")
    (folder / "notes.txt").write_text("not an image")
    out = tmp_path / "out"
    assert (
        cli.main(
            [str(folder), "--out", str(out), "--random-weights", "--size", SIZE, "--max-points", "100", "--no-progress"]
        )
        == 0
    )
    res = check_outputs(out, FRAMES, HW)
    assert len(res["vertex"]) == 100
    assert res["arrays"]["frame_index"].tolist() == [0, 1, 2]
    first = np.asarray(Image.open(folder / "000.png").resize((84, 84), Image.BICUBIC))
    np.testing.assert_array_equal(res["arrays"]["images"][0], first)


def _frames_folder(folder: pathlib.Path, count: int) -> pathlib.Path:
    folder.mkdir()
    rng = np.random.default_rng(1)
    for i in range(count):
        Image.fromarray(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8)).save(folder / f"{i:03d}.png")
    return folder


def test_config_and_seed(tmp_path):
    """--config builds a random model of that architecture; --seed draws other weights."""
    arch = tmp_path / "arch.json"
    arch.write_text(ModelConfig.tiny().to_json())
    base = ["--frames", str(FRAMES), "--random-weights", "--size", SIZE, "--no-progress"]
    runs = {}
    for name, extra in (
        ("builtin", []),
        ("config", ["--config", str(arch)]),
        ("seed", ["--config", str(arch), "--seed", "1"]),
    ):
        assert cli.main(base + extra + ["--out", str(tmp_path / name)]) == 0
        runs[name] = check_outputs(tmp_path / name, FRAMES, HW)
    assert runs["config"]["summary"]["model"]["architecture"] == str(arch)
    for key in ("pose_enc", "depth", "world_points"):
        np.testing.assert_array_equal(runs["config"]["arrays"][key], runs["builtin"]["arrays"][key])
        assert np.abs(runs["seed"]["arrays"][key] - runs["config"]["arrays"][key]).max() > 1e-3, key


def test_precision_bfloat16(tmp_path):
    """--precision bfloat16 streams with bf16 dense weights: recorded, and outputs that differ
    from the float32 run by bf16 rounding only (the bound of tests/test_precision.py)."""
    base = ["--frames", str(FRAMES), "--random-weights", "--size", SIZE, "--no-progress"]
    runs = {}
    for name in ("float32", "bfloat16"):
        assert cli.main(base + ["--precision", name, "--out", str(tmp_path / name)]) == 0
        runs[name] = check_outputs(tmp_path / name, FRAMES, HW)
        assert runs[name]["summary"]["model"]["precision"] == name
    for key in ("pose_enc", "depth", "world_points"):
        a, b = runs["float32"]["arrays"][key], runs["bfloat16"]["arrays"][key]
        err = np.abs(a - b).max() / np.abs(a).max()
        assert 1e-6 < err <= 5e-2, (key, err)


@pytest.mark.parametrize(
    "extra,cache",
    [
        (
            ["--cache-policy", "sliding_window", "--quant", "KTVC", "--bits", "2", "--group-size", "32"],
            {"policy": "sliding_window", "pool_size": 16, "quant": "KTVC", "bits": 2, "group_size": 32},
        ),
        (
            ["--cache-policy", "xstream", "--pool-size", "4", "--quant", "none"],
            {"policy": "xstream", "pool_size": 4, "quant": None, "bits": 4, "group_size": 64},
        ),
    ],
)
def test_cache_input_and_point_cloud_options(tmp_path, extra, cache):
    folder = _frames_folder(tmp_path / "frames", 2 * FRAMES - 1)
    out = tmp_path / "out"
    assert (
        cli.main(
            [
                str(folder),
                "--out",
                str(out),
                "--random-weights",
                "--size",
                SIZE,
                "--stride",
                "2",
                "--no-frame-cap",
                "--max-tokens",
                "82",
                "--conf-percentile",
                "90",
                "--max-points",
                "0",
                "--no-progress",
            ]
            + extra
        )
        == 0
    )
    res = check_outputs(out, FRAMES, HW)
    summary = res["summary"]
    assert res["arrays"]["frame_index"].tolist() == [0, 2, 4]
    assert summary["cache"] == dict(cache, max_tokens=82)
    assert res["arrays"]["cache_len"].tolist() == [41, 82, 82]  # 41 tokens a frame, budget 82
    # the 90th percentile with no subsampling keeps a tenth of the points
    assert summary["point_cloud"]["max_points"] == 0
    assert 0.05 * FRAMES * HW[0] * HW[1] <= len(res["vertex"]) <= 0.15 * FRAMES * HW[0] * HW[1]


def _count(src, **kw) -> int:
    return sum(1 for _ in open_source(str(src), 84, **kw).frames)


def test_frame_cap(tmp_path):
    folder = _frames_folder(tmp_path / "frames", 4)
    gif = tmp_path / "clip.gif"
    frames = [Image.open(f) for f in sorted(folder.iterdir())]
    frames[0].save(gif, save_all=True, append_images=frames[1:], duration=40, loop=0)
    for src in (folder, gif):
        with pytest.warns(UserWarning, match="first 2"):
            assert _count(src, frame_cap=2) == 2
        assert _count(src) == 4
        assert _count(src, frame_cap=2, max_frames=3) == 3  # --max-frames overrides the cap
        got = [f.index for f in open_source(str(src), 84, start=1, stride=2).frames]
        assert got == [1, 3]


@pytest.mark.parametrize("mode", ["LA", "I;16"])
def test_single_file_loads_like_a_folder(tmp_path, mode):
    """A still image gives the same pixels on its own and inside a folder."""
    folder = tmp_path / "frames"
    folder.mkdir()
    if mode == "LA":
        data = np.zeros((64, 96, 2), np.uint8)
        data[..., 0], data[:, 48:, 1] = 90, 255  # grey 90, transparent on the left
        img = Image.fromarray(data, "LA")
    else:
        img = Image.fromarray(np.full((64, 96), 90 * 257, np.uint16))
    img.save(folder / "000.png")
    single = next(open_source(str(folder / "000.png"), 84).frames).image
    np.testing.assert_array_equal(single, next(open_source(str(folder), 84).frames).image)
    assert np.abs(single[:, -20:] - 90 / 255).max() < 1e-6


def test_checkpoint_and_ground_truth(tmp_path):
    """A trained-layout checkpoint: finite cameras, so --export colmap writes a model that
    pycolmap reads back and whose cameras pass COLMAP's own checks."""
    from conftest import tiny_path

    weights, config = tiny_path("weights.safetensors"), tiny_path("config.json")
    out = tmp_path / "ckpt"
    assert (
        cli.main(
            [
                "--checkpoint",
                str(weights),
                "--config",
                str(config),
                "--out",
                str(out),
                "--frames",
                str(FRAMES),
                "--size",
                SIZE,
                "--no-progress",
                "--export",
                "colmap",
            ]
        )
        == 0
    )
    res = check_outputs(out, FRAMES, HW)
    summary = res["summary"]
    assert summary["files"]["colmap"] == "colmap/" and "refused" not in summary
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    assert len(rec.images) == FRAMES and len(rec.cameras) == FRAMES and len(rec.points3D) == len(res["vertex"])
    for camera in rec.cameras.values():
        assert camera.verify_params() and camera.width == HW[1] and camera.height == HW[0]
    first = min(rec.images)  # the first camera is the world frame
    np.testing.assert_allclose(rec.images[first].cam_from_world().matrix(), np.eye(3, 4), atol=1e-12)
    assert not summary["model"]["random"]
    gt = summary["ground_truth"]
    for key in ("depth_abs_rel", "depth_delta1", "points_rel_err", "ate", "ate_rel_path", "rpe_trans", "rpe_rot"):
        assert np.isfinite(gt[key]), key
    assert 0.0 <= gt["depth_delta1"] <= 1.0


def _error(capsys, argv) -> str:
    assert cli.main(argv + ["--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("xsv-stream: error:") and "\n" not in err and "Traceback" not in err
    return err


def test_errors(tmp_path, capsys, monkeypatch):
    out = ["--out", str(tmp_path / "o")]
    assert "input not found" in _error(capsys, [str(tmp_path / "missing")] + out)
    (tmp_path / "empty").mkdir()
    assert "no image files" in _error(capsys, [str(tmp_path / "empty")] + out)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "000.png").write_bytes(b"this is not a png")
    assert "no frame could be read" in _error(capsys, [str(bad)] + out + ["--size", SIZE])
    assert "capture device 99" in _error(capsys, ["--camera", "99"] + out)
    (tmp_path / "file").write_text("a file")
    assert "not a directory" in _error(capsys, ["--out", str(tmp_path / "file" / "o")])
    assert "--export" in _error(capsys, ["--export", "ply,obj"] + out)
    junk = tmp_path / "model.pth"
    junk.write_bytes(b"\x00" * 64)
    assert "cannot load checkpoint" in _error(capsys, ["--checkpoint", str(junk)] + out)
    assert "checkpoint not found" in _error(capsys, ["--checkpoint", str(tmp_path / "nope.pth")] + out)
    assert "multiple of 14" in _error(capsys, ["--size", "100"] + out)
    for content in ("[1, 2]", '{"aggregator": "x"}', "{not json"):
        (tmp_path / "arch.json").write_text(content)
        assert "cannot read --config" in _error(capsys, ["--config", str(tmp_path / "arch.json")] + out)
    good = _frames_folder(tmp_path / "good", 1)
    assert "--conf-percentile" in _error(capsys, [str(good), "--conf-percentile", "100", "--size", SIZE] + out)
    assert "--max-points" in _error(capsys, [str(good), "--max-points", "-1", "--size", SIZE] + out)
    assert "--frames-per-step" in _error(capsys, [str(good), "--frames-per-step", "0", "--size", SIZE] + out)
    with monkeypatch.context() as m:
        m.setattr(Image, "MAX_IMAGE_PIXELS", 64 * 96 // 4)
        assert "decompression bomb" in _error(capsys, [str(good), "--size", SIZE] + out)
    assert not (tmp_path / "o").exists()


def test_timing_summary_counts_the_first_call_whole():
    # a call of 4 frames: 40 ms each (the compile), then 3 ms a frame
    t = cli.timing_summary(np.array([40.0] * 4 + [3.0] * 8), frames_per_step=4)
    assert t["first_frame_s"] == pytest.approx(0.16) and t["steady_ms_median"] == pytest.approx(3.0)
    assert t["compile_s_estimate"] == pytest.approx(0.16 - 0.012) and t["frames_per_step"] == 4
    one = cli.timing_summary(np.array([40.0, 3.0, 3.0]))
    assert one["first_frame_s"] == pytest.approx(0.04) and one["compile_s_estimate"] == pytest.approx(0.037)


def test_point_cloud_filter():
    pts = np.arange(30, dtype=np.float32).reshape(1, 2, 5, 3)
    pts[0, 0, 0, 0] = np.nan
    conf = np.arange(10, dtype=np.float32).reshape(1, 2, 5)
    img = np.full((1, 2, 5, 3), 0.5, np.float32)
    xyz, rgb, thr = cli.point_cloud(pts, conf, img, 50.0)
    assert thr == pytest.approx(5.0) and len(xyz) == 5 and (rgb == 128).all()
    assert np.isfinite(xyz).all()
    with pytest.raises(ValueError):
        cli.point_cloud(pts, conf, img, 100.0)


def test_scene_start_stride_and_long_path(tmp_path):
    """--start/--stride/--max-frames pick scene frames; the path goes on past its first pass."""
    from xsv_jax.io.sources import BUILTIN_SCENE_SPAN, builtin_scene

    out = tmp_path / "o"
    start = 2 * BUILTIN_SCENE_SPAN  # beyond the first pass along the path (and back)
    assert (
        cli.main(
            [
                "--out",
                str(out),
                "--start",
                str(start),
                "--stride",
                "3",
                "--max-frames",
                str(FRAMES),
                "--random-weights",
                "--size",
                SIZE,
                "--chunk-frames",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    res = check_outputs(out, FRAMES, HW)
    assert res["arrays"]["frame_index"].tolist() == [start, start + 3, start + 6]
    assert [c["frames"] for c in read_manifest(out / "frames")["chunks"]] == [2, 1]
    truth = builtin_scene().render(start + 3, HW, BUILTIN_SCENE_SPAN)["images"]
    np.testing.assert_array_equal(res["arrays"]["images"][1], np.round(truth * 255).astype(np.uint8))


@pytest.mark.parametrize("per_step, compiler, done", [("1", "compile_step", 5), ("4", "compile_chunk", 8)])
def test_ctrl_c_leaves_a_readable_store(tmp_path, capsys, monkeypatch, per_step, compiler, done):
    import xsv_jax

    real, calls = getattr(xsv_jax, compiler), []

    def compile_interrupted(*args, **kwargs):
        step = real(*args, **kwargs)

        def interrupted(*step_args, **step_kwargs):
            calls.append(1)
            if len(calls) == done // int(per_step) + 1:
                raise KeyboardInterrupt
            return step(*step_args, **step_kwargs)

        return interrupted

    monkeypatch.setattr(xsv_jax, compiler, compile_interrupted)
    out = tmp_path / "o"
    assert (
        cli.main(
            [
                "--out",
                str(out),
                "--max-frames",
                "20",
                "--random-weights",
                "--size",
                SIZE,
                "--chunk-frames",
                "2",
                "--frames-per-step",
                per_step,
                "--no-progress",
            ]
        )
        == 130
    )
    assert f"interrupted after {done} frames" in capsys.readouterr().err
    manifest = read_manifest(out / "frames")
    assert manifest["interrupted"] and manifest["frames"] == done
    arrays = load_store(out / "frames")
    assert arrays["frame_index"].tolist() == list(range(done)) and np.isfinite(arrays["world_points"]).all()
    assert len(read_tum(out / "trajectory.txt")[0]) == done and len(read_ply(out / "points.ply")) > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["frames"] == done


def test_frames_per_step_takes_frames_as_one_at_a_time(tmp_path):
    """The default (4 frames a call, the last call padded) against one frame a call, with the
    xstream cache stored as float: under INT4 the two programs' last-bit differences (the same
    sums in other batch shapes) can move a key across a rounding boundary, and the changed
    codes then change the outputs by the quantizer's noise (docs/benchmark.md, "Rounding")."""
    runs = {}
    for per_step in ("1", "4"):
        out = tmp_path / per_step
        assert (
            cli.main(
                [
                    "--out",
                    str(out),
                    "--frames",
                    "6",
                    "--random-weights",
                    "--size",
                    SIZE,
                    "--frames-per-step",
                    per_step,
                    "--quant",
                    "none",
                    "--no-progress",
                ]
            )
            == 0
        )
        runs[per_step] = check_outputs(out, 6, HW)
    by_frame, chunked = runs["1"]["arrays"], runs["4"]["arrays"]
    np.testing.assert_array_equal(chunked["frame_index"], by_frame["frame_index"])
    np.testing.assert_array_equal(chunked["cache_len"], by_frame["cache_len"])
    for key in ("pose_enc", "depth", "world_points", "world_points_conf"):
        # fp32, the same computation in other batch shapes: frame t attended frames 0..t-1 either way
        assert rel_err(chunked[key], by_frame[key]) <= 1e-5, key
    timings = runs["4"]["summary"]["timings"]
    assert timings["frames_per_step"] == 4 and runs["1"]["summary"]["timings"]["frames_per_step"] == 1
    # a call's time is shared by its frames: the first call's 4 frames, then the 2 of the last
    latency = chunked["latency_ms"]
    assert len(set(latency[:4].tolist())) == 1 and latency[4] == latency[5] != latency[3]


def test_unbounded_capacity_holds_the_last_calls_padding_frames(tmp_path):
    """6 frames, 4 a call: the cache has room for 8, so the last call's padding frames are
    written past the 6 frames' keys, which equal those of one frame a call. (In a 6-frame
    buffer they would be written over the 6th frame's slots; being copies of that frame, they
    would store the same values there, so only the capacity tells the two apart.)"""
    import jax

    import xsv_jax
    from xsv_jax.cli import cache_config

    config = xsv_jax.ModelConfig.tiny().replace(track_head=None)
    params = xsv_jax.random_params(config, 0)
    cache = cache_config("unbounded")
    states = {}
    for per_step in (1, 4):
        source = open_source(None, 42, max_frames=6)  # 42 x 42 frames of the built-in scene
        res = cli.stream_to_store(
            params, config, cache, source, tmp_path / str(per_step), frames_per_step=per_step, progress=False
        )
        assert res["frames"] == 6
        states[per_step] = res["state"]
    n = config.tokens_per_frame((42, 42))
    for got, want in zip(states[4].global_kv, states[1].global_kv):
        assert got.store == 8 * n and want.store == 6 * n and int(got.length) == int(want.length) == 6 * n
        for a, b in zip(jax.tree.leaves((got.k, got.v)), jax.tree.leaves((want.k, want.v))):
            assert rel_err(np.asarray(a)[:, :, : 6 * n], np.asarray(b)) <= 1e-5


def test_corrupt_video_stops_cleanly(tmp_path, capsys):
    """A video with a corrupt frame in the middle: the run ends there, with the frames before it written."""
    folder = _frames_folder(tmp_path / "frames", 6)
    gif = tmp_path / "clip.gif"
    frames = [Image.open(f) for f in sorted(folder.iterdir())]
    frames[0].save(gif, save_all=True, append_images=frames[1:], duration=40, loop=0)
    data = bytearray(gif.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 200] = b"\xff" * 200
    gif.write_bytes(bytes(data))
    out = tmp_path / "o"
    assert cli.main([str(gif), "--out", str(out), "--random-weights", "--size", SIZE, "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "warning: clip.gif: stopping: clip.gif: cannot decode frame" in err and err.count("\n") == 1
    bad = int(err.split("cannot decode frame ")[1].split(":")[0])
    assert 1 <= bad < 6
    res = check_outputs(out, bad, HW)
    assert res["arrays"]["frame_index"].tolist() == list(range(bad))
    assert f"frame {bad}" in res["summary"]["input"]["stopped"]


def test_unreadable_folder_image_is_skipped(tmp_path, capsys):
    folder = _frames_folder(tmp_path / "frames", FRAMES + 1)
    (folder / "001.png").write_bytes(b"this is not a png")
    out = tmp_path / "o"
    assert cli.main([str(folder), "--out", str(out), "--random-weights", "--size", SIZE, "--no-progress"]) == 0
    assert "warning: skipping 001.png" in capsys.readouterr().err
    res = check_outputs(out, FRAMES, HW)
    assert res["arrays"]["frame_index"].tolist() == [0, 2, 3]
    assert res["summary"]["input"]["skipped"] == ["001.png"]


def test_exports(tmp_path, capsys):
    """--export glb,colmap from the random model: points.ply and scene.glb are written (ply is
    always), and COLMAP is refused in one line (exit code 2): the random cameras' focal lengths
    are infinite, which no COLMAP model may hold."""
    trimesh = pytest.importorskip("trimesh")
    folder = _frames_folder(tmp_path / "frames", FRAMES)
    out = tmp_path / "o"
    assert (
        cli.main(
            [
                str(folder),
                "--out",
                str(out),
                "--random-weights",
                "--size",
                SIZE,
                "--export",
                "glb,colmap",
                "--max-points",
                "500",
                "--no-progress",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.startswith("xsv-stream: error: --export colmap: the model's intrinsics are not finite")
    assert "\n" not in err and not (out / "colmap").exists()
    res = check_outputs(out, FRAMES, HW)
    assert res["summary"]["files"]["point_cloud"] == "points.ply" and "colmap" in res["summary"]["refused"]
    scene = trimesh.load(out / "scene.glb")
    clouds = [g for g in scene.geometry.values() if isinstance(g, trimesh.PointCloud)]
    assert len(clouds) == 1 and len(clouds[0].vertices) == len(res["vertex"]) == 500
    np.testing.assert_allclose(np.sort(clouds[0].vertices[:, 0]), np.sort(res["vertex"]["x"]), rtol=1e-6)
    paths = [g for g in scene.geometry.values() if isinstance(g, trimesh.path.Path3D)]
    assert len(paths) == 1
    from xsv_jax.io.trajectory import camera_to_world

    centres = camera_to_world(res["arrays"]["extrinsic"])[1]  # each frustum's apex is its camera centre
    gap = np.linalg.norm(paths[0].vertices[None] - centres[:, None], axis=-1).min(axis=1)
    assert gap.max() < 1e-4 * (1 + np.abs(centres).max())


def test_colmap_model_of_finite_cameras(tmp_path):
    """write_colmap's text model, read back by pycolmap: names, cameras (principal point +0.5),
    poses and points."""
    pycolmap = pytest.importorskip("pycolmap")
    from xsv_jax.io.export import write_colmap
    from xsv_jax.io.trajectory import quaternion_to_rotation

    rot = quaternion_to_rotation(np.array([[1.0, 0, 0, 0], [0.9, 0.1, -0.3, 0.2]]))
    extr = np.concatenate([rot, np.array([[0.0, 0, 0], [0.5, -1.0, 2.0]])[:, :, None]], -1).astype(np.float32)
    intr = np.array([[[60.0, 0, 41.5], [0, 62.0, 27.5], [0, 0, 1]]] * 2, np.float32)
    xyz = np.arange(12, dtype=np.float32).reshape(4, 3)
    write_colmap(tmp_path / "colmap", extr, intr, HW, ["a.png", "b.png"], xyz, np.full((4, 3), 7, np.uint8))
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    assert sorted(im.name for im in rec.images.values()) == ["a.png", "b.png"]
    for im in rec.images.values():
        i = ["a.png", "b.png"].index(im.name)
        np.testing.assert_allclose(im.cam_from_world().matrix(), extr[i], atol=1e-6)
        cam = rec.cameras[im.camera_id]
        assert cam.verify_params() and cam.model.name == "PINHOLE"
        np.testing.assert_allclose(cam.params, [60.0, 62.0, 42.0, 28.0])
    np.testing.assert_allclose(sorted(p.xyz[0] for p in rec.points3D.values()), xyz[:, 0], atol=1e-6)


def test_one_line_errors_for_inputs_and_arguments(tmp_path, capfd):
    """A file that is not an image or a video, a bad flag value (named), an unknown or
    mistyped argument: one line each, exit code 2, no usage; --help prints the usage (exit 0)."""
    out = ["--out", str(tmp_path / "o")]
    (tmp_path / "notes.txt").write_text("not a video")
    assert "notes.txt is not an image or a video" in _error(capfd, [str(tmp_path / "notes.txt")] + out)
    assert "--max-frames must be >= 1, got -3" in _error(capfd, ["--max-frames", "-3"] + out)
    assert "--stride must be >= 1, got 0" in _error(capfd, ["--stride", "0"] + out)
    assert "unrecognized arguments: --bogus" in _error(capfd, ["--bogus"] + out)
    assert "invalid int value: 'x'" in _error(capfd, ["--max-frames", "x"] + out)
    assert "invalid choice: 'nope'" in _error(capfd, ["--cache-policy", "nope"] + out)
    assert "has no option 'anchor_every'" in _error(
        capfd, ["--cache-policy", "ovggt", "--policy-option", "anchor_every=5"] + out
    )
    assert "unknown OVGGT scorer" in _error(capfd, ["--cache-policy", "ovggt", "--policy-option", "scorer=x"] + out)
    assert "--policy-option expects NAME=VALUE" in _error(capfd, ["--policy-option", "anchors"] + out)
    assert "budget_cap applies to policy='infinite' only" in _error(capfd, ["--budget-cap", "2"] + out)
    assert cli.main(["--help"]) == 0 and "usage: xsv-stream" in capfd.readouterr().out
    assert not (tmp_path / "o").exists()
    # a capture device that does not exist: one line, and no warning of OpenCV's before it (on fd 2)
    capfd.readouterr()
    assert cli.main(["--camera", "5"] + out + ["--no-progress"]) == 2
    err = capfd.readouterr().err.strip()
    assert err.startswith("xsv-stream: error:") and "capture device 5" in err and "\n" not in err, err


def test_policy_options_and_budget_cap_reach_the_cache_config():
    args = cli.build_parser().parse_args(
        [
            "--cache-policy",
            "ovggt",
            "--max-tokens",
            "99",
            "--budget-cap",
            "1.5",
            "--policy-option",
            "anchors=coverage",
            "--policy-option",
            "anchor_interval=7",
            "--policy-option",
            "coverage_threshold=0.3",
        ]
    )
    cache = cli.cache_from_args(args)
    assert cache.budget_cap == 1.5
    assert cache.selector == policies.OVGGT(
        max_tokens=99, budget_cap=1.5, anchors="coverage", anchor_interval=7, coverage_threshold=0.3
    )
    assert cli.cache_from_args(cli.build_parser().parse_args([])) == xsv_jax.CacheConfig(scale_dtype="float32")


def test_policy_option_values_are_literals_or_text():
    from xsv_jax.cli import parse_policy_options

    assert parse_policy_options(["a=1", "b=0.5", "c=None", "d=coverage", "e = True "]) == (
        ("a", 1),
        ("b", 0.5),
        ("c", None),
        ("d", "coverage"),
        ("e", True),
    )
    assert parse_policy_options([]) == ()
    with pytest.raises(ValueError, match="given twice"):
        parse_policy_options(["a=1", "a=2"])
    with pytest.raises(ValueError, match="expects NAME=VALUE"):
        parse_policy_options(["=1"])


def test_mismatched_checkpoint_hints_at_config(tmp_path, capsys):
    """The tiny checkpoint loaded as the released architecture: the one-line error says to pass --config."""
    from conftest import tiny_path

    err = _error(capsys, ["--checkpoint", str(tiny_path("weights.safetensors")), "--out", str(tmp_path / "o")])
    assert "does not match the model" in err and "pass --config ARCH.json" in err
