"""xsv-stream's exports beyond the point cloud: depth / confidence PNG16, background masks,
the per-frame confidence filter, the cloud from depth + camera, and a compressed store that
keeps only the arrays asked for."""

import json
import zipfile

import numpy as np
import pytest
from PIL import Image

from xsv_jax.cli import stream as cli
from xsv_jax.io.pointcloud import read_ply
from xsv_jax.io.select import PointSelection, background_mask, sky_mask
from xsv_jax.io.store import load_store, read_manifest

FRAMES, SIZE, HW = 3, "84", (84, 84)  # test_cli_stream.py's frame size: the same compiled program


def _frames(folder):
    """96 x 96 images (84 x 84 after preprocessing) with a black band on the left and a white
    band on the right, noise in between."""
    folder.mkdir()
    rng = np.random.default_rng(3)
    for i in range(FRAMES):
        img = rng.integers(30, 220, (96, 96, 3), dtype=np.uint8)
        img[:, :30] = 0
        img[:, -30:] = 255
        Image.fromarray(img).save(folder / f"{i:03d}.png")
    return folder


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One run: depth PNGs, black and white masks, the per-frame filter, the cloud from depth,
    a compressed store without the point map."""
    root = tmp_path_factory.mktemp("exports")
    folder = _frames(root / "frames")
    out = root / "out"
    argv = [
        str(folder),
        "--out",
        str(out),
        "--random-weights",
        "--size",
        SIZE,
        "--export",
        "depth",
        "--mask",
        "black,white",
        "--conf-per-frame",
        "--conf-percentile",
        "50",
        "--points-from",
        "depth",
        "--max-points",
        "0",
        "--keep",
        "images,depth,depth_conf,pose_enc",
        "--compress",
        "--no-progress",
        "-q",
    ]
    assert cli.main(argv) == 0
    return {"out": out, "store": load_store(out / "frames"), "summary": json.loads((out / "summary.json").read_text())}


def test_depth_png16_decodes_to_the_stored_depth(run):
    out, store = run["out"], run["store"]
    sidecar = json.loads((out / "depth" / "depth.json").read_text())
    assert [f["file"] for f in sidecar["frames"]] == [f"frame_{i:06d}.png" for i in range(FRAMES)]
    assert sidecar["masks"] == ["black", "white"] and sidecar["frame_conf_percentile"] == 50.0
    background = background_mask(store["images"], ("black", "white"))
    assert background[:, :, :10].all() and background[:, :, -10:].all() and not background[:, :, 40].any()
    top = {"depth": 0, "depth_conf": 0}
    for i, name in enumerate(f["file"] for f in sidecar["frames"]):
        for folder, key, scale in (("depth", "depth", "depth_scale"), ("depth_conf", "depth_conf", "conf_scale")):
            png = Image.open(out / folder / name)
            assert png.mode.startswith("I;16") or png.mode == "I"
            value = np.asarray(png).astype(np.float64)
            assert value.shape == HW and value.max() <= 65535
            truth = store[key][i].reshape(HW).astype(np.float64)
            kept = value > 0
            assert not kept[background[i]].any()  # masked pixels carry no depth
            assert 0.3 < kept[~background[i]].mean() <= 0.6  # the per-frame median filter keeps about half
            np.testing.assert_allclose(value[kept] * sidecar[scale], truth[kept], atol=0.51 * sidecar[scale])
            top[folder] = max(top[folder], int(value.max()))
    assert top == {"depth": 65535, "depth_conf": 65535}  # one scale per run: its largest value is 65535


def test_cloud_from_depth_with_masks_and_per_frame_filter(run):
    out, store = run["out"], run["store"]
    vertex = read_ply(out / "points.ply")
    cloud = run["summary"]["point_cloud"]
    assert cloud["points_from"] == "depth" and cloud["masks"] == ["black", "white"] and cloud["conf_per_frame"]
    assert len(vertex) == cloud["points"] > 0
    rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1).astype(int)
    assert (rgb.sum(-1) >= 16).all() and not (rgb > 240).all(-1).any()  # no background point
    # the points are the depth unprojected with the stored (first-camera-frame) cameras
    sel = PointSelection("depth", ("black", "white"), 50.0)
    view = sel({k: store[k] for k in sel.keys})
    keep = np.isfinite(view["world_points_conf"])
    np.testing.assert_array_equal(keep.sum(), len(vertex))
    expected = np.sort(view["world_points"][keep][:, 2])
    np.testing.assert_allclose(np.sort(vertex["z"]), expected, rtol=1e-6)
    # frame 0's camera is the identity: its points' z is its depth
    np.testing.assert_allclose(view["world_points"][0][..., 2], store["depth"][0][..., 0], rtol=1e-5)
    per_frame = keep.reshape(FRAMES, -1).sum(1)
    unmasked = (~background_mask(store["images"], ("black", "white"))).reshape(FRAMES, -1).sum(1)
    assert np.all(per_frame >= 0.45 * unmasked) and np.all(per_frame <= 0.55 * unmasked)


def test_store_keeps_only_the_chosen_arrays_compressed(run):
    out, store = run["out"], run["store"]
    manifest = read_manifest(out / "frames")
    kept = {"frame_index", "frame_valid", "extrinsic", "intrinsic", "images", "depth", "depth_conf", "pose_enc"}
    assert set(manifest["keys"]) == set(store) == kept
    for chunk in manifest["chunks"]:
        with zipfile.ZipFile(out / "frames" / chunk["file"]) as z:
            assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
    np.testing.assert_array_equal(store["extrinsic"][0], np.eye(3, 4, dtype=np.float32))


def test_keep_must_hold_what_the_exports_need(tmp_path, capsys):
    for argv, text in (
        (["--keep", "images"], "--keep leaves out world_points, world_points_conf, which the point cloud"),
        (
            ["--keep", "world_points,world_points_conf,images", "--export", "depth"],
            "--keep leaves out depth, depth_conf, which --export depth",
        ),
        (["--keep", "nope"], "--keep: unknown nope"),
        (["--mask", "grass"], "--mask: unknown grass"),
    ):
        assert cli.main(argv + ["--out", str(tmp_path / "o"), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("xsv-stream: error: ") and text in err and "\n" not in err, err
    assert not (tmp_path / "o").exists()


def test_sky_mask_keeps_blue_regions_that_touch_the_top():
    img = np.zeros((1, 40, 30, 3), np.uint8)
    img[0, :15] = (110, 160, 230)  # blue sky at the top
    img[0, 15:] = (60, 120, 40)  # grass
    img[0, 30:35, 5:10] = (110, 160, 230)  # a blue object below, not touching the top
    mask = sky_mask(img)[0]
    assert mask[:15].all() and not mask[15:].any()
    grey = np.full((1, 10, 10, 3), 235, np.uint8)  # an overcast sky fills the frame
    assert sky_mask(grey).all()


def test_per_frame_filter_takes_each_frames_own_percentile():
    conf = np.stack(
        [np.arange(100, dtype=np.float32).reshape(10, 10), 1000 + np.arange(100, dtype=np.float32).reshape(10, 10)]
    )
    images = np.full((2, 10, 10, 3), 128, np.uint8)
    keep = PointSelection(frame_percentile=90.0).keep(conf, images)
    assert keep.reshape(2, -1).sum(1).tolist() == [10, 10]  # the top tenth of each frame
    with pytest.raises(ValueError, match="--points-from"):
        PointSelection(points_from="mesh")
