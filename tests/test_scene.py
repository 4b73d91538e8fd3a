"""xsv_jax.scene: the built-in synthetic scene and its ground truth."""

from __future__ import annotations

import chex
import numpy as np
import pytest

from conftest import rel_err
from xsv_jax import geometry as geo
from xsv_jax.scene import synthetic_scene

S, H, W = 4, 56, 84  # small for speed; the default is 8 x 168 x 224


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene(num_frames=S, image_hw=(H, W), seed=0)


def test_shapes_and_dtypes(scene):
    chex.assert_shape(scene["images"], (S, H, W, 3))
    chex.assert_shape(scene["depth"], (S, H, W))
    chex.assert_shape(scene["extrinsic"], (S, 3, 4))
    chex.assert_shape(scene["intrinsic"], (S, 3, 3))
    chex.assert_shape(scene["points"], (S, H, W, 3))
    chex.assert_type(list(scene.values()), np.float32)
    chex.assert_tree_all_finite(scene)
    assert scene["images"].min() >= 0.0 and scene["images"].max() <= 1.0
    assert scene["images"].std() > 0.05  # textured, not flat


def test_depth_positive_everywhere(scene):
    # the room is closed, so every ray hits geometry
    assert np.all(scene["depth"] > 0)


def test_cameras(scene):
    ext = scene["extrinsic"].astype(np.float64)
    np.testing.assert_array_equal(scene["extrinsic"][0], np.eye(3, 4, dtype=np.float32))
    rot = ext[:, :, :3]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-6)
    k = scene["intrinsic"]
    np.testing.assert_allclose(k[:, 0, 2], W / 2)
    np.testing.assert_allclose(k[:, 1, 2], H / 2)
    # the path moves: consecutive camera centres differ, but smoothly
    centres = -np.einsum("sji,sj->si", rot, ext[:, :, 3])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=-1)
    assert np.all(steps > 0.05) and steps.max() < 2 * steps.min()


def test_unprojected_depth_equals_points(scene):
    pts = geo.unproject_depth_map_to_point_map(scene["depth"], scene["extrinsic"], scene["intrinsic"])
    err = rel_err(pts, scene["points"])
    err_np = rel_err(
        geo.unproject_depth_map_to_point_map_np(scene["depth"][..., None], scene["extrinsic"], scene["intrinsic"]),
        scene["points"],
    )
    print(f"scene unprojection rel err: jnp {err:.2e}, numpy {err_np:.2e}")
    assert err < 1e-6 and err_np < 1e-6


def test_points_project_into_other_views(scene):
    # a point seen by frame 0 projects into frame 1 at a pixel whose depth is consistent
    pts = scene["points"][0].reshape(-1, 3).astype(np.float64)
    ext, k = scene["extrinsic"][1].astype(np.float64), scene["intrinsic"][1].astype(np.float64)
    cam = pts @ ext[:, :3].T + ext[:, 3]
    uv = cam[:, :2] / cam[:, 2:] * np.diag(k)[:2] + k[:2, 2]
    u, v = np.round(uv).astype(int).T
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (cam[:, 2] > 0)
    depth1 = scene["depth"][1][v[inside], u[inside]]
    close = np.abs(depth1 - cam[inside, 2]) < 0.05 * cam[inside, 2]
    assert inside.mean() > 0.5 and close.mean() > 0.8  # allow occlusion/edge pixels


def test_pose_encoding_roundtrip(scene):
    enc = geo.extri_intri_to_pose_encoding(scene["extrinsic"], scene["intrinsic"], (H, W))
    ext, k = geo.pose_encoding_to_extri_intri(enc, (H, W))
    np.testing.assert_allclose(np.asarray(ext), scene["extrinsic"], atol=1e-6)
    np.testing.assert_allclose(np.asarray(k), scene["intrinsic"], rtol=1e-6)


def test_deterministic_per_seed(scene):
    again = synthetic_scene(num_frames=S, image_hw=(H, W), seed=0)
    for key in scene:
        np.testing.assert_array_equal(again[key], scene[key])
    other = synthetic_scene(num_frames=S, image_hw=(H, W), seed=1)
    assert not np.array_equal(other["images"], scene["images"])
    np.testing.assert_array_equal(other["extrinsic"], scene["extrinsic"])  # same camera path


def test_default_size_and_single_frame():
    out = synthetic_scene(num_frames=1, image_hw=(168, 224))
    chex.assert_shape(out["images"], (1, 168, 224, 3))
    np.testing.assert_array_equal(out["extrinsic"][0], np.eye(3, 4, dtype=np.float32))


def test_bad_arguments():
    with pytest.raises(ValueError, match="multiples of 14"):
        synthetic_scene(image_hw=(100, 224))
    with pytest.raises(ValueError, match="num_frames"):
        synthetic_scene(num_frames=0)


def test_endless_stream_matches_the_path_and_turns_back():
    from xsv_jax.scene import camera_path, scene_frames

    span, hw = 5, (28, 42)
    frames = [f for _, (_, f) in zip(range(2 * span), scene_frames(hw, span=span))]
    once = synthetic_scene(num_frames=span, image_hw=hw)
    for i in range(span):  # the first pass is synthetic_scene's path over `span` frames
        np.testing.assert_array_equal(frames[i]["images"], once["images"][i])
        np.testing.assert_array_equal(frames[i]["depth"], once["depth"][i])
    for k in range(1, span):  # then the camera comes back along it
        np.testing.assert_allclose(camera_path(3 * span, span)[span - 1 + k], camera_path(span)[span - 1 - k])
    np.testing.assert_array_equal(frames[span + 1]["images"], once["images"][span - 3])
    index, far = next(scene_frames(hw, span=span, start=1000, stride=7))
    assert index == 1000
    assert np.isfinite(far["depth"]).all() and (far["depth"] > 0).all()
