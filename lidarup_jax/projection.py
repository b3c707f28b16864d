"""Points <-> range images (R2DM "spherical" projection).

This file is being completed; `ray_angles` is the fixed interface used by the model.
"""

from __future__ import annotations

import numpy as np

from lidarup_jax.config import ImageSpec


def elevation_table_deg(spec: ImageSpec) -> np.ndarray:
    """(H,) float64 elevation of each row in degrees, top row first.

    Linear table (R2DM): elevation_i = top - fov * i / H; a per-beam table when
    `spec.beam_elevations_deg` is set.
    """
    if spec.beam_elevations_deg is not None:
        return np.asarray(spec.beam_elevations_deg, dtype=np.float64)
    i = np.arange(spec.height, dtype=np.float64)
    return spec.elevation_top_deg - spec.fov_deg * i / spec.height


def azimuth_table_deg(spec: ImageSpec) -> np.ndarray:
    """(W,) float64 azimuth of each column in degrees: 180 - 360 * j / W."""
    j = np.arange(spec.width, dtype=np.float64)
    return 180.0 - 360.0 * j / spec.width


def ray_angles(spec: ImageSpec) -> np.ndarray:
    """(H, W, 2) float32 ray-angle table in radians: [..., 0] elevation, [..., 1] azimuth."""
    elev = np.deg2rad(elevation_table_deg(spec))
    azim = np.deg2rad(azimuth_table_deg(spec))
    table = np.stack(np.broadcast_arrays(elev[:, None], azim[None, :]), axis=-1)
    return table.astype(np.float32)
