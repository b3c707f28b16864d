"""Evaluation: every method on the same sparse inputs, every metric, one results dict.

    from lidarup_jax import evaluation
    settings = evaluation.EvalSettings(ratio=4, steps=(1, 2, 4, 8), methods=("bilinear", "ours"))
    out = evaluation.evaluate(source, settings, spec=params.config.image, params=params)
    out.results["methods"]["ours@8"]["masked"]["depth_mae_m"]
    evaluation.write_results(out, "eval/")         # results.json + results.md

One job per module:

* `settings` — `EvalSettings`, frozen and validated.
* `inputs` — the sparse input (rows 0, r, 2r, … of the ground truth) and `generated_mask`.
* `keys` — every sample's key from (seed, method, scan index, sample index), so a scan's
  result does not depend on batching (`sample_key`, `scan_keys`).
* `sampled` — the batched sampler calls of ``ours`` and ``r2dm`` (`sample_ours`, `sample_r2dm`).
* `methods` — the method registry (`REGISTRY`: interpolations, ``fill``, ``ours``, ``r2dm``):
  what each predicts from a batch and which result entries it makes (`entry_names`).
* `accumulate` — per-entry metric accumulators under the ``seed`` / ``masked`` protocols.
* `labels` — SemanticKITTI labels of scans and segmenter plug-ins for IoU.
* `running` — `evaluate`, the loop over batches.
* `reports` — `to_jsonable`, `results_to_markdown`, `write_results`.
* `metrics` (image errors, point-set metrics, semantic IoU), `baselines` (row interpolation),
  `error_analysis` (where the errors come from) and `viz` (figures) are the building blocks.

Uncertainty (``settings.samples = K >= 2``): K samples per scan in the same batched call, then
`lidarup_jax.diffusion.summary.summarize_samples` → entry ``"ours@N/mean{K}"``, and with ``settings.filter_std``
(relative threshold τ) entry ``"ours@N/mean{K}/filtered"``: pixels whose depth std exceeds
τ × their mean depth are dropped; ``info`` reports the fraction of generated pixels dropped.
"""

from lidarup_jax.evaluation.accumulate import entry_init, entry_result, entry_update, scan_point_metrics
from lidarup_jax.evaluation.inputs import generated_mask
from lidarup_jax.evaluation.keys import sample_key, scan_keys
from lidarup_jax.evaluation.labels import attach_labels, find_label_file, height_segmenter, load_segmenter, project_labels
from lidarup_jax.evaluation.methods import INTERPOLATION_METHODS, METHODS, REGISTRY, SAMPLED_METHODS, Method, entry_names, interpolate
from lidarup_jax.evaluation.reports import results_to_markdown, to_jsonable, write_results
from lidarup_jax.evaluation.running import EvalOutput, evaluate
from lidarup_jax.evaluation.sampled import repaint_nfe, sample_ours, sample_r2dm
from lidarup_jax.evaluation.settings import SYNTHETIC_SEED_OFFSET, EvalSettings

__all__ = [
    "METHODS",
    "INTERPOLATION_METHODS",
    "SAMPLED_METHODS",
    "REGISTRY",
    "Method",
    "SYNTHETIC_SEED_OFFSET",
    "EvalSettings",
    "EvalOutput",
    "generated_mask",
    "interpolate",
    "sample_key",
    "scan_keys",
    "sample_ours",
    "sample_r2dm",
    "repaint_nfe",
    "entry_names",
    "entry_init",
    "entry_update",
    "entry_result",
    "scan_point_metrics",
    "find_label_file",
    "project_labels",
    "attach_labels",
    "load_segmenter",
    "height_segmenter",
    "evaluate",
    "results_to_markdown",
    "write_results",
    "to_jsonable",
]
