"""Sampler parity with the authors' PyTorch code, replaying its recorded noise.

Fixtures (`tests/fixtures/fastlidar/README.md` §3 and §4): the Fast-LiDAR fork's conditional
sampler (8 and 2 steps) and R2DM's RePaint (4 steps x 2 resamples), every random draw recorded.
Arrays there are NCHW; ours are NHWC. Our f32 network differs from PyTorch's f32 one by about
as much as either differs from float64, and the first step divides by alpha(-15) ~ 5.5e-4, so
the free-running trajectories are compared with tolerances of 2.5x the measured
float64-vs-fixture spread of each step (README guide; our own float64 replay gives the same
spread), and every step is also checked in isolation (teacher-forced) at the ulp level.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.diffusion import schedule as diffusion
from lidarup_jax.diffusion import sampling
from lidarup_jax.model.denoiser import denoise
from lidarup_jax.r2dm import convert_r2dm_checkpoint

from helpers import FIXTURES

FASTLIDAR = FIXTURES / "fastlidar"


def nhwc(a):
    """(..., C, H, W) -> (..., H, W, C)."""
    return np.moveaxis(np.asarray(a), -3, -1)


@pytest.fixture(autouse=True)
def _full_precision():
    with jax.default_matmul_precision("highest"):  # no TF32 on GPUs: this is a float32 parity check
        yield


@pytest.fixture(scope="module")
def fork():
    with np.load(FASTLIDAR / "fastlidar_small_sample.npz") as f:
        return dict(f)  # decompressed once


@pytest.fixture(scope="module")
def fork_params():
    return convert_r2dm_checkpoint(FASTLIDAR / "fastlidar_small.pth", use_ema=True, conditional=True)


@pytest.fixture(scope="module")
def rp():
    with np.load(FASTLIDAR / "r2dm_small_repaint.npz") as f:
        return dict(f)


@pytest.fixture(scope="module")
def rp_params():
    return convert_r2dm_checkpoint(FIXTURES / "r2dm" / "r2dm_small.pth", use_ema=True)


# --------------------------------------------------------------------------------------------
# Conditional sampler (the fork's `conditional_sample`, mode "ddpm")
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("steps", [8, 2])
def test_conditional_time_grid_matches_fork(fork, steps):
    grid = np.asarray(diffusion.logsnr_schedule(diffusion.time_grid(steps)))
    np.testing.assert_array_equal(diffusion.time_grid(steps), fork[f"n{steps}/steps"])
    np.testing.assert_allclose(grid, fork[f"n{steps}/log_snr_grid"], rtol=0, atol=2.5e-7)  # tan/log: 1 ulp


def test_conditional_network_and_steps_teacher_forced(fork, fork_params):
    """Each of the 10 recorded steps in isolation: network output, clamped x0_hat, ancestral step."""
    pre = [f"n{n}/" for n in (8, 2)]
    net_in = np.concatenate([nhwc(fork[p + "net_in"]) for p in pre])  # (10, B, H, W, C)
    cond = np.concatenate([fork[p + "net_cond"] for p in pre])
    eps = np.asarray(jax.jit(denoise)(fork_params, jnp.asarray(net_in.reshape((-1,) + net_in.shape[2:])), jnp.asarray(cond.reshape(-1))))
    want = np.concatenate([nhwc(fork[p + "eps_hat"]) for p in pre])
    err = np.abs(eps.reshape(want.shape) - want).max()
    assert err <= 1e-4, f"network output max |diff| {err}"  # measured 7.9e-6

    for p in pre:
        for k in range(fork[p + "net_cond"].shape[0]):
            lt, ls = fork[p + "log_snr_t"][k], fork[p + "log_snr_s"][k]
            x_t, eps_k = nhwc(fork[p + "net_in"][k]), nhwc(fork[p + "eps_hat"][k])
            x0 = np.asarray(diffusion.predict_x0(x_t, lt, eps_k, clip=True))
            np.testing.assert_allclose(x0, nhwc(fork[p + "x0_hat_clamped"][k]), rtol=0, atol=1e-6)
            x_s = np.asarray(diffusion.ancestral_step(x_t, eps_k, lt, ls, nhwc(fork[p + "noise_steps"][k])))
            err = np.abs(x_s - nhwc(fork[p + "x_s_unblended"][k])).max()
            assert err <= 2e-6, f"{p} step {k}: ancestral step max |diff| {err}"  # measured 4.8e-7


# 2.5x the float64-vs-fixture spread of each step, the last capped at the required 2e-4 / 1e-3
STEP_TOL = {
    8: [7.9e-4, 3.6e-4, 2.4e-4, 3.0e-4, 3.5e-4, 1.9e-4, 2.1e-4, 2e-4],
    2: [2.8e-3, 1e-3],
}


@pytest.mark.parametrize("steps", [8, 2])
def test_conditional_sampler_replays_the_fork(fork, fork_params, steps):
    """Free-running with the recorded draws: every step, the raw output and the clamped one."""
    pre = f"n{steps}/"
    x_known, mask = jnp.asarray(nhwc(fork["x_known"])), jnp.asarray(fork["mask"][:, 0])
    noises = jnp.asarray(np.concatenate([nhwc(fork[pre + "noise_init"])[None], nhwc(fork[pre + "noise_steps"])]))
    assert fork_params.config.diffusion.clamp_output  # the default, as inpaint_and_save.py
    out, traj = sampling.sample_inpaint(fork_params, x_known, mask, None, steps=steps, noises=noises, return_trajectory=True)
    out, traj = np.asarray(out), np.asarray(traj)
    want = nhwc(fork[pre + "x_after_step"])
    assert traj.shape == want.shape
    # At the first step x0_hat = (x - sigma eps_hat) / alpha with alpha = 5.5e-4: on the 11 of
    # 32,768 pixels that the clamp does not catch there, float32 rounding of the network output
    # (~1e-6; PyTorch's own float32 run is 1.1e-3 off exact arithmetic at that step) is
    # multiplied by sigma / alpha = 1,800, scaled by the step's alpha_s and carried on.
    # Those pixels get that bound; every other pixel the limits above.
    amplified = np.abs(nhwc(fork[pre + "x0_hat_clamped"][0])) < 1.0
    assert 0 < amplified.sum() <= 16
    (a_t, s_t), (a_s, _) = (diffusion.alpha_sigma(fork[pre + key][0, 0]) for key in ("log_snr_t", "log_snr_s"))
    spread = 2e-6 * float(s_t / a_t * a_s)  # 2 steps: 2.6e-3 (lands at lambda = 0); 8 steps: 7.1e-4

    def errors(ours, theirs, tol):
        d = np.abs(ours - theirs)
        return float(d[~amplified].max()), float(d[amplified].max()), tol

    errs = [errors(traj[k], want[k], STEP_TOL[steps][k]) for k in range(steps)]
    assert all(e <= tol and a <= max(tol, spread) for e, a, tol in errs), errs
    # the trajectory ends with the raw output (before the clamp), which leaves [-1, 1] here
    e, a, tol = errors(traj[-1], nhwc(fork[pre + "output"]), STEP_TOL[steps][-1])
    assert e <= tol and a <= max(tol, spread), (e, a)  # measured (jax 0.10 / 0.12): 3.4e-5 / 6.1e-5 (8 steps); other pixels 2.1e-5 / 4.9e-5 and amplified ones 6.3e-4 / 1.4e-3 (2 steps)
    assert np.abs(traj[-1]).max() > 1.0 >= np.abs(out).max()
    e, a, tol = errors(out, nhwc(fork[pre + "output_clamped"]), STEP_TOL[steps][-1])
    assert e <= tol and a <= max(tol, spread), (e, a)
    known = np.asarray(mask) == 0
    np.testing.assert_array_equal(out[known], np.asarray(x_known)[known])


# --------------------------------------------------------------------------------------------
# RePaint (R2DM HEAD's `repaint`, 4 steps x 2 resamples, jump 1)
# --------------------------------------------------------------------------------------------


def r2dm_transitions(steps: int, resamples: int):
    """R2DM's `repaint` loop (jump 1) written out: the (t_from, t_to) of every transition."""
    grid = np.linspace(1.0, 0.0, steps + 1, dtype=np.float32)
    out = []
    for i in range(steps):
        for j in range(resamples):
            out.append((grid[i], grid[i + 1]))  # reverse step
            if i == steps - 1 or j == resamples - 1:
                break
            out.append((grid[i + 1], grid[i]))  # re-noise back up
    return np.asarray(out, np.float32).T


@pytest.mark.parametrize("steps, resamples, calls", [(4, 2, 7), (32, 10, 311)])
def test_repaint_schedule_is_r2dm_loop(steps, resamples, calls):
    t_from, t_to = sampling.repaint_schedule(steps, resamples, 1)
    want_from, want_to = r2dm_transitions(steps, resamples)
    np.testing.assert_array_equal(t_from, want_from)
    np.testing.assert_array_equal(t_to, want_to)
    assert int(np.sum(t_to < t_from)) == calls == (steps - 1) * resamples + 1
    step_index, known_index = sampling.repaint_draw_index(steps, resamples, 1)
    used = np.concatenate([[0], step_index, known_index[known_index >= 0]])
    np.testing.assert_array_equal(np.sort(used), np.arange(1 + 2 * calls + int(np.sum(t_to > t_from))))


def test_repaint_draw_order_is_r2dm(rp):
    step_index, known_index = sampling.repaint_draw_index(4, 2, 1)
    t_from, t_to = sampling.repaint_schedule(4, 2, 1)
    down = t_to < t_from
    tags = rp["noise_tags"]
    assert len(tags) == 18 and tags[0] == "init"
    assert set(tags[step_index[down]]) == {"reverse_step"} and set(tags[step_index[~down]]) == {"renoise_forward"}
    assert set(tags[known_index[down]]) == {"known_noising"} and np.all(known_index[~down] == -1)


def test_repaint_network_and_steps_teacher_forced(rp, rp_params):
    eps = np.asarray(jax.jit(denoise)(rp_params, jnp.asarray(nhwc(rp["net_in"])[:, 0]), jnp.asarray(rp["net_cond"][:, 0])))
    err = np.abs(eps - nhwc(rp["eps_hat"])[:, 0]).max()
    assert err <= 1e-4, f"network output max |diff| {err}"  # measured 2.8e-5 (PyTorch f32 vs f64: 1.7e-5)

    lam = rp["log_snr_grid"]
    noises, after = nhwc(rp["noises"]), nhwc(rp["return_all"])[1:]
    x_in, generate = nhwc(rp["x_in"]), nhwc(rp["mask_known"]) == 0
    step_index, known_index = sampling.repaint_draw_index(4, 2, 1)
    t_from, t_to = sampling.repaint_schedule(4, 2, 1)
    down = np.nonzero(t_to < t_from)[0]
    for k, (i, _) in enumerate(rp["eval_outer_resample_ij"]):
        x_t, eps_k, tr = nhwc(rp["net_in"][k]), nhwc(rp["eps_hat"][k]), down[k]
        x_u = diffusion.ancestral_step(x_t, eps_k, lam[i], lam[i + 1], noises[step_index[tr]])
        x_s = np.where(generate, x_u, diffusion.q_sample(x_in, lam[i + 1], noises[known_index[tr]]))
        err = np.abs(x_s - after[k]).max()
        assert err <= 2e-6, f"sub-step {k}: max |diff| {err}"  # measured 4.8e-7
        if tr + 1 < len(t_from) and t_to[tr + 1] > t_from[tr + 1]:  # re-noise to the next call's input
            x_up = diffusion.q_sample_from(after[k], lam[i + 1], lam[i], noises[step_index[tr + 1]])
            np.testing.assert_allclose(np.asarray(x_up), nhwc(rp["net_in"][k + 1]), rtol=0, atol=2e-6)


# 2.5x the float64-vs-fixture spread of each sub-step (7.0e-4, 3.2e-4, 5.0e-4, 2.9e-4, 3.8e-4, 3.8e-4, 7.8e-5)
REPAINT_TOL = [1.8e-3, 8e-4, 1.3e-3, 7.5e-4, 9.5e-4, 9.5e-4, 2e-4]


def test_repaint_replays_r2dm(rp, rp_params):
    """R2DM's behaviour (known pixels noised to the last level, exact_known=False) with its
    draws: every sub-step (`return_all`), the raw output and the clamped one."""
    x_in = jnp.asarray(nhwc(rp["x_in"]))
    mask = jnp.asarray(1.0 - rp["mask_known"][:, 0])  # ours: 1 = generate
    out, traj = sampling.sample_repaint(
        rp_params, x_in, mask, None, steps=4, resamples=2, jump=1, noises=jnp.asarray(nhwc(rp["noises"])),
        exact_known=False, return_trajectory=True,
    )
    out = np.asarray(out)
    t_from, t_to = sampling.repaint_schedule(4, 2, 1)
    traj = np.asarray(traj)[t_to < t_from]
    want = nhwc(rp["return_all"])[1:]
    # As for the conditional sampler: at the first call alpha = 5.5e-4, and on the few pixels whose
    # x0_hat = (x - sigma eps_hat) / alpha the clamp does not catch, float32 rounding of the
    # network output (a few 1e-6 at one pixel; this network's outputs agree with PyTorch's to
    # 2.8e-5 at the worst pixel) is multiplied by sigma / alpha = 1,808 and by alpha_s = 0.38.
    # Measured on one host: one such pixel at 2.2e-3, every other pixel <= 1.1e-4 after step 1.
    lam = rp["log_snr_grid"]
    (a_t, s_t), (a_s, _) = diffusion.alpha_sigma(lam[0]), diffusion.alpha_sigma(lam[1])
    x0_first = (nhwc(rp["net_in"][0]) - float(s_t) * nhwc(rp["eps_hat"][0])) / float(a_t)
    amplified = np.abs(x0_first) < 1.0
    assert 0 < amplified.sum() <= 64
    spread = 4e-6 * float(s_t / a_t * a_s)  # 2.8e-3

    def errors(k):
        d = np.abs(traj[k] - want[k])
        return float(d[~amplified].max()), float(d[amplified].max())

    errs = [errors(k) for k in range(7)]
    assert all(e <= tol and a <= max(tol, spread) for (e, a), tol in zip(errs, REPAINT_TOL)), errs
    assert np.abs(traj[-1] - nhwc(rp["output"])).max() <= 2e-4  # measured 9.6e-5
    assert np.abs(out - nhwc(rp["output_clamped"])).max() <= 2e-4
    # R2DM's known pixels are ~2e-3 off the input (our default, exact_known=True, returns them
    # exactly: tests/test_sampling.py)
    known = np.asarray(mask) == 0
    assert 1e-4 < np.abs(out[known] - np.asarray(x_in)[known]).max() < 5e-3
