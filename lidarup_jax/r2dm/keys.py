"""State-dict keys <-> our Flax weight tree: names, torch layouts, buffers, key order.

Names are built in R2DM's (canonical) spelling and renamed per checkpoint with a
`lidarup_jax.r2dm.styles.KeyStyle` (`R2DM_KEYS`: ``model.*``, `FASTLIDAR_KEYS`: ``denoiser.*``).
Trainable tensors map one to one to our weights by a transpose (conv OIHW <-> HWIO, linear
(out, in) <-> (in, out)); buffers (``coords``, the Fourier ``freqs`` / ``phase``, every
``Resample.kernel`` and residual ``scale``) are checked, not converted. All arrays are numpy.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from lidarup_jax.model.denoiser import weight_shapes
from lidarup_jax.model.params import nest_flat_dict
from lidarup_jax.model.unet import num_fourier_features
from lidarup_jax.r2dm.archive import LazyTensor
from lidarup_jax.r2dm.styles import R2DM_KEYS, KeyStyle, _err, key_style

__all__ = [
    "r2dm_key_map",
    "r2dm_buffer_shapes",
    "weights_from_torch",
    "weights_to_torch",
    "weights_from_state_dict",
    "jax_flatten",
]

# R2DM's Resample FIR kernels ([1, 3, 3, 1] / 8, doubled for upsampling) and residual scale 1/sqrt(2).
_FIR_DOWN = np.array([1, 3, 3, 1], np.float32) / np.float32(8)
_FIR_UP = _FIR_DOWN * np.float32(2)
_SCALE = np.float32(1 / np.sqrt(2))


def _num_coord_channels(model, height: int, width: int) -> int:
    """Input channels the coordinate encoding adds (2 per Fourier feature; 0 for "none")."""
    return 0 if model.coord_encoding == "none" else 2 * sum(num_fourier_features(height, width))


def _r2dm_module(names: tuple[str, ...]) -> str:
    """Our module path (without the leaf) -> R2DM module name (canonical spelling)."""
    top = names[0]
    fixed = {"time_mlp_in": "time_embedding.1", "time_mlp_out": "time_embedding.3", "in_conv": "in_conv", "out_conv": "out_conv"}
    if top in fixed:
        return "model." + fixed[top]
    kind, k = top.split("_")
    block = f"model.{'d' if kind == 'down' else 'u'}_block{int(k) + 1}"
    sub = names[1]
    if sub == "down_conv":
        return f"{block}.downsample.0"
    if sub == "up_conv":
        return f"{block}.upsample.1"
    if sub.startswith("res_"):
        i = int(sub.split("_")[1])
        layer = {"norm1": "norm1", "conv1": "conv1", "adagn": "norm2.proj.1", "conv2": "conv2", "skip": "skip"}[names[2]]
        return f"{block}.residual_blocks.{i}.{layer}"
    if sub == "attn":
        return f"{block}.self_attn_block." + {"norm": "norm", "qkv": "attn", "out_proj": "attn.out_proj"}[names[2]]
    raise KeyError(names)


def _r2dm_leaf(module_names: tuple[str, ...], leaf: str) -> str:
    if module_names[-1] == "qkv":
        return {"kernel": "in_proj_weight", "bias": "in_proj_bias"}[leaf]
    return {"kernel": "weight", "scale": "weight", "bias": "bias"}[leaf]


def _to_torch_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    if len(shape) == 4:  # HWIO -> OIHW
        return (shape[3], shape[2], shape[0], shape[1])
    if len(shape) == 2:  # (in, out) -> (out, in)
        return (shape[1], shape[0])
    return tuple(shape)


def _relayout(a: np.ndarray, conv_axes: tuple[int, int, int, int]) -> np.ndarray:
    """A 4-D kernel transposed by ``conv_axes``, a matrix transposed, a vector unchanged."""
    if a.ndim == 4:
        return np.ascontiguousarray(a.transpose(conv_axes))
    if a.ndim == 2:
        return np.ascontiguousarray(a.T)
    return a


def _from_torch(a: np.ndarray) -> np.ndarray:
    """Torch layout -> ours: OIHW -> HWIO, (out, in) -> (in, out), vectors unchanged."""
    return _relayout(a, (2, 3, 1, 0))


def _to_torch(a: np.ndarray) -> np.ndarray:
    """Our layout -> torch: HWIO -> OIHW, (in, out) -> (out, in), vectors unchanged."""
    return _relayout(a, (3, 2, 0, 1))


def r2dm_key_map(config, style: KeyStyle = R2DM_KEYS) -> dict[str, tuple[tuple[str, ...], tuple[int, ...]]]:
    """Torch state-dict key -> (our weight path, torch tensor shape), for every trainable tensor
    (names in ``style``: `R2DM_KEYS` by default, `FASTLIDAR_KEYS` for the fork)."""
    out = {}
    for path, sd in jax_flatten(weight_shapes(config)):
        key = _r2dm_module(path[:-1]) + "." + _r2dm_leaf(path[:-1], path[-1])
        out[style.name(key)] = (path, _to_torch_shape(tuple(sd.shape)))
    return out


def r2dm_buffer_shapes(config, style: KeyStyle = R2DM_KEYS) -> dict[str, tuple[tuple[int, ...], ...]]:
    """Torch buffer key -> accepted shapes (not trainable; checked, not converted).

    ``_dummy`` (a device-tracking buffer of the diffusion wrapper) is optional."""
    return {style.name(k): v for k, v in _canonical_buffer_shapes(config).items()}


def _canonical_buffer_shapes(config) -> dict[str, tuple[tuple[int, ...], ...]]:
    m = config.model
    h, w = config.image.height, config.image.width
    out: dict[str, tuple[tuple[int, ...], ...]] = {"model.coords": ((1, 2, h, w),)}
    if m.coord_encoding == "fourier":
        f = _num_coord_channels(m, h, w) // 2
        out["model.coords_encoding.freqs"] = ((f, 2, 1, 1),)
        out["model.coords_encoding.phase"] = ((f,),)
    for k in range(1, m.num_levels + 1):
        for side in "du":
            block = f"model.{side}_block{k}"
            for i in range(m.blocks_per_level[k - 1]):
                out[f"{block}.residual_blocks.{i}.scale"] = ((), (1,))
            if m.attention_levels[k - 1]:
                out[f"{block}.self_attn_block.scale"] = ((), (1,))
        if k > 1:
            out[f"model.d_block{k}.downsample.1.kernel"] = ((4,),)
            out[f"model.u_block{k}.upsample.0.kernel"] = ((4,),)
    return out


def jax_flatten(tree, prefix=()):
    """[(path tuple, leaf)] of a nested dict, sorted by path."""
    items = []
    for k in sorted(tree):
        v = tree[k]
        if isinstance(v, Mapping):
            items.extend(jax_flatten(v, prefix + (k,)))
        else:
            items.append((prefix + (k,), v))
    return items


def _fourier_tables(config) -> tuple[np.ndarray, np.ndarray]:
    """R2DM's FourierFeatures buffers: freqs (F, 2, 1, 1) = 2^k per angle, phase (F,) = 0."""
    lh, lw = num_fourier_features(config.image.height, config.image.width)
    freqs = np.zeros((lh + lw, 2), np.float32)
    freqs[:lh, 0] = 2.0 ** np.arange(lh)
    freqs[lh:, 1] = 2.0 ** np.arange(lw)
    return freqs.reshape(lh + lw, 2, 1, 1), np.zeros(lh + lw, np.float32)


def _check_buffer(canonical: str, key: str, arr: np.ndarray, config, path: str):
    if canonical.endswith(".scale"):
        if not np.allclose(arr, _SCALE, rtol=0, atol=1e-7):
            raise _err(path, f"unsupported architecture: key {key!r} = {arr.ravel().tolist()} (only 1/sqrt(2))")
    elif canonical.endswith("downsample.1.kernel") or canonical.endswith("upsample.0.kernel"):
        want = _FIR_DOWN if "downsample" in canonical else _FIR_UP
        if not np.allclose(arr, want, rtol=0, atol=1e-7):
            raise _err(path, f"unsupported architecture: key {key!r} = {arr.tolist()} (only the [1,3,3,1] FIR, {want.tolist()})")
    elif canonical == "model.coords_encoding.freqs":
        want, _ = _fourier_tables(config)
        if not np.array_equal(arr.reshape(want.shape), want):
            raise _err(path, f"unsupported architecture: key {key!r} is not the standard Fourier frequency table")
    elif canonical == "model.coords_encoding.phase":
        if np.any(arr != 0):
            raise _err(path, f"unsupported architecture: key {key!r} has a non-zero phase")
    elif canonical == "model.coords":
        if not np.all(np.isfinite(arr)):
            raise _err(path, f"key {key!r} has non-finite angles")


def _as_float32(v, key: str, path: str) -> np.ndarray:
    a = v.numpy() if isinstance(v, LazyTensor) else np.asarray(v)
    if not np.issubdtype(a.dtype, np.floating) and a.dtype.name != "bfloat16":
        raise _err(path, f"key {key!r} has dtype {a.dtype}, expected floating point")
    return a.astype(np.float32)


def _check_keys(keys, required, allowed, path: str):
    missing = sorted(set(required) - set(keys))
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise _err(path, f"missing key {missing[0]!r}{more}")
    unexpected = sorted(set(keys) - set(allowed))
    if unexpected:
        more = f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else ""
        raise _err(path, f"unexpected key {unexpected[0]!r}{more}")


def _map_trainable(arrays: Mapping[str, Any], kmap, path: str, check_finite: bool) -> dict:
    flat = {}
    for key, (ours, shape) in kmap.items():
        shp = tuple(arrays[key].shape)
        if shp != shape:
            raise _err(path, f"key {key!r} has shape {shp}, expected {shape}")
        a = _as_float32(arrays[key], key, path)
        if check_finite and not np.all(np.isfinite(a)):
            raise _err(path, f"key {key!r} has non-finite values")
        flat[ours] = _from_torch(a)
    return nest_flat_dict(flat)


def weights_from_torch(arrays: Mapping[str, Any], config, path: str = "arrays") -> dict:
    """Torch-named trainable tensors -> our nested weight dict (e.g. recorded gradients).

    Args:
      arrays: ``{state-dict key: array}`` for every trainable tensor of ``config``'s network, in
        torch layout (conv OIHW, linear (out, in)), named either way (``model.*`` or
        ``denoiser.*``, see `key_style`); values are numpy arrays, `LazyTensor` or anything
        ``np.asarray`` takes. Buffers (``coords``, ``*.scale``, ``*.kernel``, Fourier tables,
        ``_dummy``) may be present and are ignored.
    Returns:
      The weight pytree of `lidarup_jax.model.denoiser.weight_shapes(config)` (Flax layout: conv HWIO,
      dense (in, out)) of float32 numpy arrays; the mapping is a pure transpose per tensor, so
      it maps gradients as it maps weights.
    Raises:
      ValueError naming the first missing / unexpected key or wrong shape.
    """
    try:
        style = key_style(arrays)
    except ValueError as e:
        raise _err(path, str(e)) from None
    kmap = r2dm_key_map(config, style)
    buffers = r2dm_buffer_shapes(config, style)
    _check_keys(arrays, kmap, set(kmap) | set(buffers) | {"_dummy"}, path)
    return _map_trainable(arrays, kmap, path, check_finite=False)


def weights_to_torch(weights: Mapping, config, style: KeyStyle = R2DM_KEYS) -> dict[str, np.ndarray]:
    """Inverse of `weights_from_torch`: our weight pytree -> ``{torch key: float32 numpy array}``
    in torch layout, trainable tensors only, in the key order of `r2dm_key_map`."""
    kmap = r2dm_key_map(config, style)
    out = {}
    for key, (ours, shape) in kmap.items():
        leaf = weights
        for n in ours:
            leaf = leaf[n]
        a = _to_torch(np.asarray(leaf, np.float32))
        if a.shape != shape:
            raise ValueError(f"weights_to_torch: weight {'/'.join(ours)} has torch shape {a.shape}, expected {shape}")
        out[key] = a
    return out


def weights_from_state_dict(state_dict: Mapping[str, Any], config, path: str = "checkpoint") -> tuple[dict, np.ndarray]:
    """Convert a full R2DM / Fast-LiDAR state dict (values: `LazyTensor` or numpy arrays) for
    ``config``, checking every buffer.

    Returns:
      (weights, coords): our nested weight dict of float32 numpy arrays and the (H, W, 2)
      float32 ``coords`` table (elevation, azimuth in radians).
    Raises:
      ValueError naming the first missing / unexpected key, wrong shape or unsupported buffer.
    """
    try:
        style = key_style(state_dict)
    except ValueError as e:
        raise _err(path, str(e)) from None
    kmap = r2dm_key_map(config, style)
    canon_buffers = _canonical_buffer_shapes(config)
    buffers = {style.name(k): v for k, v in canon_buffers.items()}
    _check_keys(state_dict, set(kmap) | set(buffers), set(kmap) | set(buffers) | {"_dummy"}, path)
    for canonical, shapes in canon_buffers.items():
        key = style.name(canonical)
        shp = tuple(state_dict[key].shape)
        if shp not in shapes:
            raise _err(path, f"key {key!r} has shape {shp}, expected {shapes[0]}")
        _check_buffer(canonical, key, _as_float32(state_dict[key], key, path), config, path)
    weights = _map_trainable(state_dict, kmap, path, check_finite=True)
    coords_key = style.name("model.coords")
    coords = np.ascontiguousarray(_as_float32(state_dict[coords_key], coords_key, path)[0].transpose(1, 2, 0))
    return weights, coords


def _torch_key_order(config) -> list[str]:
    """Every state-dict key of the diffusion wrapper in torch's ``state_dict()`` order
    (canonical spelling): ``_dummy``, the network's own buffer, then its modules as R2DM's
    ``EfficientUNet`` registers them (per module: parameters, then buffers, then children)."""
    m = config.model
    keys = ["_dummy", "model.coords"]
    if m.coord_encoding == "fourier":
        keys += ["model.coords_encoding.freqs", "model.coords_encoding.phase"]
    keys += [f"model.time_embedding.{i}.{p}" for i in (1, 3) for p in ("weight", "bias")]
    keys += ["model.in_conv.weight", "model.in_conv.bias"]
    wb = ("weight", "bias")
    levels = m.num_levels
    widths = [m.base_channels] + [m.base_channels * c for c in m.channel_multipliers]

    def block(side: str, k: int) -> list[str]:
        b = f"model.{side}_block{k}"
        out = []
        if side == "d" and k > 1:
            out += [f"{b}.downsample.0.{p}" for p in wb] + [f"{b}.downsample.1.kernel"]
        for i in range(m.blocks_per_level[k - 1]):
            r = f"{b}.residual_blocks.{i}"
            out += [f"{r}.scale"] + [f"{r}.{layer}.{p}" for layer in ("norm1", "conv1", "norm2.proj.1", "conv2") for p in wb]
            if side == "d":
                cin = widths[k] if (i or k > 1) else widths[0]
                cout = widths[k]
            else:
                cin = (widths[k] if k == levels else 2 * widths[k]) if i == 0 else widths[k - 1]
                cout = widths[k - 1]
            if cin != cout:
                out += [f"{r}.skip.{p}" for p in wb]
        if m.attention_levels[k - 1]:
            a = f"{b}.self_attn_block"
            out += [f"{a}.scale", f"{a}.norm.weight", f"{a}.norm.bias", f"{a}.attn.in_proj_weight",
                    f"{a}.attn.in_proj_bias", f"{a}.attn.out_proj.weight", f"{a}.attn.out_proj.bias"]
        if side == "u" and k > 1:
            out += [f"{b}.upsample.0.kernel"] + [f"{b}.upsample.1.{p}" for p in wb]
        return out

    for k in range(1, levels + 1):
        keys += block("d", k)
    for k in range(levels, 0, -1):
        keys += block("u", k)
    return keys + ["model.out_conv.weight", "model.out_conv.bias"]
