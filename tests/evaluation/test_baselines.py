"""Tests for lidarup_jax.evaluation.baselines: row interpolation of sparse range images."""

import math

import jax
import numpy as np
import pytest

from lidarup_jax.evaluation.baselines import DOMAINS, METHODS, interpolate_rows, interpolation_taps, sparse_rows
from lidarup_jax.evaluation.metrics import denormalize_r2dm
from lidarup_jax.model.config import ImageSpec

SPEC = ImageSpec(height=32, width=8)
R = 4


def random_dense(seed=0, b=2, invalid=0.2):
    rng = np.random.default_rng(seed)
    img = rng.uniform(-0.5, 1.0, (b, SPEC.height, SPEC.width, 2)).astype(np.float32)
    img[rng.random(img.shape[:3]) < invalid] = -1.0
    return img


def row_ramp(values, b=1, w=3):
    """Sparse image whose value depends only on the row: (b, h, w, 2)."""
    v = np.asarray(values, np.float32)[None, :, None, None]
    return np.broadcast_to(v, (b, len(values), w, 2)).copy()


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("domain", DOMAINS)
def test_known_rows_are_copied_bit_for_bit(method, domain):
    dense = random_dense()
    sparse = sparse_rows(dense, R)
    out = np.asarray(interpolate_rows(sparse, R, method, domain=domain, spec=SPEC))
    assert out.shape == dense.shape and out.dtype == np.float32
    assert np.array_equal(out[:, ::R].view(np.uint32), sparse.view(np.uint32))
    assert out.min() >= -1.0 and out.max() <= 1.0


def test_bilinear_is_exact_on_linear_ramps_and_replicates_the_last_row():
    h = 6
    y = np.arange(h * R) / R  # sparse coordinate of each dense row
    sparse = row_ramp(0.1 * np.arange(h) - 0.3)
    out = np.asarray(interpolate_rows(sparse, R, "bilinear"))[0, :, 0, 0]
    inside = y <= h - 1
    np.testing.assert_allclose(out[inside], 0.1 * y[inside] - 0.3, atol=1e-6)
    np.testing.assert_array_equal(out[~inside], sparse[0, -1, 0, 0])  # edge replication


def test_bicubic_keys_half_reproduces_quadratics_away_from_edges():
    h = 8
    y = np.arange(h * R) / R
    poly = lambda t: 0.02 - 0.05 * t + 0.004 * t**2  # noqa: E731
    sparse = row_ramp(poly(np.arange(h)))
    out = np.asarray(interpolate_rows(sparse, R, "bicubic", cubic_a=-0.5))[0, :, 0, 0]
    away = (y >= 1) & (y <= h - 2)  # all four taps are real rows
    np.testing.assert_allclose(out[away], poly(y[away]), atol=1e-6)


def test_bicubic_with_torch_parameter_keeps_constants_but_not_ramps():
    """Documents the default kernel: a = -0.75 (PyTorch/OpenCV) is exact only for constants."""
    h = 8
    const = np.asarray(interpolate_rows(row_ramp(np.full(h, 0.3)), R, "bicubic"))
    np.testing.assert_allclose(const, 0.3, atol=1e-6)
    ramp = np.asarray(interpolate_rows(row_ramp(0.02 * np.arange(h)), R, "bicubic"))[0, R : (h - 2) * R, 0, 0]
    assert np.abs(ramp - 0.02 * np.arange(R, (h - 2) * R) / R).max() > 1e-4


def test_nearest_picks_the_nearest_known_row():
    h = 5
    sparse = row_ramp(0.1 * np.arange(h))
    out = np.asarray(interpolate_rows(sparse, R, "nearest"))[0, :, 0, 0]
    i = np.arange(h * R)
    expected_row = np.minimum(np.floor(i / R + 0.5), h - 1)  # ties (i/R = k + 1/2) go to the row below
    np.testing.assert_allclose(out, 0.1 * expected_row, atol=1e-7)
    taps, weights, known = interpolation_taps(h, R, "nearest")
    assert taps[1, 0] == 0 and taps[2, 0] == 1 and taps[3, 0] == 1 and known[::R].all() and not known[1]


def test_invalid_rows_are_blended_only_in_the_plain_normalised_domain():
    d_top, refl = 20.0, 0.5
    valid_px = 2 * math.log2(d_top + 1) / math.log2(81) - 1
    sparse = np.full((1, 3, 1, 2), -1.0, np.float32)
    sparse[0, 0, 0] = [valid_px, refl * 2 - 1]  # row 0 valid, row 1 invalid, row 2 invalid
    plain = np.asarray(interpolate_rows(sparse, R, "bilinear", domain="normalized", spec=SPEC))[0, :, 0]
    valid = np.asarray(interpolate_rows(sparse, R, "bilinear", domain="metric_valid", spec=SPEC))[0, :, 0]
    # plain: row 1 is halfway between the valid pixel and -1 -> a phantom point closer than 20 m
    assert plain[2, 0] == pytest.approx((valid_px - 1) / 2, abs=1e-6)
    d_plain = float(denormalize_r2dm(plain[None, 2:3], SPEC)[0][0, 0])
    assert 0.0 < d_plain < d_top
    # metric_valid: no blending with the invalid row; nearest fallback instead
    np.testing.assert_array_equal(valid[1], sparse[0, 0, 0])
    np.testing.assert_array_equal(valid[2], [-1.0, -1.0])
    np.testing.assert_array_equal(valid[3], [-1.0, -1.0])


def test_metric_valid_interpolates_in_metres():
    d0, d1 = 10.0, 30.0
    to_v = lambda d: 2 * math.log2(d + 1) / math.log2(81) - 1  # noqa: E731
    sparse = np.zeros((1, 2, 1, 2), np.float32)
    sparse[0, 0, 0] = [to_v(d0), -0.5]
    sparse[0, 1, 0] = [to_v(d1), 0.5]
    out = interpolate_rows(sparse, R, "bilinear", domain="metric_valid", spec=SPEC)
    depth, refl = (np.asarray(a)[0, :, 0] for a in denormalize_r2dm(out, SPEC))
    np.testing.assert_allclose(depth[:R], d0 + (d1 - d0) * np.arange(R) / R, rtol=1e-5)
    np.testing.assert_allclose(refl[:R], 0.25 + 0.5 * np.arange(R) / R, atol=1e-6)
    for method in ("bicubic",):  # bicubic falls back to bilinear with only two rows
        alt = interpolate_rows(sparse, R, method, domain="metric_valid", spec=SPEC)
        np.testing.assert_allclose(np.asarray(denormalize_r2dm(alt, SPEC)[0])[0, 2, 0], (d0 + d1) / 2, rtol=1e-5)


def test_jit_and_vmap_agree_with_the_batched_call():
    dense = random_dense(b=3)
    sparse = sparse_rows(dense, R)
    f = jax.jit(interpolate_rows, static_argnames=("ratio", "method", "domain", "spec", "cubic_a"))
    for method in METHODS:
        ref = np.asarray(interpolate_rows(sparse, R, method, domain="metric_valid", spec=SPEC))
        jitted = np.asarray(f(sparse, R, method, domain="metric_valid", spec=SPEC))
        mapped = np.asarray(jax.vmap(lambda s: interpolate_rows(s, R, method, domain="metric_valid", spec=SPEC))(sparse))
        np.testing.assert_allclose(jitted, ref, atol=1e-6)
        np.testing.assert_allclose(mapped, ref, atol=1e-6)


def test_ratio_one_is_identity_and_bad_arguments_raise():
    sparse = sparse_rows(random_dense(), R)
    np.testing.assert_array_equal(np.asarray(interpolate_rows(sparse, 1, "bicubic")), sparse)
    with pytest.raises(ValueError, match="ratio"):
        interpolate_rows(sparse, 0)
    with pytest.raises(ValueError, match="unknown method"):
        interpolate_rows(sparse, R, "lanczos")
    with pytest.raises(ValueError, match="unknown domain"):
        interpolate_rows(sparse, R, domain="metres")
    with pytest.raises(ValueError, match=r"\(\.\.\., h, W, 2\)"):
        interpolate_rows(sparse[..., :1], R)
    with pytest.raises(ValueError, match="not divisible"):
        sparse_rows(np.zeros((1, 6, 4, 2)), 4)
