"""R2DM checkpoint import: parity with R2DM's own output, key/shape mapping, refusals."""

import json
import os
import pickle
import sys
import zipfile
from pathlib import Path

import jax
import numpy as np
import pytest

from lidarup_jax import r2dm_import as ri
from lidarup_jax.config import load_config
from lidarup_jax.model import denoise
from lidarup_jax.params import count_parameters
from lidarup_jax.projection import ray_angles

FIX = Path(__file__).parent / "fixtures" / "r2dm"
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
    from lidarup_jax.checkpoint import read_meta, restore_params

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

    from lidarup_jax import sampling
    from lidarup_jax.checkpoint import restore_params
    from lidarup_jax.r2dm_import import main

    assert main([str(FIX / "r2dm_small.pth"), str(tmp_path / "conv")]) == 0
    params = restore_params(tmp_path / "conv")
    assert params.config.masks.unconditional
    rng = np.random.default_rng(0)
    sparse = rng.uniform(-1, 1, (1, 16, 1024, 2)).astype(np.float32)
    out = np.asarray(sampling.repaint(params, sparse, steps=2, resamples=2, key=jax.random.key(0)))
    assert out.shape == (1, 64, 1024, 2) and np.all(np.isfinite(out))
    np.testing.assert_array_equal(out[:, ::4], sparse)
