"""Depth-error breakdown by cause, range band, class and row."""

import numpy as np
import pytest

from lidarup_jax.evaluation.error_analysis import breakdown_to_markdown, error_breakdown
from lidarup_jax.geometry.projection import normalize
from lidarup_jax.model.config import ImageSpec

SPEC = ImageSpec(height=4, width=4)


def _img(depth):
    depth = np.asarray(depth, np.float64)
    return normalize(depth, np.full_like(depth, 0.5), SPEC).astype(np.float32)


def test_causes_bands_rows_and_classes_partition_the_error():
    gt_d = np.full((1, 4, 4), 10.0)
    gt_d[0, 1, :] = [3.0, 30.0, 60.0, 0.0]  # the last pixel has no ground truth: not counted
    pred_d = gt_d.copy()
    pred_d[0, 1, 0] = 0.0  # dropped: error 3 m
    pred_d[0, 1, 1] = 20.0  # wrong surface: error 10 m (33 %)
    pred_d[0, 2, :] = 10.5  # right surface: 0.5 m each (5 %)
    generated = np.zeros((4, 4), bool)
    generated[1:3] = True
    labels = np.zeros((1, 4, 4), np.int32)
    labels[0, 2] = 9  # road
    out = error_breakdown(_img(pred_d), _img(gt_d), generated, SPEC, labels=labels)
    assert out["pixels"] == 7
    errs = np.array([3.0, 10.0, 0.0, 0.5, 0.5, 0.5, 0.5])
    assert out["mae_m"] == pytest.approx(errs.mean(), rel=1e-3)
    c = out["cause"]
    assert c["dropped"]["fraction"] == pytest.approx(1 / 7) and c["dropped"]["mae_m"] == pytest.approx(3.0, rel=1e-3)
    assert c["boundary"]["fraction"] == pytest.approx(1 / 7) and c["boundary"]["mae_m"] == pytest.approx(10.0, rel=1e-3)
    assert c["surface"]["fraction"] == pytest.approx(5 / 7)
    assert sum(v["share"] for v in c.values()) == pytest.approx(1.0)
    bands = {r["band"]: r for r in out["range"]}
    assert bands["0–5 m"]["fraction"] == pytest.approx(1 / 7)  # the 3 m pixel
    assert bands["40–80 m"]["fraction"] == pytest.approx(1 / 7)  # 60 m
    assert sum(r["fraction"] for r in out["range"]) == pytest.approx(1.0)
    assert np.isnan(out["row"][0]) and np.isnan(out["row"][3])  # known rows
    assert out["row"][2] == pytest.approx(0.5, rel=1e-3)
    assert out["class"]["road"]["fraction"] == pytest.approx(4 / 7)
    text = breakdown_to_markdown({"a": out, "b": out}, row_groups=2)
    assert "| dropped |" in text and "road" in text and "rows 0–1" in text


def test_no_counted_pixel_is_an_error():
    z = _img(np.zeros((1, 4, 4)))
    with pytest.raises(ValueError, match="no generated pixel"):
        error_breakdown(z, z, np.ones((4, 4), bool), SPEC)
