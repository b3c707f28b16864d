"""Evaluation metrics for range-image upsampling, each under a named protocol.

Three families, one module each:

1. `image` — depth MAE / RMSE (metres) and reflectance MAE / RMSE, pure `jax.numpy`, under the
   protocols ``"seed"`` (the authors' code: every pixel, R2DM's de-normalisation
   `denormalize_r2dm`) and ``"masked"`` (the paper's text: generated pixels with valid ground
   truth), averaged per scan or pooled; batch functions and a host-side accumulator.
2. `points` — point-set metrics of back-projected clouds (Chamfer in two forms, voxel IoU /
   precision / recall / F1 on two grids, F-score), with scipy's KD-tree.
3. `semantic` — semantic IoU with a pluggable segmenter, against the segmenter's labels of the
   ground truth (the paper's protocol) or against SemanticKITTI labels.

Output dictionaries name the protocol in every key, e.g. ``"seed/depth_mae_m"``,
``"masked+pooled/depth_rmse_m"``, ``"seed/miou_pct"``. Every name is importable from here
(``from lidarup_jax.evaluation import metrics; metrics.image_errors(...)``).
"""

from lidarup_jax.evaluation.metrics.image import (
    PROTOCOLS,
    REDUCTIONS,
    denormalize_r2dm,
    image_errors,
    image_errors_init,
    image_errors_result,
    image_errors_update,
    per_scan_image_errors,
)
from lidarup_jax.evaluation.metrics.points import (
    chamfer_distances,
    fscore,
    mean_over_scans,
    nearest_distances,
    point_metrics_from_images,
    point_set_metrics,
    voxel_scores,
)
from lidarup_jax.evaluation.metrics.semantic import (
    SEMANTICKITTI_CLASSES,
    iou_init,
    iou_result,
    iou_update,
    map_semantickitti_labels,
    segment_labels,
    semantic_iou_update,
    semantickitti_learning_map,
    semantickitti_lut,
)

__all__ = [
    "PROTOCOLS", "REDUCTIONS", "denormalize_r2dm", "per_scan_image_errors",  # image errors
    "image_errors", "image_errors_init", "image_errors_update", "image_errors_result",
    "nearest_distances", "chamfer_distances", "voxel_scores", "fscore",  # point sets
    "point_set_metrics", "mean_over_scans", "point_metrics_from_images",
    "SEMANTICKITTI_CLASSES", "semantickitti_learning_map", "semantickitti_lut",  # semantic IoU
    "map_semantickitti_labels", "segment_labels", "iou_init", "iou_update", "iou_result", "semantic_iou_update",
]  # fmt: skip
