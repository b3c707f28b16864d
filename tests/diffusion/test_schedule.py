"""Schedule and sampler-step values against closed forms."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.diffusion import schedule as diffusion
from lidarup_jax.model.config import DiffusionConfig

CFG = DiffusionConfig()


def test_schedule_endpoints_and_bounds():
    lam = np.asarray(diffusion.logsnr_schedule(jnp.array([0.0, 0.5, 1.0]), CFG))
    np.testing.assert_allclose(lam, [15.0, 0.0, -15.0], atol=1e-4)
    t = jnp.linspace(0, 1, 1001)
    lam = np.asarray(diffusion.logsnr_schedule(t, CFG))
    assert np.all(np.diff(lam) < 0), "log-SNR must decrease monotonically in t"
    assert lam.max() <= 15.0 + 1e-4 and lam.min() >= -15.0 - 1e-4


def test_schedule_matches_closed_form():
    t_min, t_max = math.atan(math.exp(-7.5)), math.atan(math.exp(7.5))
    for t in [0.1, 0.25, 0.7, 0.93]:
        expected = -2.0 * math.log(math.tan(t_min + t * (t_max - t_min)))
        assert float(diffusion.logsnr_schedule(t, CFG)) == pytest.approx(expected, abs=1e-4)


def test_alpha_sigma_variance_preserving():
    lam = jnp.linspace(-15, 15, 31)
    a, s = diffusion.alpha_sigma(lam)
    np.testing.assert_allclose(np.asarray(a**2 + s**2), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jnp.log(a**2 / s**2)), np.asarray(lam), atol=2e-3)
    a0, s0 = diffusion.alpha_sigma(0.0)
    assert float(a0) == pytest.approx(math.sqrt(0.5)) and float(s0) == pytest.approx(math.sqrt(0.5))


def test_q_sample_broadcasts_per_sample():
    x0 = jnp.ones((2, 3, 4, 2))
    noise = jnp.full((2, 3, 4, 2), 2.0)
    lam = jnp.array([0.0, 15.0])
    xt = np.asarray(diffusion.q_sample(x0, lam, noise))
    a, s = (np.asarray(v) for v in diffusion.alpha_sigma(lam))
    np.testing.assert_allclose(xt[0], a[0] + 2 * s[0], rtol=1e-6)
    np.testing.assert_allclose(xt[1], a[1] + 2 * s[1], rtol=1e-6)


def test_min_snr_weight():
    lam = jnp.array([-10.0, 0.0, math.log(5.0), 3.0, 15.0])
    w = np.asarray(diffusion.min_snr_weight(lam, 5.0))
    snr = np.exp(np.asarray(lam, np.float64))
    np.testing.assert_allclose(w, np.minimum(snr, 5.0) / snr, rtol=1e-5)
    assert np.all(np.asarray(diffusion.min_snr_weight(lam, None)) == 1.0)


def test_ancestral_step_closed_form():
    key = jax.random.key(0)
    x_t = jax.random.normal(key, (1, 4, 4, 2))
    eps = 0.3 * jax.random.normal(jax.random.key(1), x_t.shape)
    noise = jax.random.normal(jax.random.key(2), x_t.shape)
    lt, ls = -2.0, 3.0
    out = np.asarray(diffusion.ancestral_step(x_t, eps, lt, ls, noise, clip=False))
    at, st = 1 / math.sqrt(1 + math.exp(-lt)), 1 / math.sqrt(1 + math.exp(lt))
    as_, ss = 1 / math.sqrt(1 + math.exp(-ls)), 1 / math.sqrt(1 + math.exp(ls))
    x0 = (np.asarray(x_t) - st * np.asarray(eps)) / at
    c = -math.expm1(lt - ls)
    expected = as_ * (np.asarray(x_t) * (1 - c) / at + c * x0) + ss * math.sqrt(c) * np.asarray(noise)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)


def test_x0_clamping_and_ddim_consistency():
    x_t = jnp.full((1, 2, 2, 2), 3.0)
    eps = jnp.zeros_like(x_t)
    x0 = diffusion.predict_x0(x_t, 0.0, eps, clip=True)
    assert float(jnp.max(x0)) == 1.0
    # DDIM from a perfect prediction of clean data reproduces q_sample at the target level.
    clean = jnp.linspace(-0.9, 0.9, 8).reshape(1, 2, 2, 2)
    true_eps = jnp.linspace(-1, 1, 8).reshape(1, 2, 2, 2)[..., ::-1]
    lt, ls = -1.0, 4.0
    x_t = diffusion.q_sample(clean, lt, true_eps)
    out = diffusion.ddim_step(x_t, true_eps, lt, ls)
    np.testing.assert_allclose(np.asarray(out), np.asarray(diffusion.q_sample(clean, ls, true_eps)), atol=1e-5)


def test_q_sample_from_matches_marginal_variance():
    # q(x_t | x_s) composed with q(x_s | x_0) must give the marginal q(x_t | x_0).
    ls, lt = 2.0, -1.0
    a_s, s_s = (float(v) for v in diffusion.alpha_sigma(ls))
    a_t, s_t = (float(v) for v in diffusion.alpha_sigma(lt))
    std = s_t * math.sqrt(-math.expm1(lt - ls))
    assert (a_t / a_s) ** 2 * s_s**2 + std**2 == pytest.approx(s_t**2, rel=1e-6)
    x = jnp.ones((1, 1, 1, 1))
    out = diffusion.q_sample_from(x, ls, lt, jnp.zeros_like(x))
    assert float(out.squeeze()) == pytest.approx(a_t / a_s, rel=1e-6)


def test_time_grid():
    np.testing.assert_allclose(diffusion.time_grid(4), [1.0, 0.75, 0.5, 0.25, 0.0])
    with pytest.raises(ValueError):
        diffusion.time_grid(0)


def test_v_prediction_round_trip_and_weight():
    rng = np.random.default_rng(0)
    x0 = jnp.asarray(rng.uniform(-1, 1, (4, 4, 8, 2)), jnp.float32)
    eps = jnp.asarray(rng.standard_normal((4, 4, 8, 2)), jnp.float32)
    lam = jnp.array([-15.0, -2.0, 3.0, 15.0])
    x_t = diffusion.q_sample(x0, lam, eps)
    v = diffusion.v_target(x0, eps, lam)
    eps_back = diffusion.eps_from_output(v, x_t, lam, "v")
    np.testing.assert_allclose(np.asarray(eps_back), np.asarray(eps), atol=2e-4)
    # the clean image recovered from a perfect v stays accurate even at lambda = -15
    x0_back = diffusion.predict_x0(x_t, lam, eps_back, clip=False)
    np.testing.assert_allclose(np.asarray(x0_back), np.asarray(x0), atol=2e-3)
    assert diffusion.eps_from_output(v, x_t, lam, "eps") is v
    g = 5.0
    lams = jnp.linspace(-15, 15, 61)
    w = np.asarray(diffusion.loss_weight(lams, g, "v"))
    snr = np.exp(np.asarray(lams, np.float64))
    np.testing.assert_allclose(w, (np.minimum(snr, g) + 1) / (snr + 1), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(diffusion.loss_weight(lams, None, "v")), 1.0)
    np.testing.assert_array_equal(np.asarray(diffusion.loss_weight(lams, g, "eps")), np.asarray(diffusion.min_snr_weight(lams, g)))
    with pytest.raises(ValueError, match="unknown prediction"):
        diffusion.loss_weight(lams, g, "x1")


def test_x0_prediction_round_trip_and_weight():
    """An "x0" network's output is the clean image: eps from it and x0 back agree."""
    key = jax.random.key(3)
    x0 = jax.random.uniform(key, (2, 4, 5, 2), minval=-1.0, maxval=1.0)
    eps = jax.random.normal(jax.random.fold_in(key, 1), x0.shape)
    lam = jnp.array([-3.0, 4.0])
    x_t = diffusion.q_sample(x0, lam, eps)
    np.testing.assert_allclose(diffusion.eps_from_output(x0, x_t, lam, "x0"), eps, atol=2e-5)
    np.testing.assert_allclose(diffusion.x0_from_output(x0, x_t, lam, "x0"), x0, atol=0)
    v = diffusion.v_target(x0, eps, lam)
    np.testing.assert_allclose(diffusion.x0_from_output(v, x_t, lam, "v"), x0, atol=2e-5)
    np.testing.assert_allclose(diffusion.x0_from_output(eps, x_t, lam, "eps"), x0, atol=1e-4)
    np.testing.assert_array_equal(diffusion.loss_weight(lam, 5.0, "x0"), np.ones(2))
    clipped = diffusion.x0_from_output(x0 * 3.0, x_t, lam, "x0", clip=True)
    assert float(jnp.max(jnp.abs(clipped))) <= 1.0
