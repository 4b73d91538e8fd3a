"""Evaluation metrics against the reference evaluation's own functions.

``tests/data/eval_reference.npz`` holds random inputs and the outputs of StreamVGGT's
``depth_evaluation``, ``mv_recon`` accuracy / completion, Open3D's ICP and normals, evo's APE /
RPE and OpenCV's bicubic resize on them; ``tools/make_eval_reference.py`` wrote it.
"""

import pathlib

import numpy as np
import pytest

from xsv_jax.evaluation import (
    DEPTH_METRIC_KEYS,
    depth_metrics,
    estimate_normals,
    icp_point_to_point,
    pose_metrics,
    recon_metrics,
)
from xsv_jax.evaluation.resize import resize_cubic

REF = np.load(pathlib.Path(__file__).parent / "data" / "eval_reference.npz")
DEPTH_CASES = sorted({k.split("/")[1] for k in REF.files if k.startswith("depth/")})
# the reference averages the thresholds' booleans in float32
DELTA_ATOL = 1e-7


def test_every_alignment_has_a_case():
    assert {str(REF[f"depth/{c}/align"]) for c in DEPTH_CASES} == {"median", "scale", "scale_shift", "lstsq", "metric"}


@pytest.mark.parametrize("case", DEPTH_CASES)
def test_depth_metrics_match_the_reference(case):
    prefix = f"depth/{case}/"
    kwargs = {k[len(prefix) + 3 :]: float(REF[k]) for k in REF.files if k.startswith(prefix + "kw_")}
    mask = REF[prefix + "mask"] if prefix + "mask" in REF.files else None
    res = depth_metrics(REF[prefix + "pred"], REF[prefix + "gt"], align=str(REF[prefix + "align"]), mask=mask, **kwargs)
    assert res["valid_pixels"] == int(REF[prefix + "out_valid_pixels"])
    for key in DEPTH_METRIC_KEYS:
        expected = float(REF[prefix + "out_" + key])
        if key.startswith("delta"):
            assert res[key] == pytest.approx(expected, abs=DELTA_ATOL), key
        else:
            assert res[key] == pytest.approx(expected, rel=1e-9), key


def test_pose_metrics_match_evo():
    res = pose_metrics(REF["pose/pred"], REF["pose/gt"])
    for key in ("ate", "rpe_trans", "rpe_rot"):
        assert res[key] == pytest.approx(float(REF["pose/out_" + key]), rel=1e-9), key


def test_icp_matches_open3d():
    mat = icp_point_to_point(REF["recon/pred"], REF["recon/gt"], threshold=0.1)
    np.testing.assert_allclose(mat, REF["recon/icp"], atol=1e-9)


def test_normals_match_open3d_up_to_sign():
    normals = estimate_normals(REF["recon/aligned"])
    np.testing.assert_allclose(np.abs(np.sum(normals * REF["recon/normals_pred"], axis=1)), 1.0, atol=1e-9)


def test_recon_metrics_match_the_reference():
    res = recon_metrics(REF["recon/aligned"], REF["recon/gt"], REF["recon/normals_pred"], REF["recon/normals_gt"])
    for key in ("acc", "acc_med", "comp", "comp_med", "nc1", "nc1_med", "nc2", "nc2_med"):
        assert res[key] == pytest.approx(float(REF["recon/out_" + key]), rel=1e-12), key


@pytest.mark.parametrize("case", ["up", "down", "mixed"])
def test_resize_matches_opencv_bicubic(case):
    src, out = REF[f"resize/{case}/src"], REF[f"resize/{case}/out"]
    # OpenCV computes in float32
    np.testing.assert_allclose(resize_cubic(src, out.shape), out, rtol=1e-5, atol=1e-5)
