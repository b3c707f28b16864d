"""R2DM checkpoint import: parity with R2DM's own output, key/shape mapping, refusals."""

import json
import os
import pickle
import re
import sys
import zipfile
from pathlib import Path

import jax
import numpy as np
import pytest

from lidarup_jax import r2dm as ri
from lidarup_jax.model.config import load_config
from lidarup_jax.model.denoiser import denoise
from lidarup_jax.model.params import count_parameters
from lidarup_jax.geometry.projection import ray_angles

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "r2dm"
CKPT = FIX / "r2dm_small.pth"


@pytest.fixture(scope="module")
def ckpt():
    c = ri.read_r2dm_checkpoint(CKPT)
    yield c
    c.close()


@pytest.fixture(scope="module")
def ema_params():
    return ri.convert_r2dm_checkpoint(CKPT)


@pytest.fixture(scope="module")
def io_arrays():
    d = np.load(FIX / "r2dm_small_io.npz")
    return d["x_nchw"].transpose(0, 2, 3, 1), d["log_snr"], d["eps_nchw"].transpose(0, 2, 3, 1)


@pytest.fixture(scope="module")
def jdenoise():
    return jax.jit(denoise)


def test_reads_checkpoint_without_torch(ckpt):
    assert ckpt.global_step == 12345
    assert ckpt.cfg["model"]["base_channels"] == 8
    assert len(ckpt.weights) == len(ckpt.ema_weights) == 268
    t = ckpt.weights["model.in_conv.weight"]
    assert t.shape == (8, 34, 3, 3) and t.numpy().dtype == np.float32
    assert "torch" not in {m.split(".")[0] for m in list(sys.modules)}


def test_converted_config_and_coords(ema_params, ckpt):
    cfg = ema_params.config
    m = cfg.model
    assert (m.base_channels, m.channel_multipliers, m.num_res_blocks) == (8, (1, 2, 4, 8), 3)
    assert m.attention_levels == (False, False, False, True) and m.num_heads == 8 and m.num_groups == 8
    assert (cfg.image.height, cfg.image.width) == (64, 1024)
    assert count_parameters(ema_params) == 492_066
    # ModelParams.coords is the checkpoint's own table, (H, W, 2)
    want = ckpt.weights["model.coords"].numpy()[0].transpose(1, 2, 0)
    np.testing.assert_array_equal(np.asarray(ema_params.coords), want)


def test_parity_with_r2dm_ema(ema_params, io_arrays, jdenoise):
    x, lam, eps_ref = io_arrays
    eps = np.asarray(jdenoise(ema_params, x, lam))
    err = np.abs(eps - eps_ref).max()
    assert err <= 1e-4, f"max abs error {err}"


def test_weights_and_ema_differ(ema_params, io_arrays, jdenoise):
    raw = ri.convert_r2dm_checkpoint(CKPT, use_ema=False)
    a = np.asarray(raw.weights["in_conv"]["kernel"])
    b = np.asarray(ema_params.weights["in_conv"]["kernel"])
    assert a.shape == b.shape and not np.array_equal(a, b)
    x, lam, eps_ref = io_arrays
    eps = np.asarray(jdenoise(raw, x, lam))  # same config: no recompilation
    assert np.abs(eps - eps_ref).max() > 1e-3  # the reference was made with ema_weights


def test_config_h_keys_map_one_to_one():
    """Every key and shape of R2DM config H maps onto init_params(load_config("c"))."""
    ref = json.loads((FIX / "r2dm_config_h_keys.json").read_text())
    shapes = {k: tuple(v) for k, v in ref["state_dict"].items()}
    cfg = load_config("c")
    kmap = ri.r2dm_key_map(cfg)
    buffers = ri.r2dm_buffer_shapes(cfg)
    assert set(shapes) == set(kmap) | set(buffers) | {"_dummy"}
    for key, (_, shape) in kmap.items():
        assert shapes[key] == shape, key
    for key, accepted in buffers.items():
        assert shapes[key] in accepted, key
    assert sum(int(np.prod(s)) for _, s in kmap.values()) == ref["params"] == 31_099_650

    # a synthetic config-H state dict converts to exactly config "c"'s network
    rng = np.random.default_rng(0)
    sd = {k: rng.standard_normal(s).astype(np.float32) * 0.01 for k, s in shapes.items()}
    sd["model.coords"] = ray_angles(cfg.image).transpose(2, 0, 1)[None]
    _fill_buffers(sd, cfg)
    got = ri.config_from_r2dm(ref["cfg"], sd, "config-h")
    assert got.model == cfg.model and got.image == cfg.image
    weights, coords = ri.weights_from_state_dict(sd, got, "config-h")
    assert coords.shape == (64, 1024, 2)
    w = weights["down_3"]["attn"]["qkv"]["kernel"]
    np.testing.assert_array_equal(w, sd["model.d_block4.self_attn_block.attn.in_proj_weight"].T)
    k = weights["up_0"]["res_0"]["conv1"]["kernel"]
    np.testing.assert_array_equal(k, sd["model.u_block1.residual_blocks.0.conv1.weight"].transpose(2, 3, 1, 0))


def _fill_buffers(sd, cfg):
    lh, lw = 6, 10
    freqs = np.zeros((lh + lw, 2, 1, 1), np.float32)
    freqs[:lh, 0, 0, 0] = 2.0 ** np.arange(lh)
    freqs[lh:, 1, 0, 0] = 2.0 ** np.arange(lw)
    sd["model.coords_encoding.freqs"] = freqs
    sd["model.coords_encoding.phase"] = np.zeros(lh + lw, np.float32)
    for k in sd:
        if k.endswith(".scale"):
            sd[k] = np.float32(1 / np.sqrt(2)) * np.ones(sd[k].shape, np.float32)
        elif k.endswith("downsample.1.kernel"):
            sd[k] = np.array([1, 3, 3, 1], np.float32) / 8
        elif k.endswith("upsample.0.kernel"):
            sd[k] = np.array([1, 3, 3, 1], np.float32) / 4


# --------------------------------------------------------------------------- refusals
@pytest.fixture()
def sd_and_cfg(ckpt):
    return dict(ckpt.ema_weights), ckpt.cfg


def _convert(sd, cfg):
    config = ri.config_from_r2dm(cfg, sd, "ckpt")
    return ri.weights_from_state_dict(sd, config, "ckpt")


def test_missing_key_is_named(sd_and_cfg):
    sd, cfg = sd_and_cfg
    del sd["model.u_block2.residual_blocks.1.conv2.bias"]
    with pytest.raises(ValueError, match=r"missing key 'model\.u_block2\.residual_blocks\.1\.conv2\.bias'"):
        _convert(sd, cfg)


def test_unexpected_key_is_named(sd_and_cfg):
    sd, cfg = sd_and_cfg
    sd["model.extra_head.weight"] = np.zeros(3, np.float32)
    with pytest.raises(ValueError, match=r"unexpected key 'model\.extra_head\.weight'"):
        _convert(sd, cfg)


def test_wrong_shape_is_named(sd_and_cfg):
    sd, cfg = sd_and_cfg
    sd["model.d_block3.residual_blocks.0.conv2.weight"] = np.zeros((32, 32, 3, 1), np.float32)
    with pytest.raises(ValueError, match=r"'model\.d_block3\.residual_blocks\.0\.conv2\.weight' has shape \(32, 32, 3, 1\), expected \(32, 32, 3, 3\)"):
        _convert(sd, cfg)


def test_unsupported_buffers_and_options(sd_and_cfg):
    sd, cfg = sd_and_cfg
    bad = dict(sd, **{"model.d_block2.downsample.1.kernel": np.array([1, 1, 1, 1], np.float32) / 4})
    with pytest.raises(ValueError, match=r"unsupported architecture: key 'model\.d_block2\.downsample\.1\.kernel'"):
        _convert(bad, cfg)
    bad = dict(sd, **{"model.u_block1.residual_blocks.2.scale": np.ones(1, np.float32)})
    with pytest.raises(ValueError, match=r"u_block1\.residual_blocks\.2\.scale"):
        _convert(bad, cfg)
    for section, key, value, pattern in [
        ("model", "coords_encoding", "spherical_harmonics", "coords_encoding"),
        ("model", "architecture", "refinenet", "architecture"),
        ("model", "base_channels", 16, r"cfg\.model\.base_channels=16 disagrees"),
        ("model", "num_residual_blocks", [3, 3, 2, 3], "num_residual_blocks"),
        ("diffusion", "timestep_type", "discrete", "timestep_type"),
        ("data", "depth_format", "inverse_depth", "depth_format"),
    ]:
        bad_cfg = {**cfg, section: {**cfg[section], key: value}}
        with pytest.raises(ValueError, match=pattern):
            _convert(sd, bad_cfg)


def _rezip(tmp_path, name, drop=None, replace=None):
    out = tmp_path / name
    with zipfile.ZipFile(CKPT) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            if drop and info.filename.endswith(drop):
                continue
            data = src.read(info.filename)
            if replace and info.filename.endswith(replace[0]):
                data = replace[1]
            dst.writestr(info, data)
    return out


def test_corrupt_archives_are_refused(tmp_path):
    # a missing tensor storage (data/1: the raw weights' coords): named when that tensor is
    # needed; storages are read lazily, so the EMA weights still convert
    path = _rezip(tmp_path, "missing.pth", drop="r2dm_small/data/1")
    opened = ri.read_r2dm_checkpoint(path)
    assert opened.weights["model.coords"].storage.key == "1"
    opened.close()
    with pytest.raises(ValueError, match=r"data/1' is missing"):
        ri.convert_r2dm_checkpoint(path, use_ema=False)
    ri.convert_r2dm_checkpoint(path, use_ema=True)
    # a pickle that reaches for an arbitrary global is refused before anything runs
    evil = pickle.dumps({"cfg": os.system}, protocol=2)
    path = _rezip(tmp_path, "evil.pth", replace=("data.pkl", evil))
    with pytest.raises(ValueError, match=r"refusing to load global (posix|nt)\.system"):
        ri.read_r2dm_checkpoint(path)
    # not a zip at all
    path = tmp_path / "junk.pth"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a zip archive"):
        ri.read_r2dm_checkpoint(path)
    with pytest.raises(ValueError, match="no such checkpoint"):
        ri.read_r2dm_checkpoint(tmp_path / "absent.pth")


def test_main_saves_a_restorable_checkpoint(tmp_path, ema_params, capsys):
    from lidarup_jax.model.checkpoint import read_meta, restore_params

    out = tmp_path / "converted"
    assert ri.main([str(CKPT), str(out)]) == 0
    assert "492,066 parameters" in capsys.readouterr().out
    restored = restore_params(out)
    assert restored.config == ema_params.config
    np.testing.assert_array_equal(np.asarray(restored.coords), np.asarray(ema_params.coords))
    for a, b in zip(jax.tree_util.tree_leaves(restored.weights), jax.tree_util.tree_leaves(ema_params.weights)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert read_meta(out)["step"] == 12345
    # --weights picks the raw weights; errors exit 2 with the reason
    assert ri.main([str(CKPT), str(tmp_path / "raw"), "--weights"]) == 0
    raw = restore_params(tmp_path / "raw")
    assert not np.array_equal(np.asarray(raw.weights["out_conv"]["kernel"]), np.asarray(ema_params.weights["out_conv"]["kernel"]))
    bad = tmp_path / "junk.pth"
    bad.write_bytes(b"junk")
    assert ri.main([str(bad), str(tmp_path / "x")]) == 2
    assert "not a zip archive" in capsys.readouterr().err


def test_converted_unconditional_checkpoint_runs_repaint(tmp_path):
    """An R2DM (unconditional) checkpoint converts to an 'r2dm'-style config and runs RePaint."""
    import jax

    from lidarup_jax.diffusion import sampling
    from lidarup_jax.model.checkpoint import restore_params
    from lidarup_jax.r2dm import main

    assert main([str(FIX / "r2dm_small.pth"), str(tmp_path / "conv")]) == 0
    params = restore_params(tmp_path / "conv")
    assert params.config.masks.unconditional
    rng = np.random.default_rng(0)
    sparse = rng.uniform(-1, 1, (1, 16, 1024, 2)).astype(np.float32)
    out = np.asarray(sampling.repaint(params, sparse, steps=2, resamples=2, key=jax.random.key(0)))
    assert out.shape == (1, 64, 1024, 2) and np.all(np.isfinite(out))
    np.testing.assert_array_equal(out[:, ::4], sparse)


# --------------------------------------------------------------------------- Fast-LiDAR fork
FAST = Path(__file__).resolve().parents[1] / "fixtures" / "fastlidar"
FAST_CKPT = FAST / "fastlidar_small.pth"


@pytest.fixture(scope="module")
def fast_ema():
    return ri.convert_r2dm_checkpoint(FAST_CKPT)


def _nhwc(a):
    return np.asarray(a).transpose(0, 2, 3, 1)


def test_fastlidar_checkpoint_is_detected_as_conditional(fast_ema):
    """The fork's flat cfg and denoiser.* keys are recognised; the model is conditional (4x)."""
    opened = ri.read_r2dm_checkpoint(FAST_CKPT)
    try:
        assert opened.format == "fastlidar" and opened.global_step == 10000
        coords = opened.weights["denoiser.coords"].numpy()[0].transpose(1, 2, 0)
    finally:
        opened.close()
    cfg = fast_ema.config
    m = cfg.model
    assert (cfg.image.height, cfg.image.width) == (32, 256)  # from cfg["resolution"]
    assert (m.base_channels, m.channel_multipliers, m.num_res_blocks, m.num_heads) == (8, (1, 2, 4, 8), 2, 4)
    assert not cfg.masks.unconditional and cfg.masks.families == ("upsample",) and cfg.masks.upsample_factors == (4,)
    assert cfg.train.batch_size == 2 and cfg.train.ema_decay == 0.995
    assert count_parameters(fast_ema) == 355_490
    np.testing.assert_array_equal(np.asarray(fast_ema.coords), coords)
    assert ri.read_r2dm_checkpoint(CKPT).format == "r2dm"


def test_fastlidar_ema_network_matches_every_sampling_step(fast_ema, jdenoise):
    """ema_weights: each of the 8 (and 2) network calls of the fork's conditional sampler."""
    d = np.load(FAST / "fastlidar_small_sample.npz")
    worst = 0.0
    for run in ("n8", "n2"):
        for x, lam, ref in zip(d[f"{run}/net_in"], d[f"{run}/net_cond"], d[f"{run}/eps_hat"]):
            eps = np.asarray(jdenoise(fast_ema, _nhwc(x), lam))
            worst = max(worst, float(np.abs(eps - _nhwc(ref)).max()))
    assert worst <= 1e-4, f"max abs error {worst}"


def test_fastlidar_training_weights_match_the_loss_evaluation(jdenoise):
    """weights (use_ema=False): the network output of the recorded training-loss evaluation."""
    raw = ri.convert_r2dm_checkpoint(FAST_CKPT, use_ema=False)
    t = np.load(FAST / "fastlidar_small_train.npz")
    out = np.asarray(jdenoise(raw, _nhwc(t["x_t_blended"]), t["net_cond"]))
    err = np.abs(out - _nhwc(t["net_out"])).max()
    assert err <= 1e-4, f"max abs error {err}"
    assert np.abs(out - _nhwc(t["eps"])).max() > 0.1  # a real comparison: not the target itself


def test_torch_named_gradients_map_onto_our_weight_tree(fast_ema):
    """weights_from_torch maps the fixture's 168 recorded gradients (grad/denoiser.*) onto our
    pytree with the same transposes as the weights; weights_to_torch inverts it exactly."""
    t = np.load(FAST / "fastlidar_small_train.npz")
    grads = {k[len("grad/"):]: t[k] for k in t.files if k.startswith("grad/")}
    assert len(grads) == 168
    ours = ri.weights_from_torch(grads, fast_ema.config)
    assert jax.tree_util.tree_structure(ours) == jax.tree_util.tree_structure(fast_ema.weights)
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(fast_ema.weights)):
        assert a.shape == b.shape
    np.testing.assert_array_equal(ours["in_conv"]["kernel"], grads["denoiser.in_conv.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(ours["down_3"]["attn"]["qkv"]["kernel"],
                                  grads["denoiser.d_block4.self_attn_block.attn.in_proj_weight"].T)
    back = ri.weights_to_torch(ours, fast_ema.config, ri.FASTLIDAR_KEYS)
    assert set(back) == set(grads) and all(np.array_equal(back[k], grads[k]) for k in grads)
    # the same call on R2DM's names; a missing tensor is named
    r2dm_named = {"model." + k[len("denoiser."):]: v for k, v in grads.items()}
    np.testing.assert_array_equal(ri.weights_from_torch(r2dm_named, fast_ema.config)["out_conv"]["bias"], grads["denoiser.out_conv.bias"])
    del grads["denoiser.u_block2.upsample.1.bias"]
    with pytest.raises(ValueError, match=r"missing key 'denoiser\.u_block2\.upsample\.1\.bias'"):
        ri.weights_from_torch(grads, fast_ema.config)


def test_cli_converts_a_fastlidar_checkpoint(tmp_path, fast_ema, capsys):
    """`lidarup convert-r2dm --conditional fastlidar_small.pth OUT` (and without the flag)."""
    from lidarup_jax.apps import cli
    from lidarup_jax.model.checkpoint import read_meta, restore_params

    for flag in (["--conditional"], []):
        out = tmp_path / f"conv{len(flag)}"
        assert cli.main(["convert-r2dm", *flag, str(FAST_CKPT), str(out)]) == 0
        assert "Fast-LiDAR, conditional" in capsys.readouterr().out
        restored = restore_params(out)
        assert restored.config == fast_ema.config and read_meta(out)["step"] == 10000
        for a, b in zip(jax.tree_util.tree_leaves(restored.weights), jax.tree_util.tree_leaves(fast_ema.weights)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# --------------------------------------------------------------------------- writer
def _per_level_params(seed=0):
    """A random 32x256 model with per-level blocks, non-default multipliers and heads."""
    import dataclasses

    from lidarup_jax.model.config import ImageSpec, ModelConfig
    from lidarup_jax.model.denoiser import init_params

    config = dataclasses.replace(
        load_config("r2dm"),
        name="per-level",
        image=ImageSpec(height=32, width=256),
        model=ModelConfig(base_channels=8, channel_multipliers=(1, 2, 3, 4), num_res_blocks=(1, 2, 1, 2), num_heads=4),
    )
    params = init_params(config, jax.random.key(seed))
    rng = np.random.default_rng(seed)
    return params.replace(weights=jax.tree_util.tree_map(
        lambda w: np.asarray(w) + rng.normal(0, 0.05, w.shape).astype(np.float32), params.weights))


def test_written_per_level_checkpoint_converts_back_exactly(tmp_path, jdenoise, capsys):
    """write_r2dm_checkpoint -> `lidarup convert-r2dm` gives the same network, every key 1:1."""
    from lidarup_jax.apps import cli
    from lidarup_jax.model.checkpoint import read_meta, restore_params

    params, ema = _per_level_params(0), _per_level_params(1)
    path = tmp_path / "per_level.pth"
    ri.write_r2dm_checkpoint(path, params, ema_params=ema, global_step=77)
    opened = ri.read_r2dm_checkpoint(path)
    try:
        assert opened.format == "r2dm" and opened.global_step == 77
        assert opened.cfg["model"]["num_residual_blocks"] == [1, 2, 1, 2]
        kmap, buffers = ri.r2dm_key_map(params.config), ri.r2dm_buffer_shapes(params.config)
        assert set(opened.weights) == set(opened.ema_weights) == set(kmap) | set(buffers) | {"_dummy"}
        assert len(kmap) == len(jax.tree_util.tree_leaves(params.weights)) == len({p for p, _ in kmap.values()})
        for key, (_, shape) in kmap.items():
            assert opened.weights[key].shape == shape and opened.weights[key].dtype == np.float32, key
        assert opened.weights["model.d_block2.residual_blocks.0.scale"].shape == ()
        assert "model.d_block2.residual_blocks.1.conv1.weight" in opened.weights
        assert "model.u_block3.residual_blocks.1.conv1.weight" not in opened.weights
    finally:
        opened.close()

    out = tmp_path / "converted"
    assert cli.main(["convert-r2dm", str(path), str(out)]) == 0
    assert "[1, 2, 1, 2] blocks/level" in capsys.readouterr().out
    conv = restore_params(out)
    assert conv.config.model == ema.config.model and conv.config.masks.unconditional
    assert (conv.config.image.height, conv.config.image.width) == (32, 256) and read_meta(out)["step"] == 77
    np.testing.assert_array_equal(np.asarray(conv.coords), np.asarray(ema.coords))
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (2, 32, 256, 2)).astype(np.float32)
    lam = np.array([-2.0, 5.0], np.float32)
    want = np.asarray(jdenoise(ema, x, lam))
    # the network depends on config.model and the image size (equal, checked above); reusing
    # the original's config spares a second compilation for the converted training fields
    err = np.abs(np.asarray(jdenoise(conv.replace(config=ema.config), x, lam)) - want).max()
    assert err <= 1e-5, f"max abs error {err}"
    assert np.abs(want).max() > 0.1
    raw = ri.convert_r2dm_checkpoint(path, use_ema=False)
    np.testing.assert_array_equal(raw.weights["down_1"]["res_1"]["conv1"]["kernel"], params.weights["down_1"]["res_1"]["conv1"]["kernel"])


def test_per_level_list_that_disagrees_with_the_weights_is_refused(tmp_path, capsys):
    from lidarup_jax.apps import cli

    params = _per_level_params(0)
    for blocks, pattern in [
        ([1, 3, 1, 2], r"level 2 has 2 residual blocks, so key 'model\.d_block2\.residual_blocks\.2\.conv1\.weight' is missing"),
        ([1, 1, 1, 2], r"level 2 has 2 residual blocks, so key 'model\.d_block2\.residual_blocks\.1\.conv1\.weight' is unexpected"),
    ]:
        cfg = ri.r2dm_cfg(params.config)
        cfg["model"]["num_residual_blocks"] = blocks
        path = tmp_path / "bad.pth"
        ri.write_r2dm_checkpoint(path, params, cfg)
        with pytest.raises(ValueError, match=r"cfg\.model\.num_residual_blocks=\[.*\] disagrees with the weights"):
            ri.convert_r2dm_checkpoint(path)
        assert cli.main(["convert-r2dm", str(path), str(tmp_path / "x")]) == 2
        assert re.search(pattern, capsys.readouterr().err)
    cfg = ri.r2dm_cfg(params.config)
    cfg["model"]["num_residual_blocks"] = [1, 2, 1]
    with pytest.raises(ValueError, match=r"num_residual_blocks=\[1, 2, 1\] has 3 entries, the weights have 4 levels"):
        ri.config_from_r2dm(cfg, {k: v for k, v in ri.read_r2dm_checkpoint(path).weights.items()}, "ckpt")


def test_writer_reproduces_both_authors_layouts(tmp_path, fast_ema, ema_params):
    """Written files have the keys, order, shapes and dtypes of the authors' own checkpoints."""
    ref = json.loads((FAST / "fastlidar_small_keys.json").read_text())
    path = tmp_path / "fork.pth"
    ri.write_r2dm_checkpoint(path, fast_ema, global_step=10000, format="fastlidar")
    mine = ri.read_r2dm_checkpoint(path)
    try:
        assert mine.format == "fastlidar"
        got = [(k, list(t.shape), str(t.dtype)) for k, t in mine.weights.items()]
        assert got == [(k, s, d) for k, (s, d) in ref["state_dict_keys"].items()]
        for key in ("model_base_channels", "model_num_residual_blocks", "model_attn_num_heads", "model_gn_num_groups",
                    "model_coords_embedding", "diffusion_mask", "diffusion_objective", "lr", "ema_decay"):
            assert mine.cfg[key] == ref["cfg"][key], key
        assert list(mine.cfg["resolution"]) == ref["cfg"]["resolution"]
        assert set(mine.cfg) <= set(ref["cfg"])
        # every tensor, buffers included, equals the fork's own file
        orig = ri.read_r2dm_checkpoint(FAST_CKPT)
        for k, t in mine.ema_weights.items():
            np.testing.assert_array_equal(t.numpy(), orig.ema_weights[k].numpy(), err_msg=k)
        orig.close()
    finally:
        mine.close()
    back = ri.convert_r2dm_checkpoint(path)
    assert back.config == fast_ema.config
    # R2DM's layout: the key order of r2dm_small.pth
    path = tmp_path / "r2dm.pth"
    ri.write_r2dm_checkpoint(path, ema_params)
    a, b = ri.read_r2dm_checkpoint(path), ri.read_r2dm_checkpoint(CKPT)
    try:
        assert [(k, t.shape, t.dtype) for k, t in a.weights.items()] == [(k, t.shape, t.dtype) for k, t in b.weights.items()]
        for k, t in a.ema_weights.items():
            np.testing.assert_array_equal(t.numpy(), b.ema_weights[k].numpy(), err_msg=k)
    finally:
        a.close(), b.close()


def test_writer_refuses_what_r2dm_cannot_build(tmp_path):
    import dataclasses

    params = _per_level_params(0)
    bad = params.replace(config=dataclasses.replace(params.config, model=dataclasses.replace(
        params.config.model, attention_levels=(False, False, True, True))))
    with pytest.raises(ValueError, match=r"cannot represent attention_levels \(False, False, True, True\)"):
        ri.write_r2dm_checkpoint(tmp_path / "x.pth", bad)
    with pytest.raises(ValueError, match="format must be"):
        ri.write_r2dm_checkpoint(tmp_path / "x.pth", params, format="onnx")
