"""numpy files: ``.npy`` (N, >=4) arrays and ``.npz`` archives (``points``, or ``xyz`` flat or organised)."""

from __future__ import annotations

import numpy as np

from lidarup_jax.data.formats.common import PathLike, PointCloudFormatError, read_bytes


def _load_numpy(path: PathLike):
    read_bytes(path)  # uniform "no such file" / "empty file" errors
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise PointCloudFormatError(path, f"not a readable numpy file ({err})") from None


def _columns_to_fields(path: PathLike, arr: np.ndarray, what: str) -> dict:
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise PointCloudFormatError(path, f"{what} must have shape (N, >=4) = x, y, z, reflectance, ...; got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) and not np.issubdtype(arr.dtype, np.complexfloating)):
        raise PointCloudFormatError(path, f"{what} must be a real numeric array, got dtype {arr.dtype}")
    fields = {"x": arr[:, 0], "y": arr[:, 1], "z": arr[:, 2]}
    if arr.shape[1] >= 4:
        fields["reflectance"] = arr[:, 3]
    for k in range(4, arr.shape[1]):
        fields[f"column_{k}"] = arr[:, k]
    return fields


def read_npy(path: PathLike):
    arr = _load_numpy(path)
    if not isinstance(arr, np.ndarray):
        raise PointCloudFormatError(path, "expected a .npy array, found an .npz archive")
    return _columns_to_fields(path, arr, "the .npy array"), None


def read_npz(path: PathLike):
    archive = _load_numpy(path)
    if isinstance(archive, np.ndarray):
        raise PointCloudFormatError(path, "expected an .npz archive, found a .npy array")
    with archive:
        arrays = {k: archive[k] for k in archive.files}
    if "points" in arrays:
        fields = _columns_to_fields(path, arrays.pop("points"), "array 'points'")
        n = fields["x"].shape[0]
        for key, value in arrays.items():
            if value.ndim == 1 and value.shape[0] == n and key.lower() not in fields:
                fields[key] = value
        return fields, None
    if "xyz" not in arrays:
        raise PointCloudFormatError(
            path, f"npz needs an array 'points' (N, >=4) or 'xyz' (N, 3) / (H, W, 3); it has {sorted(arrays)}"
        )
    xyz = arrays.pop("xyz")
    if xyz.ndim not in (2, 3) or xyz.shape[-1] != 3:
        raise PointCloudFormatError(path, f"array 'xyz' must have shape (N, 3) or (H, W, 3), got {xyz.shape}")
    lead = xyz.shape[:-1]
    if xyz.ndim == 3:
        rng = arrays.get("range_mm", arrays.get("range"))
        if rng is not None and rng.shape == lead:
            keep = rng.reshape(-1) > 0
        else:
            keep = np.any(xyz.reshape(-1, 3) != 0, axis=1)
    else:
        keep = np.ones(lead[0], dtype=bool)
    flat = xyz.reshape(-1, 3)[keep]
    fields = {"x": flat[:, 0], "y": flat[:, 1], "z": flat[:, 2]}
    for key, value in arrays.items():
        if value.shape == lead and key.lower() not in fields:
            fields[key] = value.reshape(-1)[keep]
    return fields, None
