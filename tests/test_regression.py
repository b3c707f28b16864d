"""The one-pass regression upsampler: residual over fill, validity head, loss, train step, predict."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FIXTURES

from lidarup_jax import regression as R
from lidarup_jax.data.sources import BinDirectorySource
from lidarup_jax.evaluation import EvalSettings, evaluate
from lidarup_jax.model.checkpoint import default_checkpoint_path, restore_params
from lidarup_jax.model.config import ImageSpec, ModelConfig, load_config
from lidarup_jax.model.denoiser import init_params
from lidarup_jax.diffusion.prior import column_fill

SPEC = ImageSpec(height=8, width=32)
SETTINGS = R.RegressionSettings(crop_width=16, batch_size=2)


def _config():
    base = load_config("tiny")
    model = ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1, attention_levels=(False, False),
                        num_groups=4, num_heads=2, prior="column_fill")  # fmt: skip
    cfg = dataclasses.replace(base, image=SPEC, model=model, train=dataclasses.replace(base.train, crop_width=None))
    return R.regression_config(cfg, learning_rate=1e-2, warmup_steps=1, total_steps=20, ema_start=0, ema_decay=0.5)


CONFIG = _config()


def _images(n=2, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.uniform(-0.6, 0.9, (n, SPEC.height, SPEC.width, 2)).astype(np.float32)
    img[rng.random(img.shape[:3]) < 0.15] = -1.0  # ray drop
    return jnp.asarray(img)


def _bump_out_conv(weights, value):
    def f(path, leaf):
        names = [str(getattr(p, "key", p)) for p in path]
        return leaf.at[2].set(value) if "out_conv" in names and names[-1] == "bias" else leaf  # the validity logit

    return jax.tree_util.tree_map_with_path(f, weights)


def test_untrained_model_is_fill_and_keeps_known_rows():
    params = init_params(CONFIG, jax.random.key(0))
    gt = _images()
    sparse = gt[:, ::4]
    out = R.predict(params, sparse, 4)
    mask = jnp.broadcast_to(R.row_mask(SPEC.height, 4)[None, :, None], gt.shape[:3])
    fill = column_fill(jnp.where(mask[..., None] > 0, -1.0, gt), mask, SPEC)
    np.testing.assert_allclose(np.asarray(out), np.asarray(fill), atol=1e-6)  # float rounding of the fused jit only
    np.testing.assert_array_equal(np.asarray(out[:, ::4]), np.asarray(sparse))
    np.testing.assert_array_equal(np.asarray(R.predict(params, sparse[0], 4)), np.asarray(out[0]))
    # other ratios (HDL-32E / VLP-32C in sparse mode are x2): the default settings follow the ratio
    assert R.RegressionSettings(ratio=2).row_offsets == (0, 1)
    out2 = R.predict(params, gt[:, ::2], 2)
    mask2 = jnp.broadcast_to(R.row_mask(SPEC.height, 2)[None, :, None], gt.shape[:3])
    fill2 = column_fill(jnp.where(mask2[..., None] > 0, -1.0, gt), mask2, SPEC)
    np.testing.assert_allclose(np.asarray(out2), np.asarray(fill2), atol=1e-6)


def test_row_offset_and_drop_threshold():
    params = init_params(CONFIG, jax.random.key(0))
    gt = _images()
    out = R.predict(params, gt[:, 2::4], 4, offset=2)
    np.testing.assert_array_equal(np.asarray(out[:, 2::4]), np.asarray(gt[:, 2::4]))
    # a validity logit pushed far down makes every generated pixel "no return" at threshold 0.5, none at 0
    low = params.replace_weights(_bump_out_conv(params.weights, -50.0))
    dropped = R.predict(low, gt[:, ::4], 4)
    kept = R.predict(low, gt[:, ::4], 4, settings=R.RegressionSettings(drop_threshold=0.0))
    gen = np.asarray(R.row_mask(SPEC.height, 4)) > 0
    assert np.all(np.asarray(dropped)[:, gen] == -1.0)
    assert np.mean(np.asarray(kept)[:, gen] == -1.0) < 0.5
    # both readings from one pass equal the two single-threshold predictions
    dense = jnp.where(jnp.asarray(gen)[None, :, None, None], -1.0, gt)
    mask = jnp.broadcast_to(R.row_mask(SPEC.height, 4)[None, :, None], gt.shape[:3])
    pair = R.predict_readings(low, dense, mask, (0.5, 0.0))
    np.testing.assert_array_equal(np.asarray(pair[0]), np.asarray(dropped))
    np.testing.assert_array_equal(np.asarray(pair[1]), np.asarray(kept))
    with pytest.raises(ValueError, match="predict_readings: thresholds"):
        R.predict_readings(low, dense, mask, (1.5,))


def test_loss_parts_at_init_are_fills_errors():
    params = init_params(CONFIG, jax.random.key(1))
    gt = _images()
    mask = jnp.broadcast_to(R.row_mask(SPEC.height, 4, jnp.array([1, 3]))[:, :, None], gt.shape[:3])
    loss, aux = R.regression_loss(params.weights, params.coords, CONFIG, gt, mask, SETTINGS)
    fill = column_fill(gt, mask, SPEC)
    metres = lambda v: (SPEC.max_depth + 1.0) ** ((v + 1.0) / 2) - 1.0  # noqa: E731
    w = np.asarray(mask) * (np.asarray(gt[..., 0]) > -0.99)
    want = (np.abs(metres(np.asarray(fill[..., 0])) - metres(np.asarray(gt[..., 0]))) * w).sum() / w.sum()
    np.testing.assert_allclose(float(aux["depth_mae_m"]), want, rtol=1e-4)
    np.testing.assert_allclose(float(aux["depth"]), want / SETTINGS.depth_scale_m, rtol=1e-4)
    assert np.isfinite(float(loss)) and float(aux["validity"]) > 0
    log_loss = R.regression_loss(params.weights, params.coords, CONFIG, gt, mask, dataclasses.replace(SETTINGS, depth_loss="log"))[1]
    assert float(log_loss["depth"]) < float(aux["depth"])


def test_draw_batch_masks_the_offsets_rows():
    imgs = _images(4)
    batch, coords, mask = R.draw_batch(jax.random.key(3), imgs, jnp.zeros((SPEC.height, SPEC.width, 2)), SETTINGS)
    assert batch.shape == (2, SPEC.height, 16, 2) and coords.shape == (SPEC.height, 16, 2)
    for m in np.asarray(mask):
        known = np.flatnonzero(m[:, 0] == 0)
        assert len(known) == 2 and known[1] - known[0] == 4 and np.all(m == m[:, :1])


def test_train_step_is_deterministic_and_learns():
    imgs = _images(3, seed=5)
    a = R.init_regression_state(CONFIG, jax.random.key(0))
    b = R.init_regression_state(CONFIG, jax.random.key(0))
    losses = []
    for _ in range(12):
        a, aux = R.regression_train_step(a, imgs, SETTINGS)
        losses.append(float(aux["loss"]))
    for _ in range(12):
        b, _ = R.regression_train_step(b, imgs, SETTINGS)
    assert int(a.step) == 12
    for x, y in zip(jax.tree_util.tree_leaves(a.weights), jax.tree_util.tree_leaves(b.weights)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert np.mean(losses[-3:]) < np.mean(losses[:3])


def test_bad_inputs_are_refused():
    diffusion = init_params(dataclasses.replace(CONFIG, model=dataclasses.replace(CONFIG.model, data_channels=2)), jax.random.key(0))
    with pytest.raises(ValueError, match="predict_dense: params is not a regression model"):
        R.predict(diffusion, _images(1)[:, ::4], 4)
    params = init_params(CONFIG, jax.random.key(0))
    with pytest.raises(ValueError, match="predict: 4 rows x 4 = 16x32, the model's image is 8x32"):
        R.predict(params, _images(1)[:, ::2], 4)
    with pytest.raises(ValueError, match="predict: need a positive integer ratio and 0 <= offset < ratio"):
        R.predict(params, _images(1)[:, ::4], 4, offset=4)
    with pytest.raises(ValueError, match="RegressionSettings: row_offsets"):
        R.RegressionSettings(row_offsets=(4,))
    with pytest.raises(ValueError, match="RegressionSettings: unknown depth_loss"):
        R.RegressionSettings(depth_loss="l2")
    with pytest.raises(ValueError, match="init_regression_state"):
        R.init_regression_state(load_config("tiny"), jax.random.key(0))


def test_shipped_regression_model_beats_fill_on_an_unseen_place():
    """The shipped one-pass model (trained on the split's train scenes only) against `fill` on
    SemanticKITTI 000720, a validation-part scan of another place, at 4x under both protocols."""
    params = restore_params(default_checkpoint_path(model="regression"))
    assert R.is_regression_model(params)
    source = BinDirectorySource(FIXTURES / "lidar" / "semantickitti_hdl64e", params.config.image)
    settings = EvalSettings(ratio=4, methods=("fill", "regress"), steps=(1,), point_metrics=False, example_scans=0)
    res = evaluate(source, settings, spec=params.config.image, models={"regress": params}, progress=False).results
    m = res["methods"]
    assert m["regress/keep"]["masked"]["depth_mae_m"] < m["fill"]["masked"]["depth_mae_m"]
    assert m["regress"]["seed"]["depth_mae_m"] < 0.95 * m["fill"]["seed"]["depth_mae_m"]
    assert m["regress"]["seed"]["reflectance_mae"] < m["fill"]["seed"]["reflectance_mae"]
