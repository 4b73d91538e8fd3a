"""xsv_jax.geometry: parity with the reference's utils.npz plus algebraic properties."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import load_npz, rel_err
from xsv_jax import geometry as geo

# float32 parity target (the reference mixes float32 torch with float64 numpy).
F32_TOL = 1e-6


@pytest.fixture(scope="module")
def utils_npz():
    return load_npz("utils.npz")


@pytest.fixture(scope="module")
def stream_depth():
    return load_npz("streamvggt_stream.npz")["depth"]  # [S, H, W, 1]


def _hw(depth):
    return depth.shape[1], depth.shape[2]


def _random_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4)).astype(np.float32)
    return q


# ----------------------------------------------------------------------------- parity


def test_pose_encoding_to_extri_intri_parity(utils_npz, stream_depth):
    ext, intr = geo.pose_encoding_to_extri_intri(utils_npz["pose_enc"], _hw(stream_depth))
    e_ext = rel_err(ext, utils_npz["extrinsic"])
    e_int = rel_err(intr, utils_npz["intrinsic"])
    print(f"extrinsic rel err {e_ext:.2e}, intrinsic rel err {e_int:.2e}")
    assert e_ext <= F32_TOL and e_int <= F32_TOL
    chex.assert_type([ext, intr], jnp.float32)


def test_pose_encoding_batched_leading_dims(utils_npz, stream_depth):
    enc = utils_npz["pose_enc"][None]  # [1, S, 9] as the reference calls it
    ext, intr = jax.jit(geo.pose_encoding_to_extri_intri, static_argnums=1)(enc, _hw(stream_depth))
    chex.assert_shape(ext, enc.shape[:2] + (3, 4))
    chex.assert_shape(intr, enc.shape[:2] + (3, 3))
    assert rel_err(ext[0], utils_npz["extrinsic"]) <= F32_TOL


def test_extri_intri_to_pose_encoding_parity(utils_npz, stream_depth):
    enc = geo.extri_intri_to_pose_encoding(utils_npz["extrinsic"], utils_npz["intrinsic"], _hw(stream_depth))
    err = rel_err(enc, utils_npz["pose_enc_roundtrip"])
    print(f"pose_enc_roundtrip rel err {err:.2e}")
    assert err <= F32_TOL
    # T and FoV come back exactly from the decoded matrices (quaternion is normalised).
    ref = utils_npz["pose_enc"]
    np.testing.assert_allclose(np.asarray(enc)[:, :3], ref[:, :3], rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(enc)[:, 7:], ref[:, 7:], rtol=1e-6)


def test_closed_form_inverse_parity(utils_npz):
    inv = geo.closed_form_inverse_se3(utils_npz["extrinsic"])
    err = rel_err(inv, utils_npz["cam_to_world"])
    print(f"cam_to_world rel err {err:.2e}")
    assert err <= F32_TOL
    # the fixture came from the torch path (bmm); the NumPy path differs by float32 rounding
    err_np = rel_err(geo.closed_form_inverse_se3_np(utils_npz["extrinsic"]), utils_npz["cam_to_world"])
    print(f"cam_to_world (numpy path) rel err {err_np:.2e}")
    assert err_np <= F32_TOL


def test_unproject_parity_float32(utils_npz, stream_depth):
    pts = geo.unproject_depth_map_to_point_map(stream_depth, utils_npz["extrinsic"], utils_npz["intrinsic"])
    chex.assert_shape(pts, stream_depth.shape[:3] + (3,))
    chex.assert_type(pts, jnp.float32)
    err = rel_err(pts, utils_npz["world_points_from_depth"])
    print(f"world_points_from_depth (jnp float32) rel err {err:.2e}")
    assert err <= F32_TOL


def test_unproject_parity_numpy_float64(utils_npz, stream_depth):
    pts = geo.unproject_depth_map_to_point_map_np(stream_depth, utils_npz["extrinsic"], utils_npz["intrinsic"])
    assert pts.dtype == np.float64
    ref = utils_npz["world_points_from_depth"]
    err = rel_err(pts.astype(np.float32), ref)
    print(f"world_points_from_depth (numpy float64 -> float32) rel err {err:.2e}")
    assert err <= 1e-7  # the reference's float64 path, stored as float32: bit-exact here


def test_unproject_accepts_depth_without_channel(utils_npz, stream_depth):
    a = geo.unproject_depth_map_to_point_map(stream_depth[..., 0], utils_npz["extrinsic"], utils_npz["intrinsic"])
    b = jax.jit(geo.unproject_depth_map_to_point_map)(stream_depth, utils_npz["extrinsic"], utils_npz["intrinsic"])
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


def test_unproject_rejects_bad_depth_shape():
    with pytest.raises(ValueError, match="depth"):
        geo.unproject_depth_map_to_point_map(np.ones((2, 4, 5, 3)), np.zeros((2, 3, 4)), np.eye(3)[None].repeat(2, 0))


# ----------------------------------------------------------------------------- properties


def test_quat_to_mat_is_rotation_and_normalises():
    q = _random_quats(64)
    rot = np.asarray(geo.quat_to_mat(q), np.float64)
    eye = np.broadcast_to(np.eye(3), rot.shape)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), eye, atol=2e-6)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=2e-6)
    # scaling q does not change R
    np.testing.assert_allclose(np.asarray(geo.quat_to_mat(3.0 * q)), rot, atol=2e-6)


def test_quat_to_mat_known_rotation():
    half = np.pi / 4  # 90 degrees about z
    q = np.array([0.0, 0.0, np.sin(half), np.cos(half)], np.float32)
    expected = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32)
    np.testing.assert_allclose(np.asarray(geo.quat_to_mat(q)), expected, atol=1e-6)


def test_mat_to_quat_roundtrip_and_sign():
    q = _random_quats(256, seed=1)
    q_unit = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q_std = np.where(q_unit[:, 3:] < 0, -q_unit, q_unit)
    out = np.asarray(jax.jit(geo.mat_to_quat)(geo.quat_to_mat(q)))
    assert np.all(out[:, 3] >= 0)
    np.testing.assert_allclose(out, q_std, atol=3e-6)


def test_mat_to_quat_identity_and_half_turns():
    mats = np.stack([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]).astype(
        np.float32
    )
    out = np.asarray(geo.mat_to_quat(mats))
    np.testing.assert_allclose(
        out, np.array([[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], np.float32), atol=1e-7
    )
    chex.assert_tree_all_finite(jax.grad(lambda m: geo.mat_to_quat(m).sum())(jnp.eye(3)))


def test_closed_form_inverse_composes_to_identity():
    q = _random_quats(5, seed=2)
    t = np.random.default_rng(3).normal(size=(5, 3)).astype(np.float32)
    se3 = np.concatenate([np.asarray(geo.quat_to_mat(q)), t[..., None]], axis=-1)
    inv = np.asarray(geo.closed_form_inverse_se3(se3))
    full = np.concatenate([se3, np.broadcast_to([[[0, 0, 0, 1.0]]], (5, 1, 4))], axis=1)
    np.testing.assert_allclose(inv @ full, np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(geo.closed_form_inverse_se3(full)), inv)
    chex.assert_shape(geo.closed_form_inverse_se3(se3[None]), (1, 5, 4, 4))
    with pytest.raises(ValueError, match="3, 4"):
        geo.closed_form_inverse_se3(np.zeros((5, 3, 3)))


def test_pose_encoding_roundtrip_on_random_cameras():
    rng = np.random.default_rng(4)
    q = _random_quats(7, seed=5)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[:, 3:] < 0, -q, q)
    enc = np.concatenate([rng.normal(size=(7, 3)), q, rng.uniform(0.5, 2.0, size=(7, 2))], axis=-1).astype(np.float32)
    hw = (56, 84)
    ext, intr = geo.pose_encoding_to_extri_intri(enc, hw)
    back = geo.extri_intri_to_pose_encoding(ext, intr, hw)
    np.testing.assert_allclose(np.asarray(back), enc, atol=3e-6)
    np.testing.assert_allclose(np.asarray(intr)[:, :2, 2], [[42.0, 28.0]] * 7)


def test_pose_encoding_rejects_bad_inputs():
    with pytest.raises(ValueError, match="9"):
        geo.pose_encoding_to_extri_intri(np.zeros((3, 8)), (56, 84))
    with pytest.raises(ValueError, match="image_size_hw"):
        geo.pose_encoding_to_extri_intri(np.zeros((3, 9)), (56,))
