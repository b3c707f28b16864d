"""Training parity with the authors' PyTorch code (tests/fixtures/fastlidar/, README section 2).

One evaluation of the Fast-LiDAR fork's training loss (`GaussianDiffusion.p_loss`) was recorded
with every random draw: x0, the 4x upsampling mask, t and eps, and its intermediates (lambda, the
blended x_t, the network output, the per-sample masked losses, the min-SNR weights, the scalar
loss) and the gradient of every one of the 168 parameters. Fed the same draws, our
`training.diffusion_loss` must reproduce all of them.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import FIXTURES
from lidarup_jax.diffusion import training
from lidarup_jax.r2dm import FASTLIDAR_KEYS, convert_r2dm_checkpoint, r2dm_key_map, weights_from_torch

FORK = FIXTURES / "fastlidar"

# With 8 channels in 8 GroupNorm groups the AdaGN after every level-1 conv1 cancels that conv's
# bias: these gradients are 0 in exact arithmetic and ~1e-8 float noise in the fixture.
ZERO_GRAD_BIASES = tuple(
    f"denoiser.{block}.residual_blocks.{i}.conv1.bias" for block in ("d_block1", "u_block2", "u_block1") for i in (0, 1)
)


def _nhwc(a):
    return jnp.asarray(np.transpose(a, (0, 2, 3, 1)))


@pytest.fixture(scope="module")
def fork():
    return dict(np.load(FORK / "fastlidar_small_train.npz"))


@pytest.fixture(scope="module")
def ours(fork):
    """Our loss, intermediates and gradients for the recorded draws (the raw `weights`)."""
    params = convert_r2dm_checkpoint(str(FORK / "fastlidar_small.pth"), use_ema=False, conditional=True)
    cfg = params.config
    # the faithful defaults are what the fork does
    assert (cfg.diffusion.prediction, cfg.diffusion.weight_mode, cfg.diffusion.min_snr_gamma) == ("eps", "batch_mean", 5.0)
    assert cfg.model.prior == "none" and not cfg.train.ignore_ray_drop
    mask = jnp.asarray(fork["mask"][:, 0].astype(np.float32))  # (B, H, W), 1 = generate
    fn = jax.jit(jax.value_and_grad(training.diffusion_loss, has_aux=True), static_argnums=2)
    (loss, aux), grads = fn(params.weights, params.coords, cfg, _nhwc(fork["x0"]), mask, jnp.asarray(fork["t"]), _nhwc(fork["eps"]))
    return params, float(loss), jax.tree_util.tree_map(np.asarray, aux), jax.tree_util.tree_map(np.asarray, grads)


def test_blend_and_network_output_match_the_fork(fork, ours):
    _, _, aux, _ = ours
    np.testing.assert_allclose(aux["logsnr"], fork["log_snr"], rtol=1e-6)  # measured: exact
    x0 = np.transpose(fork["x0"], (0, 2, 3, 1))
    np.testing.assert_allclose(aux["x_t"], np.transpose(fork["x_t_blended"], (0, 2, 3, 1)), rtol=0, atol=1e-6)  # 2.4e-7
    np.testing.assert_array_equal(aux["x_t"][:, ::4], x0[:, ::4])  # known rows are exactly x0
    assert not np.allclose(aux["x_t"][:, 1::4], x0[:, 1::4])  # generated rows are noised
    np.testing.assert_allclose(aux["output"], np.transpose(fork["net_out"], (0, 2, 3, 1)), rtol=0, atol=1e-4)  # 5.2e-6


def test_masked_losses_weights_and_loss_match_the_fork(fork, ours):
    params, loss, aux, _ = ours
    # the fork reduces in float64 (numpy masks), we in float32: measured 2.5e-8 / 6.0e-8 relative
    np.testing.assert_allclose(aux["per_sample"], fork["loss_per_sample"][:, 0], rtol=1e-6)
    np.testing.assert_allclose(aux["weight"], fork["min_snr_weight"].ravel(), rtol=1e-6)
    assert loss == pytest.approx(float(fork["loss"]), rel=1e-6)
    # the code's quirk: mean(loss) * mean(weight), not mean(loss * weight)
    assert loss != pytest.approx(float(fork["loss_variant_per_sample_weighting"]), rel=1e-3)
    per = dataclasses.replace(params.config, diffusion=dataclasses.replace(params.config.diffusion, weight_mode="per_sample"))
    loss_ps, _ = training.masked_loss(jnp.asarray(aux["output"]), jnp.asarray(aux["target"]), jnp.asarray(aux["loss_mask"]),
                                      jnp.asarray(aux["logsnr"]), per)
    assert float(loss_ps) == pytest.approx(float(fork["loss_variant_per_sample_weighting"]), rel=1e-6)


def _at(tree, path):
    for k in path:
        tree = tree[k]
    return tree


def test_gradients_of_every_parameter_match_the_fork(fork, ours):
    params, _, _, grads = ours
    names = [str(n) for n in fork["grad_names"]]
    kmap = r2dm_key_map(params.config, FASTLIDAR_KEYS)  # torch name -> our path
    assert len(names) == 168 and set(names) == set(kmap)
    ref = weights_from_torch({n: fork["grad/" + n] for n in names}, params.config)  # torch layout -> ours
    assert jax.tree_util.tree_structure(ref) == jax.tree_util.tree_structure(grads)
    total = np.sqrt(sum(np.sum(np.square(g.astype(np.float64))) for g in jax.tree_util.tree_leaves(grads)))
    assert total == pytest.approx(float(fork["grad_total_norm"]), rel=1e-4)  # measured 1.8e-7
    for name in names:
        path = kmap[name][0]
        g, g_ref = _at(grads, path), _at(ref, path)
        if name in ZERO_GRAD_BIASES:
            np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-6, err_msg=name)  # measured 2.8e-8
        else:
            rel = np.linalg.norm(g - g_ref) / np.linalg.norm(g_ref)
            assert rel <= 1e-4, f"{name}: relative gradient error {rel:.2e}"  # measured max 5.0e-6
