"""experiments.row_statistics: per-row statistics and empty-row detection on hand-made images."""

import numpy as np
import pytest

from experiments import row_statistics


def test_row_statistics_known_values():
    depth = np.array([[1.0, 2.0, 3.0, 4.0], [10.0, 10.0, 10.0, 10.0], [5.0, 7.0, 0.0, 0.0]])
    refl = np.array([[0.1, 0.2, 0.3, 0.4], [0.5, 0.5, 0.5, 0.5], [0.2, 0.4, 0.9, 0.9]])
    valid = np.array([[True] * 4, [True] * 4, [True, True, False, False]])
    valid[1] = False  # an empty row: NaN statistics, return fraction 0
    st = row_statistics.row_statistics(depth, refl, valid)
    np.testing.assert_allclose(st["return_fraction"], [1.0, 0.0, 0.5])
    np.testing.assert_allclose(st["median_depth_m"][[0, 2]], [2.5, 6.0])
    np.testing.assert_allclose(st["p90_depth_m"][[0, 2]], [3.7, 6.8])
    np.testing.assert_allclose(st["mean_reflectance"][[0, 2]], [0.25, 0.3])
    assert np.isnan(st["median_depth_m"][1]) and np.isnan(st["mean_reflectance"][1])
    with pytest.raises(ValueError, match="row_statistics"):
        row_statistics.row_statistics(depth, refl[:2], valid)


def test_step_statistics_known_values():
    # ratio 2: rows 0, 2, 4 real (10, 20, 30 m), rows 1 and 3 generated, row 5 extrapolated.
    depth = np.array([[10.0] * 4, [15.0] * 4, [20.0] * 4, [25.0, 25.0, 40.0, 25.0], [30.0] * 4, [33.0] * 4])
    valid = np.ones_like(depth, bool)
    valid[1, 0] = False  # one generated pixel without a return
    st = row_statistics.step_statistics(depth, valid, 2)
    # generated-to-real steps: 5 m everywhere but the 40 m pixel (20 m and 10 m); real-to-real 10 m
    assert st["gen_step_m"] == pytest.approx(5.0)
    assert st["real_step_m"] == pytest.approx(10.0)
    assert st["step_ratio"] == pytest.approx(0.5)
    assert st["pixels"] == 7  # 3 + 4 generated pixels with both neighbours returning
    assert st["outside_fraction"] == pytest.approx(1.0 / 7.0)  # 40 m is outside [20, 30] m +- 5 %
    refl = np.full_like(depth, 0.25)
    refl[5] = 0.75
    s = row_statistics.summarize_rows(depth, refl, valid, 2)
    assert s["real"]["median_depth_m"] == pytest.approx(20.0)
    assert s["generated"]["return_fraction"] == pytest.approx(7.0 / 8.0)
    assert s["extrapolated"]["median_depth_m"] == pytest.approx(33.0)
    assert s["extrapolated"]["mean_reflectance"] == pytest.approx(0.75)
    with pytest.raises(ValueError, match="step_statistics"):
        row_statistics.step_statistics(depth, valid, 1)


def test_empty_rows_between_returning_real_rows():
    # ratio 2: rows 0, 2, 4, 6 real; row 3 sits next to a sparse real row (0.3), row 5 too; row 7 is extrapolated
    frac = [1.0, 0.0, 0.9, 0.05, 0.3, 0.02, 0.8, 0.0]
    np.testing.assert_array_equal(row_statistics.empty_rows(frac, 2), [1, 7])
