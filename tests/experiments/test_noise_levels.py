"""`experiments.noise_levels`: the fill-error anatomy behind docs/noise_levels.md."""

import numpy as np
import pytest

from experiments.noise_levels import fill_anatomy
from helpers import micro_config

SPEC = micro_config("c").image


def test_fill_anatomy_on_a_two_surface_column():
    """Rows 0 and 4 known; the truth jumps from a near to a far surface between them: fill's
    blend is off on the generated rows, and the oracle (copy above or below) is exact."""
    h, w = SPEC.height, SPEC.width
    depth = np.full((1, h, w), 0.2, np.float32)
    depth[:, 2:] = 0.8  # rows 2.. are the far surface
    images = np.stack([depth, np.full_like(depth, 0.1)], axis=-1)
    mask = np.broadcast_to((np.arange(h) % 4 != 0)[None, :, None], (1, h, w))
    a = fill_anatomy(images, mask, SPEC)
    assert a["fill_m"] > 0 and a["oracle_m"] == pytest.approx(0.0, abs=1e-5)
    assert 0 < a["far_pixels"] < 1 and a["far_share"] == pytest.approx(1.0, abs=1e-6)
    assert a["empty_pixels"] == 0.0
