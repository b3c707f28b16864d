"""`lidarup_jax.evaluation.offsets`: scoring dense scans at every row offset of the thinning."""

import numpy as np
import pytest

from helpers import micro_config
from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.evaluation.noise_levels import masked_depth_mae_m
from lidarup_jax.evaluation.offsets import score_offsets, table_markdown

SPEC = micro_config("c").image


def _images(n=3, seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(-0.3, 0.9, (n, SPEC.height, SPEC.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = -1.0
    return np.stack([depth, np.full_like(depth, 0.2)], axis=-1)


def test_each_offset_generates_its_own_rows_and_the_top_level_is_their_mean():
    images = _images()
    seen = {}

    def predict(gt, mask, r0, idx):
        seen.setdefault(r0, []).append((mask[0, :, 0].copy(), list(idx)))
        return {"fill": np.asarray(column_fill(gt, mask, SPEC)), "truth": gt}

    res = score_offsets(predict, ["fill", "truth"], images, SPEC, ratio=4, offsets=(0, 2), point_metrics=False, batch_size=2)
    np.testing.assert_array_equal(seen[2][0][0], (np.arange(SPEC.height) - 2) % 4 != 0)
    assert [i for _, idx in seen[0] for i in idx] == [0, 1, 2]  # every scan once per offset
    assert res["truth"]["masked"]["depth_mae_m"] == pytest.approx(0.0, abs=1e-6)
    per = [res["fill"]["per_offset"][r]["masked"]["depth_mae_m"] for r in ("0", "2")]
    assert res["fill"]["masked"]["depth_mae_m"] == pytest.approx(np.mean(per))
    mask0 = np.broadcast_to(((np.arange(SPEC.height) % 4) != 0)[None, :, None], images.shape[:3])
    # close to the pooled-pixel MAE of fill (the accumulator averages per scan)
    direct = masked_depth_mae_m(column_fill(images, mask0.astype(np.float32), SPEC), images, mask0, SPEC)
    assert per[0] == pytest.approx(direct, rel=0.1)
    table = table_markdown(res, title="t")
    assert "| fill |" in table and "### t" in table


def test_offsets_outside_the_ratio_are_refused():
    with pytest.raises(ValueError, match="offsets"):
        score_offsets(lambda *a: {}, ["x"], _images(1), SPEC, ratio=4, offsets=(4,))
