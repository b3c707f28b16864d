"""Their ``cfg`` <-> our `Config`: R2DM's nested cfg, the Fast-LiDAR fork's flat one.

`config_from_r2dm` reads the architecture from a checkpoint's ``cfg`` and cross-checks it
against the state-dict shapes (any base width, channel multipliers, per-level residual block
counts, GroupNorm groups, heads and time-embedding width R2DM's ``EfficientUNet`` accepts);
`r2dm_cfg` / `fastlidar_cfg` write the cfg of each code base for our `Config`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Mapping, Optional

from lidarup_jax.model.config import ModelConfig, load_config
from lidarup_jax.r2dm.keys import _num_coord_channels
from lidarup_jax.r2dm.styles import _err, checkpoint_format, key_style

__all__ = ["config_from_r2dm", "r2dm_cfg", "fastlidar_cfg"]

_COORDS_ENCODINGS = {"fourier_features": "fourier", None: "none", "none": "none"}


def _shape(sd: Mapping[str, Any], key: str, path: str) -> tuple[int, ...]:
    """The shape of ``sd[key]``; a missing key raises naming it."""
    if key not in sd:
        raise _err(path, f"missing key {key!r}")
    return tuple(sd[key].shape)


def _levels_tuple(value, n: int, name: str, path: str) -> tuple[int, ...]:
    """An int (the same on every level) or a list of ``n`` ints -> a tuple of ``n`` ints."""
    if isinstance(value, int) and not isinstance(value, bool):
        return (value,) * n
    if isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        if len(value) != n:
            raise _err(path, f"{name}={list(value)!r} has {len(value)} entries, the weights have {n} levels")
        return tuple(value)
    raise _err(path, f"{name} must be an int or a list of ints, got {value!r}")


# The fork's flat TrainingConfig field -> (section, key) of R2DM's nested cfg.
_FORK_CFG = {
    "model_name": ("model", "architecture"),
    "model_base_channels": ("model", "base_channels"),
    "model_temb_channels": ("model", "temb_channels"),
    "model_channel_multiplier": ("model", "channel_multiplier"),
    "model_num_residual_blocks": ("model", "num_residual_blocks"),
    "model_gn_num_groups": ("model", "gn_num_groups"),
    "model_gn_eps": ("model", "gn_eps"),
    "model_attn_num_heads": ("model", "attn_num_heads"),
    "model_coords_embedding": ("model", "coords_encoding"),
    # model_dropout is never read by the fork (dropout 0 is hard-coded): not mapped
    "resolution": ("data", "resolution"),
    "image_format": ("data", "depth_format"),
    "lidar_projection": ("data", "projection"),
    "train_depth": ("data", "train_depth"),
    "train_reflectance": ("data", "train_reflectance"),
    "diffusion_objective": ("diffusion", "prediction_type"),
    "diffusion_beta_schedule": ("diffusion", "noise_schedule"),
    "diffusion_timesteps_type": ("diffusion", "timestep_type"),
    "diffusion_task": ("diffusion", "task"),
    "diffusion_mask": ("diffusion", "mask"),
    "diffusion_num_sampling_steps": ("diffusion", "num_sampling_steps"),
    **{k: ("training", k) for k in (
        "batch_size_train", "num_steps", "lr", "lr_warmup_steps", "adam_beta1", "adam_beta2",
        "adam_weight_decay", "adam_epsilon", "ema_decay", "ema_update_every", "mixed_precision", "seed")},
}

# The fork's diffusion_mask -> our mask families ("complex" = jitter lines; "mixed" draws from
# its class attribute mixed_tasks = complex, pepper, upsample). Every upsampling mask is 4x.
_FORK_MASKS = {
    "upsample": ("upsample",),
    "simple": ("simple",),
    "complex": ("jitter",),
    "pepper": ("pepper",),
    "mixed": ("jitter", "pepper", "upsample"),
}


def _nested_cfg(cfg: Mapping, path: str) -> tuple[str, dict, dict]:
    """(format, R2DM-style nested cfg, {(section, key): the name to show in messages})."""
    if checkpoint_format(cfg) == "r2dm":
        if not isinstance(cfg.get("model"), Mapping):
            raise _err(path, "cfg has no 'model' section")
        nested = {s: dict(cfg.get(s) or {}) for s in ("data", "model", "diffusion", "training")}
        return "r2dm", nested, {}
    nested: dict = {"data": {}, "model": {}, "diffusion": {}, "training": {}}
    names = {}
    for flat, (section, key) in _FORK_CFG.items():
        if flat in cfg:
            nested[section][key] = cfg[flat]
            names[(section, key)] = flat
    return "fastlidar", nested, names


def config_from_r2dm(cfg: Mapping, state_dict: Mapping[str, Any], path: str = "checkpoint", conditional: Optional[bool] = None):
    """Our `Config` for the ``cfg`` of an R2DM or Fast-LiDAR checkpoint, cross-checked against
    the state-dict shapes (either key style, see `KeyStyle`).

    Args:
      cfg: R2DM's nested cfg (data / model / diffusion / training) or the fork's flat one.
      state_dict: tensor name -> anything with ``.shape`` (`LazyTensor`, numpy array).
      conditional: the model was trained with masks (Fast-LiDAR): base ``load_config("c")``,
        sampled with `upsample`; or not (R2DM): base ``load_config("r2dm")``, sampled with
        RePaint. None (default): True for a fork checkpoint (unless its diffusion_task is
        "generate"), False for an R2DM one.
    Returns:
      The base config with ``image`` (size from ``cfg.data.resolution`` / ``cfg.resolution``,
      else the ``coords`` buffer), ``model`` and the training hyper-parameters replaced; a fork
      checkpoint also gets its training masks (``diffusion_mask``, 4x upsampling).
    Raises:
      ValueError naming any option our network cannot represent or any entry that disagrees
      with the weights.
    """
    fmt, c, names = _nested_cfg(cfg, path)
    label = functools.partial(_label, names)
    try:
        style = key_style(state_dict)
    except ValueError as e:
        raise _err(path, str(e)) from None
    coord_encoding = _check_options(c, label, path)
    found = _read_architecture(state_dict, style.name, c["data"], label, path)
    temb_found = _cross_check(found, state_dict, style.name, c, label, path)
    if conditional is None:
        conditional = fmt == "fastlidar" and c["diffusion"].get("task", "inpaint") != "generate"
    config = _assemble(found, temb_found, coord_encoding, c, fmt, conditional, label, path)
    expected_in = found.data_channels + _num_coord_channels(config.model, found.height, found.width)
    if found.in_channels != expected_in:
        raise _err(path, f"key {style.name('model.in_conv.weight')!r} has {found.in_channels} input channels, expected "
                   f"{expected_in} ({found.data_channels} data + coordinate features of {coord_encoding!r})")
    return config


def _label(names: dict, section: str, key: str) -> str:
    """How messages name a cfg entry: ``cfg.model.base_channels`` or the fork's ``cfg.model_base_channels``."""
    return "cfg." + names.get((section, key), f"{section}.{key}")


def _check_options(c: dict, label: Callable, path: str) -> str:
    """Refuse cfg options our network cannot represent; returns our ``coord_encoding``."""
    mcfg, dcfg, diff = c["model"], c["data"], c["diffusion"]
    arch = mcfg.get("architecture", "efficient_unet")
    if arch != "efficient_unet":
        raise _err(path, f"unsupported architecture {label('model', 'architecture')}={arch!r} (only 'efficient_unet')")
    enc = mcfg.get("coords_encoding", mcfg.get("coords_embedding", "fourier_features"))
    if enc not in _COORDS_ENCODINGS:
        raise _err(path, f"unsupported {label('model', 'coords_encoding')}={enc!r} (supported: 'fourier_features', None)")
    if float(mcfg.get("dropout", 0.0) or 0.0) != 0.0:
        raise _err(path, f"unsupported {label('model', 'dropout')}={mcfg['dropout']!r} (only 0)")
    depth_format = dcfg.get("depth_format", "log_depth")
    if depth_format != "log_depth":
        raise _err(path, f"unsupported {label('data', 'depth_format')}={depth_format!r} (only 'log_depth')")
    projection = str(dcfg.get("projection", "spherical"))
    if not projection.startswith("spherical"):
        raise _err(path, f"unsupported {label('data', 'projection')}={projection!r} (only the 'spherical' projection)")
    for key, want in (("prediction_type", "eps"), ("noise_schedule", "cosine"), ("timestep_type", "continuous")):
        if key in diff and diff[key] != want:
            raise _err(path, f"unsupported {label('diffusion', key)}={diff[key]!r} (only {want!r})")
    return _COORDS_ENCODINGS[enc]


@dataclasses.dataclass(frozen=True)
class _Found:
    """The network as the state dict shows it (channels, image size, per-level widths / blocks / attention)."""

    base_channels: int
    in_channels: int
    data_channels: int
    height: int
    width: int
    mults: tuple[int, ...]
    blocks: tuple[int, ...]
    attn: tuple[bool, ...]


def _read_architecture(state_dict: Mapping[str, Any], K: Callable, dcfg: dict, label: Callable, path: str) -> _Found:
    """The architecture from the state-dict shapes (``K``: canonical name -> the checkpoint's)."""
    in_key, out_key, coords_key = K("model.in_conv.weight"), K("model.out_conv.weight"), K("model.coords")
    base = _shape(state_dict, in_key, path)
    if len(base) != 4:
        raise _err(path, f"key {in_key!r} has shape {base}, expected a 4-d conv weight")
    base_channels, in_channels = base[0], base[1]
    data_channels = _shape(state_dict, out_key, path)[0]
    coords_shape = _shape(state_dict, coords_key, path)
    if len(coords_shape) != 4 or coords_shape[:2] != (1, 2):
        raise _err(path, f"key {coords_key!r} has shape {coords_shape}, expected (1, 2, H, W)")
    if dcfg.get("resolution") is not None:
        height, width = _levels_tuple(dcfg["resolution"], 2, label("data", "resolution"), path)
        if (height, width) != coords_shape[2:]:
            raise _err(path, f"{label('data', 'resolution')}={[height, width]} disagrees with key {coords_key!r} "
                       f"of shape {coords_shape}")
    else:
        height, width = coords_shape[2], coords_shape[3]
    levels = 0
    while any(k.startswith(K(f"model.d_block{levels + 1}.")) for k in state_dict):
        levels += 1
    if levels == 0:
        raise _err(path, f"missing key {K('model.d_block1.residual_blocks.0.conv1.weight')!r} (no down blocks)")
    mults, blocks, attn = [], [], []
    for k in range(1, levels + 1):
        out_ch = _shape(state_dict, K(f"model.d_block{k}.residual_blocks.0.conv1.weight"), path)[0]
        if out_ch % base_channels:
            raise _err(path, f"d_block{k} width {out_ch} is not a multiple of base_channels {base_channels}")
        mults.append(out_ch // base_channels)
        n = 0
        while K(f"model.d_block{k}.residual_blocks.{n}.conv1.weight") in state_dict:
            n += 1
        blocks.append(n)
        attn.append(K(f"model.d_block{k}.self_attn_block.norm.weight") in state_dict)
    return _Found(base_channels, in_channels, data_channels, height, width, tuple(mults), tuple(blocks), tuple(attn))


def _cross_check(found: _Found, state_dict: Mapping[str, Any], K: Callable, c: dict, label: Callable, path: str) -> int:
    """Every cfg entry that the weights also show must agree with them; returns the time-embedding width."""
    mcfg, dcfg = c["model"], c["data"]
    levels, blocks = len(found.mults), list(found.blocks)

    def check(section, key, cfg_value, value):
        if cfg_value is not None and cfg_value != value:
            raise _err(path, f"{label(section, key)}={cfg_value!r} disagrees with the weights ({value!r})")

    check("model", "base_channels", mcfg.get("base_channels"), found.base_channels)
    if mcfg.get("channel_multiplier") is not None:
        want = _levels_tuple(mcfg["channel_multiplier"], levels, label("model", "channel_multiplier"), path)
        check("model", "channel_multiplier", want, found.mults)
    if mcfg.get("num_residual_blocks") is not None:
        want = _levels_tuple(mcfg["num_residual_blocks"], levels, label("model", "num_residual_blocks"), path)
        for k, (w, n) in enumerate(zip(want, blocks), start=1):
            if w != n:
                key = K(f"model.d_block{k}.residual_blocks.{min(w, n)}.conv1.weight")
                raise _err(path, f"{label('model', 'num_residual_blocks')}={mcfg['num_residual_blocks']!r} disagrees with "
                           f"the weights ({blocks}): level {k} has {n} residual blocks, so key {key!r} is "
                           f"{'missing' if w > n else 'unexpected'}")
    temb_key = K("model.time_embedding.1.weight")
    temb_shape = _shape(state_dict, temb_key, path)
    if len(temb_shape) != 2 or temb_shape[1] != found.base_channels:
        raise _err(path, f"key {temb_key!r} has shape {temb_shape}, expected (temb_channels, {found.base_channels})")
    check("model", "temb_channels", mcfg.get("temb_channels"), temb_shape[0])
    if dcfg.get("train_depth") is not None or dcfg.get("train_reflectance") is not None:
        n_data = int(bool(dcfg.get("train_depth"))) + int(bool(dcfg.get("train_reflectance")))
        if n_data != found.data_channels:
            raise _err(path, f"{label('data', 'train_depth')} + {label('data', 'train_reflectance')} = {n_data} "
                       f"channels disagrees with the weights ({found.data_channels})")
    return temb_shape[0]


def _assemble(found: _Found, temb_found: int, coord_encoding: str, c: dict, fmt: str, conditional: bool,
              label: Callable, path: str):
    """The base config (``load_config("c")`` if conditional, else ``"r2dm"``) with image, model,
    training hyper-parameters and (for a conditional fork checkpoint) its training masks replaced."""
    mcfg, dcfg, diff = c["model"], c["data"], c["diffusion"]
    base_cfg = load_config("c" if conditional else "r2dm")
    masks = base_cfg.masks
    if conditional and fmt == "fastlidar" and diff.get("mask") is not None:
        if diff["mask"] not in _FORK_MASKS:
            raise _err(path, f"unsupported {label('diffusion', 'mask')}={diff['mask']!r} (known: {sorted(_FORK_MASKS)})")
        masks = dataclasses.replace(masks, families=_FORK_MASKS[diff["mask"]], upsample_factors=(4,))
    blocks = found.blocks
    try:
        model = ModelConfig(
            data_channels=found.data_channels,
            base_channels=found.base_channels,
            channel_multipliers=found.mults,
            num_res_blocks=blocks[0] if len(set(blocks)) == 1 else blocks,
            attention_levels=found.attn,
            num_groups=int(mcfg.get("gn_num_groups", 8)),
            gn_eps=float(mcfg.get("gn_eps", 1e-6)),
            num_heads=int(mcfg.get("attn_num_heads", 8)),
            coord_encoding=coord_encoding,
            circular_padding=bool(mcfg.get("ring", True)),
            dropout=0.0,
            compute_dtype="float32",
            temb_channels=None if temb_found == 4 * found.base_channels else temb_found,
        )
        image = dataclasses.replace(
            base_cfg.image,
            height=found.height,
            width=found.width,
            min_depth=float(dcfg.get("min_depth", base_cfg.image.min_depth)),
            max_depth=float(dcfg.get("max_depth", base_cfg.image.max_depth)),
        )
        train = _train_from_r2dm(base_cfg.train, c["training"])
        name = ("fast-lidar" if fmt == "fastlidar" else "r2dm") + "-checkpoint"
        if fmt == "r2dm" and conditional:
            name = "fast-lidar-checkpoint"
        return dataclasses.replace(base_cfg, name=name, image=image, model=model, train=train, masks=masks)
    except ValueError as e:
        raise _err(path, f"unsupported architecture: {e}") from None


def _train_from_r2dm(train, t: dict):
    mapping = {
        "batch_size_train": "batch_size",
        "lr": "learning_rate",
        "adam_beta1": "adam_b1",
        "adam_beta2": "adam_b2",
        "adam_epsilon": "adam_eps",
        "adam_weight_decay": "weight_decay",
        "lr_warmup_steps": "warmup_steps",
        "num_steps": "total_steps",
        "ema_decay": "ema_decay",
        "ema_update_every": "ema_every",
    }
    kw = {ours: t[theirs] for theirs, ours in mapping.items() if t.get(theirs) is not None}
    for k in ("batch_size", "warmup_steps", "total_steps", "ema_every"):
        if k in kw:
            kw[k] = int(kw[k])
    for k in ("learning_rate", "adam_b1", "adam_b2", "adam_eps", "weight_decay", "ema_decay"):
        if k in kw:
            kw[k] = float(kw[k])
    if "warmup_steps" in kw:  # R2DM's EMA starts after the warm-up (update_after_step)
        kw["ema_start"] = kw["warmup_steps"]
    return dataclasses.replace(train, **kw)


def r2dm_cfg(config) -> dict:
    """R2DM's nested ``cfg`` dict (data / model / diffusion / training) for our `Config`."""
    m, img, t = config.model, config.image, config.train
    return {
        "data": {
            "dataset": "kitti_360",
            "depth_format": "log_depth",
            "projection": f"spherical-{img.width}",
            "train_depth": True,
            "train_reflectance": m.data_channels == 2,
            "resolution": [img.height, img.width],
            "min_depth": float(img.min_depth),
            "max_depth": float(img.max_depth),
        },
        "model": {
            "architecture": "efficient_unet",
            "base_channels": m.base_channels,
            "temb_channels": m.temb_channels,
            "channel_multiplier": list(m.channel_multipliers),
            "num_residual_blocks": list(m.blocks_per_level),
            "gn_num_groups": m.num_groups,
            "gn_eps": float(m.gn_eps),
            "attn_num_heads": m.num_heads,
            "coords_encoding": "fourier_features" if m.coord_encoding == "fourier" else None,
            "dropout": 0.0,
        },
        "diffusion": {
            "num_training_steps": None,
            "num_sampling_steps": config.sample_steps,
            "prediction_type": config.diffusion.prediction,
            "loss_type": "l2",
            "noise_schedule": "cosine",
            "timestep_type": "continuous",
        },
        "training": _training_cfg(t),
    }


def _training_cfg(t) -> dict:
    return {
        "batch_size_train": t.batch_size,
        "num_steps": t.total_steps,
        "lr": float(t.learning_rate),
        "lr_warmup_steps": t.warmup_steps,
        "adam_beta1": float(t.adam_b1),
        "adam_beta2": float(t.adam_b2),
        "adam_weight_decay": float(t.weight_decay),
        "adam_epsilon": float(t.adam_eps),
        "ema_decay": float(t.ema_decay),
        "ema_update_every": t.ema_every,
        "mixed_precision": "no",
        "seed": 0,
    }


def fastlidar_cfg(config) -> dict:
    """The Fast-LiDAR fork's flat ``cfg`` (its ``TrainingConfig`` fields) for our `Config`."""
    nested = r2dm_cfg(config)
    flat = {}
    for name, (section, key) in _FORK_CFG.items():
        if key in nested[section]:
            flat[name] = nested[section][key]
    flat["resolution"] = tuple(flat["resolution"])
    flat["model_name"] = "efficient_unet"
    flat["model_channel_multiplier"] = tuple(flat["model_channel_multiplier"])
    nb = config.model.blocks_per_level
    flat["model_num_residual_blocks"] = nb[0] if len(set(nb)) == 1 else tuple(nb)
    flat["model_coords_embedding"] = nested["model"]["coords_encoding"]
    flat["image_format"] = "log_depth"
    flat["diffusion_task"] = "generate" if config.masks.unconditional else "inpaint"
    fam = config.masks.families
    flat["diffusion_mask"] = next((k for k, v in _FORK_MASKS.items() if v == fam), "mixed")
    return flat

