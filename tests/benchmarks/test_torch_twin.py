"""The PyTorch twin (benchmarks/torch_twin.py) computes what our network and sampler compute.

Skipped where torch is not installed (it is an optional extra, not in CI)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from benchmarks import torch_twin  # noqa: E402
from lidarup_jax.diffusion import sampling  # noqa: E402
from lidarup_jax.model.config import DiffusionConfig, ImageSpec, ModelConfig, load_config  # noqa: E402
from lidarup_jax.model.denoiser import denoise, init_params  # noqa: E402


def _config(**model):
    base = dict(base_channels=8, channel_multipliers=(1, 2, 2), num_res_blocks=(1, 2, 1),
                attention_levels=(False, False, True), num_groups=4, num_heads=2)
    base.update(model)
    return dataclasses.replace(load_config("c"), name="micro-twin", image=ImageSpec(height=8, width=32),
                               model=ModelConfig(**base))


def _params(config, seed=0):
    return torch_twin.randomized_weights(init_params(config, jax.random.key(seed)), seed)


def _nchw(a):
    return torch.from_numpy(np.ascontiguousarray(np.asarray(a).transpose(0, 3, 1, 2)))


@pytest.mark.parametrize("model", [{}, {"circular_padding": False}, {"prior": "column_fill"}])
def test_denoise_matches_ours(model):
    params = _params(_config(**model))
    cin = params.config.model.input_channels
    x = jax.random.normal(jax.random.key(1), (2, 8, 32, cin), jnp.float32)
    lam = jnp.array([-3.0, 7.5], jnp.float32)
    if cin == 2:
        ours = denoise(params, x, lam)
    else:
        ours = denoise(params, x[..., :2], lam, prior=x[..., 2:])
    twin = torch_twin.twin_from_params(params)
    with torch.no_grad():
        out = twin(_nchw(x), torch.from_numpy(np.array(lam))).numpy().transpose(0, 2, 3, 1)
        out_cl = twin.to(memory_format=torch.channels_last)(
            _nchw(x).contiguous(memory_format=torch.channels_last), torch.from_numpy(np.array(lam))).numpy()
    assert float(np.max(np.abs(ours))) > 0.1  # every layer carries signal
    np.testing.assert_allclose(out, np.asarray(ours), atol=1e-4, rtol=0)
    np.testing.assert_allclose(out_cl.transpose(0, 2, 3, 1), np.asarray(ours), atol=1e-4, rtol=0)


def test_state_dict_layout():
    params = _params(_config())
    sd = torch_twin.state_dict_from_weights(params.weights)
    k = np.asarray(params.weights["down_1"]["down_conv"]["kernel"])  # HWIO
    np.testing.assert_array_equal(sd["down_1.down_conv.weight"].numpy(), k.transpose(3, 2, 0, 1))
    d = np.asarray(params.weights["time_mlp_in"]["kernel"])  # (in, out)
    np.testing.assert_array_equal(sd["time_mlp_in.weight"].numpy(), d.T)
    assert "down_0.res_0.norm1.weight" in sd and "up_1.res_0.skip.weight" in sd


def test_twin_rejects_foreign_weights():
    params = _params(_config())
    other = _params(_config(base_channels=16))
    with pytest.raises((ValueError, RuntimeError)):
        torch_twin.twin_from_params(params.replace(weights=other.weights))


@pytest.mark.parametrize("diff", [DiffusionConfig(), DiffusionConfig(prediction="v", sampler="ddim")])
def test_sampler_matches_ours_with_shared_noise(diff):
    config = dataclasses.replace(_config(), diffusion=diff)
    params = _params(config, seed=3)
    steps, shape = 2, (1, 8, 32, 2)
    rng = np.random.default_rng(0)
    x_known = jnp.asarray(rng.uniform(-1, 1, shape).astype(np.float32))
    mask = jnp.asarray((np.arange(8) % 4 != 0)[None, :, None].repeat(32, axis=2).astype(np.float32))
    noises = rng.standard_normal((steps + 1,) + shape).astype(np.float32)
    ours = sampling.sample_inpaint(params, x_known, mask, None, steps=steps, noises=jnp.asarray(noises))
    twin = torch_twin.twin_from_params(params)
    got = torch_twin.twin_sample_inpaint(twin, _nchw(x_known), torch.from_numpy(np.asarray(mask)), steps=steps,
                                         diffusion=diff, noises=torch.from_numpy(noises.transpose(0, 1, 4, 2, 3).copy()))
    got = got.numpy().transpose(0, 2, 3, 1)
    known = np.asarray(mask)[..., None] < 0.5
    np.testing.assert_array_equal(np.where(known, got, 0), np.where(known, np.asarray(x_known), 0))
    np.testing.assert_allclose(got, np.asarray(ours), atol=1e-3, rtol=0)


def test_sampler_rejects_residual_models():
    params = _params(_config(prior="column_fill"))
    twin = torch_twin.twin_from_params(params)
    with pytest.raises(ValueError, match="twin_sample_inpaint"):
        torch_twin.twin_sample_inpaint(twin, torch.zeros(1, 2, 8, 32), torch.ones(1, 8, 32), steps=1,
                                       diffusion=params.config.diffusion)


def test_train_step_updates_weights_and_ema():
    config = _config()
    params = _params(config)
    twin = torch_twin.twin_from_params(params)
    trainer = torch_twin.TwinTrainer(twin, dataclasses.replace(
        config, train=dataclasses.replace(config.train, learning_rate=1e-3, grad_clip_norm=1.0)))
    images = torch.rand(2, 2, 8, 32) * 2 - 1
    mask = torch.ones(2, 8, 32)
    before = [p.detach().clone() for p in twin.parameters()]
    losses = [float(trainer.step(images, mask)) for _ in range(6)]
    assert all(np.isfinite(losses))
    assert any(not torch.equal(a, b) for a, b in zip(before, twin.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.ema))
