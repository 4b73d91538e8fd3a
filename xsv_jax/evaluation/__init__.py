"""Benchmark evaluation: the paper's metrics, data set readers and the ``xsv-eval`` runner.

The metrics are plain NumPy (SciPy for nearest neighbours)::

    from xsv_jax.evaluation import depth_metrics, pose_metrics, recon_metrics
    depth_metrics(pred, gt, align="scale", max_depth=70)   # [S, H, W] sequences
    pose_metrics(pred_c2w, gt_c2w)                          # [S, 4, 4] camera-to-world
    recon_metrics(pred_points, gt_points)                   # [N, 3] / [M, 3]
"""

from xsv_jax.evaluation.metrics_depth import ALIGNMENTS, DEPTH_METRIC_KEYS, depth_metrics, weighted_mean_metrics
from xsv_jax.evaluation.metrics_pose import POSE_METRIC_KEYS, pose_metrics, umeyama
from xsv_jax.evaluation.metrics_recon import (
    RECON_METRIC_KEYS,
    align_reconstruction,
    estimate_normals,
    icp_point_to_point,
    recon_metrics,
)

__all__ = [
    "ALIGNMENTS",
    "DEPTH_METRIC_KEYS",
    "POSE_METRIC_KEYS",
    "RECON_METRIC_KEYS",
    "align_reconstruction",
    "depth_metrics",
    "estimate_normals",
    "icp_point_to_point",
    "pose_metrics",
    "recon_metrics",
    "umeyama",
    "weighted_mean_metrics",
]
