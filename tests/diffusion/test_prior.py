"""The validity-aware column interpolation prior of the residual model."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.model.config import ImageSpec
from lidarup_jax.diffusion.prior import column_fill, compute_prior
from lidarup_jax.geometry.projection import validity_threshold

SPEC = ImageSpec(height=8, width=4)


def _row_mask(h=8, w=4, r=4, b=1):
    return np.broadcast_to(((np.arange(h) % r) != 0)[None, :, None], (b, h, w)).astype(np.float32)


def _image(rng, b=1, h=8, w=4):
    return rng.uniform(-0.5, 0.9, (b, h, w, 2)).astype(np.float32)


def test_known_pixels_are_copied_bit_for_bit_and_unknown_values_are_ignored():
    rng = np.random.default_rng(0)
    img, mask = _image(rng), _row_mask()
    out = np.asarray(column_fill(img, mask, SPEC))
    known = mask == 0
    np.testing.assert_array_equal(out[known], img[known])
    scrambled = np.where(mask[..., None] > 0, 0.77, img)  # generated pixels' input values do not matter
    np.testing.assert_array_equal(np.asarray(column_fill(scrambled, mask, SPEC)), out)


def test_linear_between_two_valid_known_rows():
    rng = np.random.default_rng(1)
    img, mask = _image(rng), _row_mask()
    out = np.asarray(column_fill(img, mask, SPEC))
    for i in (1, 2, 3):
        w = i / 4
        np.testing.assert_allclose(out[0, i], (1 - w) * img[0, 0] + w * img[0, 4], rtol=0, atol=1e-6)


def test_an_invalid_known_neighbour_is_not_blended_in():
    rng = np.random.default_rng(2)
    img, mask = _image(rng), _row_mask()
    img[0, 4, 1] = -1.0  # ray drop in known row 4, column 1
    out = np.asarray(column_fill(img, mask, SPEC))
    for i in (1, 2, 3):
        np.testing.assert_array_equal(out[0, i, 1], img[0, 0, 1])  # copies the valid row above
        assert out[0, i, 1, 0] > validity_threshold(SPEC)
    img[0, 0, 1] = -1.0  # both neighbours invalid -> invalid
    out = np.asarray(column_fill(img, mask, SPEC))
    np.testing.assert_array_equal(out[0, 1:4, 1], -1.0)


def test_rows_past_the_last_known_row_copy_it_and_empty_columns_stay_invalid():
    rng = np.random.default_rng(3)
    img, mask = _image(rng), _row_mask()
    out = np.asarray(column_fill(img, mask, SPEC))
    for i in (5, 6, 7):
        np.testing.assert_array_equal(out[0, i], img[0, 4])
    mask2 = mask.copy()
    mask2[0, :, 2] = 1.0  # column 2 has no known pixel at all
    out2 = np.asarray(column_fill(img, mask2, SPEC))
    np.testing.assert_array_equal(out2[0, :, 2], -1.0)


def test_arbitrary_masks_use_the_nearest_known_pixel_of_each_column():
    rng = np.random.default_rng(4)
    img = _image(rng, b=2, h=16, w=8)
    mask = (rng.random((2, 16, 8)) < 0.6).astype(np.float32)
    out = np.asarray(jax.jit(column_fill, static_argnums=2)(img, mask, ImageSpec(height=16, width=8)))
    for b in range(2):
        for c in range(8):
            known = np.flatnonzero(mask[b, :, c] == 0)
            for i in range(16):
                if mask[b, i, c] == 0:
                    continue
                up, down = known[known < i], known[known > i]
                if up.size and down.size:
                    a, z = up[-1], down[0]
                    w = (i - a) / (z - a)
                    expect = (1 - w) * img[b, a, c] + w * img[b, z, c]
                elif up.size or down.size:
                    expect = img[b, (up[-1] if up.size else down[0]), c]
                else:
                    expect = np.array([-1.0, -1.0])
                np.testing.assert_allclose(out[b, i, c], expect, atol=1e-6)


def test_compute_prior_dispatch():
    img, mask = np.zeros((1, 8, 4, 2), np.float32), _row_mask()
    assert compute_prior("none", img, mask, SPEC) is None
    np.testing.assert_array_equal(np.asarray(compute_prior("column_fill", img, mask, SPEC)), np.asarray(column_fill(img, mask, SPEC)))
    with pytest.raises(ValueError, match="unknown prior"):
        compute_prior("bogus", img, mask, SPEC)
    with pytest.raises(ValueError, match="column_fill"):
        column_fill(jnp.zeros((8, 4, 2)), mask, SPEC)
