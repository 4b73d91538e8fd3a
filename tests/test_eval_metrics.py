"""Evaluation metrics on hand-computed cases, and their invariances."""

import numpy as np
import pytest

from xsv_jax.evaluation import (
    depth_metrics,
    estimate_normals,
    icp_point_to_point,
    pose_metrics,
    recon_metrics,
    umeyama,
    weighted_mean_metrics,
)
from xsv_jax.evaluation.metrics_depth import torch_median
from xsv_jax.evaluation.metrics_pose import apply_sim3
from xsv_jax.evaluation.resize import resize_cubic


def _rot(axis, angle):
    """Rotation about a unit ``axis`` by ``angle`` radians (Rodrigues)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _gt_depth(seed=0, shape=(2, 6, 7)):
    return np.random.default_rng(seed).uniform(1.0, 20.0, size=shape)


# ----------------------------------------------------------------------------- depth


def test_torch_median_is_the_lower_middle():
    assert torch_median(np.array([4.0, 1.0, 3.0, 2.0])) == 2.0
    assert torch_median(np.array([5.0, 1.0, 3.0])) == 3.0


def test_median_alignment_takes_the_lower_middle_of_an_even_count():
    """Hand case that separates the two medians: of an even count the reference (torch.median)
    takes the lower middle value, not the mean of the two middle ones (``np.median``)."""
    from xsv_jax.evaluation.metrics_depth import align_depth

    gt = np.array([1.0, 2.0, 4.0, 8.0])  # lower middle 2; np.median would say 3
    pred = np.array([1.0, 1.0, 3.0, 5.0])  # lower middle 1; np.median would say 2
    np.testing.assert_array_equal(align_depth(pred, gt, "median"), pred * 2.0)
    # through depth_metrics: every pixel valid, so abs_rel is the mean of |2 p - g| / g
    res = depth_metrics(pred.reshape(1, 2, 2), gt.reshape(1, 2, 2), align="median")
    assert res["abs_rel"] == pytest.approx(np.mean(np.abs(2 * pred - gt) / gt), rel=1e-12)


@pytest.mark.parametrize("align", ["median", "scale", "lstsq"])
def test_known_scale_is_removed(align):
    gt = _gt_depth()
    res = depth_metrics(2.5 * gt, gt, align=align)
    assert res["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert res["rmse"] == pytest.approx(0.0, abs=1e-10)
    assert res["delta_1.25"] == 1.0
    assert res["valid_pixels"] == gt.size


def test_lstsq_removes_a_known_scale_and_shift():
    gt = _gt_depth()
    res = depth_metrics(0.5 * gt + 3.0, gt, align="lstsq")
    assert res["abs_rel"] == pytest.approx(0.0, abs=1e-12)


def test_metric_values_by_hand():
    gt = _gt_depth()
    res = depth_metrics(2.0 * gt, gt, align="metric")
    assert res["abs_rel"] == pytest.approx(1.0)
    assert res["sq_rel"] == pytest.approx(np.mean(gt))
    assert res["rmse"] == pytest.approx(np.sqrt(np.mean(gt**2)))
    assert res["log_rmse"] == pytest.approx(np.log(2.0))
    # ratio 2 is above every threshold (1.25^3 = 1.953125)
    assert res["delta_1.25"] == res["delta_1.25^2"] == res["delta_1.25^3"] == 0.0


def test_half_off_by_ten_percent():
    gt = np.full((1, 2, 4), 10.0)
    pred = gt * np.array([1.1, 0.9, 1.1, 0.9])
    res = depth_metrics(pred, gt, align="metric")
    assert res["abs_rel"] == pytest.approx(0.1)
    assert res["rmse"] == pytest.approx(1.0)
    assert res["delta_1.25"] == 1.0


def test_valid_pixels_follow_gt_and_max_depth():
    gt = np.array([[[0.0, -1.0, 5.0, 80.0, 30.0]]])
    pred = np.ones_like(gt)
    assert depth_metrics(pred, gt, align="metric", max_depth=70)["valid_pixels"] == 2
    assert depth_metrics(pred, gt, align="metric")["valid_pixels"] == 3
    assert depth_metrics(pred, gt, align="metric", mask=gt == 5.0)["valid_pixels"] == 1


def test_no_valid_pixel_gives_zeros():
    res = depth_metrics(np.ones((1, 2, 2)), np.zeros((1, 2, 2)), align="median")
    assert res["valid_pixels"] == 0 and res["abs_rel"] == 0.0


def test_post_clip_applies_after_alignment():
    gt = np.array([[[10.0, 10.0, 100.0]]])
    res = depth_metrics(gt.copy(), gt, align="metric", post_clip_max=50.0)
    assert res["abs_rel"] == pytest.approx((50.0 / 100.0) / 3)


def test_scale_shift_fits_better_than_its_start():
    gt = _gt_depth()
    pred = 0.4 * gt + 0.3
    start = depth_metrics(pred, gt, align="median")["abs_rel"]
    fitted = depth_metrics(pred, gt, align="scale_shift")["abs_rel"]
    assert fitted < start


# not "scale_shift": its Adam steps have a fixed size in s, so scaling p changes where it ends
@pytest.mark.parametrize("align", ["median", "scale", "lstsq"])
def test_scaling_the_prediction_leaves_aligned_errors(align):
    rng = np.random.default_rng(3)
    gt = _gt_depth(1)
    pred = gt * rng.uniform(0.7, 1.3, size=gt.shape)
    base = depth_metrics(pred, gt, align=align)
    scaled = depth_metrics(7.0 * pred, gt, align=align)
    for key in ("abs_rel", "rmse", "delta_1.25"):
        assert scaled[key] == pytest.approx(base[key], rel=1e-6, abs=1e-9)


def test_unknown_alignment_is_refused():
    with pytest.raises(ValueError, match="align"):
        depth_metrics(np.ones((2, 2)), np.ones((2, 2)), align="affine")


def test_weighted_mean_uses_valid_pixels():
    mean = weighted_mean_metrics([{"abs_rel": 1.0, "valid_pixels": 1}, {"abs_rel": 4.0, "valid_pixels": 3}])
    assert mean == {"abs_rel": pytest.approx(13.0 / 4)}


# ----------------------------------------------------------------------------- pose


def _trajectory(num=8):
    """Ground-truth camera-to-world poses [num, 4, 4] on a curved path."""
    poses = np.tile(np.eye(4), (num, 1, 1))
    for i in range(num):
        poses[i, :3, :3] = _rot([0.1, 1.0, 0.2], 0.08 * i)
        poses[i, :3, 3] = [0.4 * i, 0.1 * i**2, np.cos(i / 2)]
    return poses


def test_umeyama_recovers_a_known_similarity():
    src = np.random.default_rng(0).normal(size=(10, 3))
    rot = _rot([1, 2, 3], 0.7)
    s, r, t = umeyama(src, 2.5 * src @ rot.T + [1.0, -2.0, 0.5])
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-12)


def test_sim3_of_the_ground_truth_is_perfect():
    gt = _trajectory()
    pred = apply_sim3(gt, 0.3, _rot([0, 1, 1], 1.2), np.array([5.0, 0.0, -1.0]))
    res = pose_metrics(pred, gt)
    assert res["ate"] == pytest.approx(0.0, abs=1e-12)
    assert res["rpe_trans"] == pytest.approx(0.0, abs=1e-12)
    assert res["rpe_rot"] == pytest.approx(0.0, abs=1e-5)


def test_ate_of_a_known_offset():
    # centres of a square, the prediction lifted +-eps out of its plane: the optimal similarity
    # is a pure scale 1 / (1 + eps^2), leaving ATE = eps / sqrt(1 + eps^2)
    eps = 0.1
    gt = np.tile(np.eye(4), (4, 1, 1))
    gt[:, :3, 3] = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]
    pred = gt.copy()
    pred[:, 2, 3] = [eps, eps, -eps, -eps]
    res = pose_metrics(pred, gt)
    assert res["ate"] == pytest.approx(eps / np.sqrt(1 + eps**2), rel=1e-10)
    assert res["rpe_rot"] == pytest.approx(0.0, abs=1e-6)


def test_rpe_of_a_known_rotation_drift():
    # every predicted camera yaws a further theta about z: each relative rotation is off by theta
    theta = np.deg2rad(2.0)
    gt = np.tile(np.eye(4), (6, 1, 1))
    gt[:, :3, 3] = [[i, 0.3 * i**2, 0.1 * i**3] for i in range(6)]
    pred = gt.copy()
    for i in range(6):
        pred[i, :3, :3] = _rot([0, 0, 1], i * theta)
    res = pose_metrics(pred, gt)
    assert res["ate"] == pytest.approx(0.0, abs=1e-12)
    assert res["rpe_rot"] == pytest.approx(2.0, rel=1e-6)
    step = np.diff(gt[:, :3, 3], axis=0)
    trans_err = [np.linalg.norm(_rot([0, 0, 1], -i * theta) @ d - d) for i, d in enumerate(step)]
    assert res["rpe_trans"] == pytest.approx(np.sqrt(np.mean(np.square(trans_err))), rel=1e-9)


def test_sim3_of_the_prediction_leaves_the_metrics():
    rng = np.random.default_rng(1)
    gt = _trajectory()
    pred = gt.copy()
    pred[:, :3, 3] += rng.normal(0, 0.05, size=(len(gt), 3))
    for i in range(len(gt)):
        pred[i, :3, :3] = pred[i, :3, :3] @ _rot(rng.normal(size=3), 0.02)
    base = pose_metrics(pred, gt)
    moved = pose_metrics(apply_sim3(pred, 4.0, _rot([1, 0, 1], 2.0), np.array([0.0, 3.0, 1.0])), gt)
    for key in base:
        assert moved[key] == pytest.approx(base[key], rel=1e-9)
    assert base["ate"] > 0.01


# ----------------------------------------------------------------------------- reconstruction


def _grid(n=10, spacing=0.1):
    """Points [n * n, 3] of a square grid in the z = 0 plane."""
    u, v = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    return np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], axis=1)


def test_identical_clouds_are_perfect():
    pts = _grid()
    pts[:, 2] = 0.3 * pts[:, 0] ** 2
    res = recon_metrics(pts, pts)
    assert res["acc"] == res["comp"] == 0.0
    assert res["nc"] == pytest.approx(1.0)


def test_known_offset_distances():
    gt = _grid()
    res = recon_metrics(gt + [0, 0, 0.01], gt)
    for key in ("acc", "acc_med", "comp", "comp_med"):
        assert res[key] == pytest.approx(0.01)
    assert res["nc1"] == pytest.approx(1.0) and res["nc2"] == pytest.approx(1.0)


def test_completion_of_a_partial_reconstruction():
    gt = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], axis=1)
    normals = np.tile([0.0, 0.0, 1.0], (10, 1))
    res = recon_metrics(gt[:5], gt, normals[:5], normals)
    assert res["acc"] == 0.0
    assert res["comp"] == pytest.approx((1 + 2 + 3 + 4 + 5) / 10)
    assert res["comp_med"] == pytest.approx(0.5)


def test_normal_consistency_of_a_known_angle():
    gt = _grid()
    n_gt = np.tile([0.0, 0.0, 1.0], (len(gt), 1))
    n_pred = np.tile([0.0, np.sin(np.pi / 3), -np.cos(np.pi / 3)], (len(gt), 1))  # 120 degrees: |cos| = 0.5
    res = recon_metrics(gt, gt, n_pred, n_gt)
    assert res["nc"] == pytest.approx(0.5) and res["nc_med"] == pytest.approx(0.5)


def test_estimated_normals_of_a_tilted_plane():
    pts = _grid() @ _rot([1, 0, 0], 0.5).T
    normals = estimate_normals(pts)
    expected = _rot([1, 0, 0], 0.5) @ [0, 0, 1]
    np.testing.assert_allclose(np.abs(normals @ expected), 1.0, atol=1e-9)


def test_icp_undoes_a_small_rigid_motion():
    rng = np.random.default_rng(2)
    target = rng.uniform(-1, 1, size=(300, 3)) * [1.0, 0.6, 0.3]
    rot = _rot([0.3, 1.0, 0.2], np.deg2rad(2.0))
    source = target @ rot.T + [0.02, -0.01, 0.01]
    mat = icp_point_to_point(source, target, threshold=0.1)
    np.testing.assert_allclose(source @ mat[:3, :3].T + mat[:3, 3], target, atol=1e-6)


# ----------------------------------------------------------------------------- resize


def test_cubic_resize_keeps_a_constant_and_the_same_size():
    np.testing.assert_allclose(resize_cubic(np.full((5, 7), 3.0), (11, 4)), 3.0, atol=1e-12)
    img = np.random.default_rng(0).uniform(size=(4, 6))
    np.testing.assert_array_equal(resize_cubic(img, (4, 6)), img)
