"""Write ``tests/data/eval_reference.npz``: the reference evaluation functions on random inputs.

Runs outside the library, in an environment with torch, scipy, evo, open3d and opencv, and a
checkout of StreamVGGT (its ``src`` folder holds ``eval/video_depth/tools.py`` and
``eval/mv_recon/utils.py``)::

    python tools/make_eval_reference.py --streamvggt-src PATH/TO/StreamVGGT/src

The file holds every input and the reference's output for it, so the tests need neither torch
nor the reference. Cases:

* ``depth/<case>/...``: ``depth_evaluation`` on [3, 8, 10] float64 sequences for each alignment
  (median, ``align_with_scale``, ``align_with_lad2``, ``align_with_lstsq``, ``metric_scale``)
  with the benchmarks' ``max_depth`` / clipping options and a custom mask.
* ``pose/...``: evo's APE (translation, Sim(3)-aligned) and RPE (translation, rotation in
  degrees; delta 1 frame, all pairs) RMSE, called as the relpose evaluation calls them.
* ``recon/...``: ``accuracy`` / ``completion`` of ``mv_recon/utils.py`` with Open3D's estimated
  normals, Open3D's point-to-point ICP (threshold 0.1) and its normals.
* ``resize/...``: ``cv2.resize(..., INTER_CUBIC)`` of float32 maps.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

DEPTH_CASES = {
    # name: (align keyword of the reference, extra keyword arguments)
    "median": ("median", dict(max_depth=70)),
    "median_post_clip": ("median", dict(max_depth=70, post_clip_max=70)),
    "scale": ("align_with_scale", dict(max_depth=70, post_clip_max=70)),
    "scale_no_max": ("align_with_scale", dict(max_depth=None)),
    "scale_shift": ("align_with_lad2", dict(max_depth=70)),
    "lstsq": ("align_with_lstsq", dict(max_depth=None, pre_clip_min=0.5)),
    "metric": ("metric_scale", dict(max_depth=70, post_clip_min=1.0)),
    "scale_mask": ("align_with_scale", dict(max_depth=70, use_mask=True)),
}
OUR_ALIGN = {
    "median": "median",
    "align_with_scale": "scale",
    "align_with_lad2": "scale_shift",
    "align_with_lstsq": "lstsq",
    "metric_scale": "metric",
}
DEPTH_KEYS = {
    "Abs Rel": "abs_rel",
    "Sq Rel": "sq_rel",
    "RMSE": "rmse",
    "Log RMSE": "log_rmse",
    "δ < 1.25": "delta_1.25",
    "δ < 1.25^2": "delta_1.25^2",
    "δ < 1.25^3": "delta_1.25^3",
    "valid_pixels": "valid_pixels",
}


def depth_cases(rng, depth_evaluation) -> dict:
    """Inputs and reference outputs of ``depth_evaluation``."""
    out = {}
    for name, (ref_align, kwargs) in DEPTH_CASES.items():
        kwargs = dict(kwargs)
        gt = rng.uniform(0.5, 80.0, size=(3, 8, 10))
        gt[rng.uniform(size=gt.shape) < 0.1] = 0.0  # invalid pixels
        pred = np.abs(gt * rng.uniform(0.3, 0.4) + rng.normal(0, 2.0, size=gt.shape)) + 0.05
        mask = rng.uniform(size=gt.shape) < 0.7 if kwargs.pop("use_mask", False) else None
        flags = {} if ref_align == "median" else {ref_align: True}
        res = depth_evaluation(pred.copy(), gt.copy(), custom_mask=mask, **flags, **kwargs)[0]
        prefix = f"depth/{name}/"
        out[prefix + "pred"], out[prefix + "gt"] = pred, gt
        if mask is not None:
            out[prefix + "mask"] = mask
        out[prefix + "align"] = np.array(OUR_ALIGN[ref_align])
        for key, value in kwargs.items():
            if value is not None:
                out[prefix + "kw_" + key] = np.array(float(value))
        for ref_key, our_key in DEPTH_KEYS.items():
            out[prefix + "out_" + our_key] = np.array(float(res[ref_key]))
    return out


def _random_rotation(rng) -> np.ndarray:
    """A random rotation matrix [3, 3]."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _axis_angle(axis, angle) -> np.ndarray:
    """Rotation about ``axis`` by ``angle`` radians (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def pose_cases(rng) -> dict:
    """Random trajectories and evo's APE / RPE of them."""
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D
    from evo.core.units import Unit
    from evo.main_ape import ape
    from evo.main_rpe import rpe

    num = 12
    gt = np.tile(np.eye(4), (num, 1, 1))
    for i in range(num):
        gt[i, :3, :3] = _axis_angle(rng.normal(size=3), 0.1 * i)
        gt[i, :3, 3] = [0.3 * i, 0.05 * i**1.5, np.sin(i / 3)]
    sim = np.eye(4)
    sim[:3, :3] = _random_rotation(rng)
    sim[:3, 3] = rng.normal(size=3)
    pred = np.array(gt)
    pred[:, :3, 3] *= 0.37
    pred = sim @ pred
    for i in range(num):  # perturb each pose
        pred[i, :3, :3] = pred[i, :3, :3] @ _axis_angle(rng.normal(size=3), rng.uniform(0, 0.05))
        pred[i, :3, 3] += rng.normal(0, 0.02, size=3)

    stamps = np.arange(num, dtype=np.float64)
    traj_ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    traj_est = PoseTrajectory3D(poses_se3=list(pred), timestamps=stamps)
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est)
    rpe_kw = dict(delta=1, delta_unit=Unit.frames, rel_delta_tol=0.01, all_pairs=True)
    ate = ape(
        traj_ref, traj_est, pose_relation=metrics.PoseRelation.translation_part, align=True, correct_scale=True
    ).stats["rmse"]
    rot = rpe(
        traj_ref,
        traj_est,
        pose_relation=metrics.PoseRelation.rotation_angle_deg,
        align=True,
        correct_scale=True,
        **rpe_kw,
    ).stats["rmse"]
    trans = rpe(
        traj_ref,
        traj_est,
        pose_relation=metrics.PoseRelation.translation_part,
        align=True,
        correct_scale=True,
        **rpe_kw,
    ).stats["rmse"]
    return {
        "pose/pred": pred,
        "pose/gt": gt,
        "pose/out_ate": np.array(ate),
        "pose/out_rpe_trans": np.array(trans),
        "pose/out_rpe_rot": np.array(rot),
    }


def _surface(rng, n) -> np.ndarray:
    """Points [n, 3] on a gently curved surface (well-defined normals)."""
    xy = rng.uniform(-1, 1, size=(n, 2))
    z = 0.2 * np.sin(2 * xy[:, 0]) + 0.1 * xy[:, 1] ** 2
    return np.concatenate([xy, z[:, None]], axis=1)


def recon_cases(rng, accuracy, completion) -> dict:
    """Open3D normals and ICP, and the reference's accuracy / completion."""
    import open3d as o3d

    gt = _surface(rng, 400)
    rot = _axis_angle([0.2, 1.0, 0.3], 0.04)
    pred = (gt[rng.permutation(400)[:300]] @ rot.T + [0.02, -0.01, 0.015]) + rng.normal(0, 0.003, size=(300, 3))

    pcd, pcd_gt = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pred)
    pcd_gt.points = o3d.utility.Vector3dVector(gt)
    icp = o3d.pipelines.registration.registration_icp(
        pcd, pcd_gt, 0.1, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPoint()
    )
    pcd = pcd.transform(icp.transformation)
    pcd.estimate_normals()
    pcd_gt.estimate_normals()
    aligned = np.asarray(pcd.points)
    n_pred, n_gt = np.asarray(pcd.normals), np.asarray(pcd_gt.normals)
    acc, acc_med, nc1, nc1_med = accuracy(np.asarray(pcd_gt.points), aligned, n_gt, n_pred)
    comp, comp_med, nc2, nc2_med = completion(np.asarray(pcd_gt.points), aligned, n_gt, n_pred)
    out = {
        "recon/pred": pred,
        "recon/gt": gt,
        "recon/icp": np.asarray(icp.transformation),
        "recon/aligned": aligned,
        "recon/normals_pred": n_pred,
        "recon/normals_gt": n_gt,
    }
    for key, value in dict(
        acc=acc, acc_med=acc_med, comp=comp, comp_med=comp_med, nc1=nc1, nc1_med=nc1_med, nc2=nc2, nc2_med=nc2_med
    ).items():
        out["recon/out_" + key] = np.array(float(value))
    return out


def resize_cases(rng) -> dict:
    """OpenCV bicubic resizes (up, down, mixed) of float32 maps."""
    import cv2

    out = {}
    for name, (src_hw, dst_hw) in {
        "up": ((7, 9), (16, 20)),
        "down": ((20, 26), (9, 11)),
        "mixed": ((12, 10), (7, 23)),
    }.items():
        src = rng.uniform(0.5, 10, size=src_hw).astype(np.float32)
        out[f"resize/{name}/src"] = src
        out[f"resize/{name}/out"] = cv2.resize(src, (dst_hw[1], dst_hw[0]), interpolation=cv2.INTER_CUBIC)
    return out


def main(argv=None) -> None:
    """Generate every case and write the ``.npz``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--streamvggt-src", required=True, type=pathlib.Path, help="the reference's src folder (holding eval/)"
    )
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=pathlib.Path(__file__).resolve().parents[1] / "tests" / "data" / "eval_reference.npz",
    )
    args = parser.parse_args(argv)
    sys.path.insert(0, str(args.streamvggt_src))
    from eval.mv_recon.utils import accuracy, completion
    from eval.video_depth.tools import depth_evaluation

    rng = np.random.default_rng(20240614)
    arrays = {}
    arrays.update(depth_cases(rng, depth_evaluation))
    arrays.update(pose_cases(rng))
    arrays.update(recon_cases(rng, accuracy, completion))
    arrays.update(resize_cases(rng))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {len(arrays)} arrays to {args.out}")


if __name__ == "__main__":
    main()
