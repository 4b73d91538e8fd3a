"""xsv_jax.io: the chunked store, TUM trajectories, the point cloud from the store, COLMAP and GLB."""

import numpy as np
import pytest

from xsv_jax.io import pointcloud
from xsv_jax.io.store import ChunkWriter, iter_chunks, load_store, read_frames, read_manifest
from xsv_jax.io.trajectory import quaternion_to_rotation, read_tum, rotation_to_quaternion, tum_lines
from xsv_jax.scene import camera_path, scene_intrinsic, synthetic_scene


def _rows(n, hw=(4, 5), seed=0):
    rng = np.random.default_rng(seed)
    return [
        {
            "frame_index": np.int64(i),
            "world_points": rng.normal(size=hw + (3,)).astype(np.float32),
            "world_points_conf": rng.uniform(1, 2, size=hw).astype(np.float32),
            "images": rng.integers(0, 256, hw + (3,), dtype=np.uint8),
        }
        for i in range(n)
    ]


def test_store_roundtrip_and_chunks(tmp_path):
    rows = _rows(7)
    writer = ChunkWriter(tmp_path / "s", chunk_frames=3)
    for r in rows:
        writer.append(r)
    assert read_manifest(tmp_path / "s")["frames"] == 6 and not read_manifest(tmp_path / "s")["complete"]
    writer.close(note="x")
    manifest = read_manifest(tmp_path / "s")
    assert manifest["complete"] and manifest["note"] == "x" and [c["frames"] for c in manifest["chunks"]] == [3, 3, 1]
    assert manifest["keys"]["images"] == [[4, 5, 3], "uint8"]
    got = load_store(tmp_path / "s")
    np.testing.assert_array_equal(got["frame_index"], np.arange(7))
    np.testing.assert_array_equal(got["world_points"], np.stack([r["world_points"] for r in rows]))
    picked = read_frames(tmp_path / "s", [5, 1, 6], ("frame_index",))
    assert picked["frame_index"].tolist() == [1, 5, 6]
    assert [len(c["frame_index"]) for c in iter_chunks(tmp_path / "s", ("frame_index",))] == [3, 3, 1]
    # a new writer on the same directory starts a fresh store
    ChunkWriter(tmp_path / "s").close()
    assert read_manifest(tmp_path / "s")["frames"] == 0 and not list((tmp_path / "s").glob("chunk_*"))


def test_store_lists_only_finished_chunks(tmp_path, monkeypatch):
    """A write cut off mid-chunk leaves the store readable, holding the chunks before it."""
    writer = ChunkWriter(tmp_path / "s", chunk_frames=2)
    for r in _rows(4):
        writer.append(r)

    def broken(f, **arrays):
        f.write(b"PK partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", broken)
    writer.append(_rows(1)[0])
    with pytest.raises(KeyboardInterrupt):
        writer.append(_rows(1)[0])
    monkeypatch.undo()
    assert read_manifest(tmp_path / "s")["frames"] == 4
    assert load_store(tmp_path / "s")["frame_index"].tolist() == [0, 1, 2, 3]
    assert not (tmp_path / "s" / "chunk_000002.npz").exists()


def test_tum_roundtrip():
    extr = camera_path(12)
    text = tum_lines(np.arange(12) * 0.5, extr)
    rows = np.loadtxt(text.splitlines())
    rot_c2w = np.swapaxes(extr[:, :, :3], 1, 2)
    centre = -np.einsum("sij,sj->si", rot_c2w, extr[:, :, 3])
    np.testing.assert_allclose(rows[:, 1:4], centre, atol=1e-7)  # tx ty tz: the camera centre
    q = rows[:, [7, 4, 5, 6]]  # (qw, qx, qy, qz) of camera-to-world
    np.testing.assert_allclose(quaternion_to_rotation(q), rot_c2w, atol=1e-7)


def test_tum_file(tmp_path):
    extr = camera_path(5)
    (tmp_path / "t.txt").write_text("# header\n" + tum_lines(np.arange(5), extr))
    stamps, back = read_tum(tmp_path / "t.txt")
    assert stamps.tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(back, extr, atol=1e-7)
    r = quaternion_to_rotation(np.array([np.cos(0.3), 0, np.sin(0.3), 0]))  # 0.6 rad about y
    np.testing.assert_allclose(rotation_to_quaternion(r), [np.cos(0.3), 0, np.sin(0.3), 0], atol=1e-12)


def _store(tmp_path, rows):
    writer = ChunkWriter(tmp_path / "s", chunk_frames=3)
    for r in rows:
        writer.append(r)
    writer.close()
    return tmp_path / "s"


def test_store_point_cloud_matches_in_memory(tmp_path):
    rows = _rows(8)
    rows[2]["world_points"][0, 0, 1] = np.nan
    store = _store(tmp_path, rows)
    stack = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    xyz, rgb, thr = pointcloud.point_cloud(stack["world_points"], stack["world_points_conf"], stack["images"], 40.0)
    sxyz, srgb, sthr = pointcloud.store_point_cloud(store, 40.0)
    assert sthr == thr
    np.testing.assert_array_equal(sxyz, xyz)
    np.testing.assert_array_equal(srgb, rgb)
    # a subsample: exactly max_points of the kept points, each once; the PLY streamed the same
    sub, sub_rgb, _ = pointcloud.store_point_cloud(store, 40.0, max_points=37, seed=3)
    assert len(sub) == 37 and len(np.unique(sub, axis=0)) == 37
    assert all((xyz == p).all(axis=1).any() for p in sub)
    count, _ = pointcloud.write_store_ply(tmp_path / "p.ply", store, 40.0, max_points=37, seed=3)
    vertex = pointcloud.read_ply(tmp_path / "p.ply")
    assert count == 37
    np.testing.assert_array_equal(np.stack([vertex[c] for c in "xyz"], 1), sub)
    np.testing.assert_array_equal(np.stack([vertex[c] for c in ("red", "green", "blue")], 1), sub_rgb)


def test_voxel_grid_averages_points(tmp_path):
    rows = _rows(2, hw=(2, 2))
    pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.3, 0.4], [1.5, 0.1, 0.1], [1.7, 0.1, 0.1]], np.float32)
    for i, r in enumerate(rows):
        r["world_points"] = pts.reshape(2, 2, 3) + (0 if i == 0 else 0.05)
        r["world_points_conf"][:] = 1.0
    xyz, _, _ = pointcloud.store_point_cloud(_store(tmp_path, rows), 0.0, voxel_size=1.0)
    expected = np.array([pts[:2].mean(0) + 0.025, pts[2:].mean(0) + 0.025])
    np.testing.assert_allclose(xyz[np.argsort(xyz[:, 0])], expected, atol=1e-6)


def test_colmap_conventions(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    from xsv_jax.io.export import write_colmap

    hw = (42, 56)
    scene = synthetic_scene(num_frames=3, image_hw=hw)
    pts = scene["points"][:, ::7, ::7].reshape(-1, 3)
    rgb = np.full((len(pts), 3), 200, np.uint8)
    write_colmap(tmp_path, scene["extrinsic"], scene["intrinsic"], hw, ["a.png", "b.png", "c.png"], pts, rgb)
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert len(rec.images) == 3 and len(rec.cameras) == 3 and len(rec.points3D) == len(pts)
    k = scene_intrinsic(hw)
    for i, name in enumerate(["a.png", "b.png", "c.png"]):
        image = next(im for im in rec.images.values() if im.name == name)
        np.testing.assert_allclose(image.cam_from_world().matrix(), scene["extrinsic"][i], atol=1e-6)
        cam = rec.cameras[image.camera_id]
        assert (cam.width, cam.height) == (56, 42)
        # our pixel (u, v) is a pixel centre; COLMAP's is (u + 0.5, v + 0.5)
        xc = np.array([0.3, -0.2, 2.0])
        ours = (k @ xc)[:2] / xc[2]
        np.testing.assert_allclose(np.reshape(cam.img_from_cam(xc[None]), -1)[:2], ours + 0.5, atol=1e-6)
    assert np.allclose(sorted(p.xyz[0] for p in rec.points3D.values()), np.sort(pts[:, 0]), atol=1e-5)


def test_frusta_geometry():
    from xsv_jax.io.export import frustum_segments

    hw = (42, 56)
    extr, k = camera_path(2), np.broadcast_to(scene_intrinsic(hw), (2, 3, 3))
    seg = frustum_segments(extr, k, hw, depth=2.0)
    assert seg.shape == (2, 8, 2, 3)
    corner = seg[0, 0, 1]  # frame 0 is [I | 0]: the top-left corner ray at depth 2
    np.testing.assert_allclose(corner, [2 * (-0.5 - 28) / k[0, 0, 0], 2 * (-0.5 - 21) / k[0, 1, 1], 2.0])
    np.testing.assert_allclose(seg[1, :4, 0], np.repeat(-extr[1, :, :3].T @ extr[1, :, 3][None].T, 4, 1).T)
