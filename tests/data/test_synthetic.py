"""Tests for lidarup_jax.data.synthetic: the built-in procedural LiDAR scans.

The realism test compares range-image statistics of synthetic HDL-64E scans with the real KITTI
HDL-64E scans in tests/fixtures/lidar (4 KITTI odometry frames of sequence 00 and 1 SemanticKITTI
frame), projected with the default 64x1024 ImageSpec.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from lidarup_jax.model.config import ImageSpec
from lidarup_jax.data import synthetic
from lidarup_jax.data.synthetic import synthetic_scan
from lidarup_jax.data.synthetic.layout import build_scene
from lidarup_jax.data.synthetic.lidar import sensor_model
from lidarup_jax.geometry.projection import points_to_depth_reflectance
from lidarup_jax.geometry.sensors import SENSOR_NAMES, get_sensor

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lidar"
REAL_FILES = sorted((FIXTURES / "kitti_hdl64e").glob("*.bin")) + sorted((FIXTURES / "semantickitti_hdl64e").glob("*.bin"))
SEEDS = range(8)
DEPTH_BINS = np.geomspace(1.45, 80.0, 21)  # log-spaced over the kept range
REFL_BINS = np.linspace(0.0, 1.0, 21)

# sha256 (first 16 hex digits) of the generator's output, recorded with the code as it was before
# synthetic.py was split into the synthetic/ package (numpy 2.4, x86-64): the split, and any
# later clean-up, must leave every scan bit for bit the same. A deliberate change of the
# generator updates these digests (and says why in its commit).
DIGEST_SCANS_0_7 = "8ce7788a343f1a94"          # hdl64e, seeds 0..7 (the `synthetic_scans` fixture)
DIGEST_SCANS_NEG3_HUGE = "45b11348794ca911"    # hdl64e, seeds -3 and 2**70
DIGEST_SCENES_8_39 = "60b7dd8fc236c8e8"        # the primitive tables of the hdl64e scenes 8..39
DIGEST_OTHER_SENSORS = {                       # seed 1 on every other preset
    "hdl32e": "f53a43398669c5de", "vlp16": "e69fa0e7925821ac", "vlp32c": "194c8cecf53dccff",
    "os1-64": "e0b538745481d72d", "os1-128": "898a0cf287732076", "os0-32": "303a20fa5f2fa49c",
    "os0-64": "1f40f52e4746591b", "os0-128": "81a11e438066b106", "os2-32": "b27f3b2dd23c7ff5",
    "os2-64": "637f9c083685609b", "os2-128": "03e0e5eb54837aed",
}


def _digest(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _image_stats(points: np.ndarray) -> dict:
    depth, refl = points_to_depth_reflectance(points, ImageSpec())
    valid = depth > 0
    n = valid.sum()
    return {
        "valid": valid.mean(),
        "rows": valid.mean(axis=1),
        "depth_hist": np.histogram(depth[valid], DEPTH_BINS)[0] / n,
        "refl_hist": np.histogram(refl[valid], REFL_BINS)[0] / n,
    }


def _mean(stats: list[dict], key: str) -> np.ndarray:
    return np.mean([s[key] for s in stats], axis=0)


def _tv(p: np.ndarray, q: np.ndarray) -> float:
    """Total-variation distance between two histograms (0 = equal, 1 = disjoint)."""
    return 0.5 * float(np.abs(p - q).sum())


@pytest.fixture(scope="module")
def synthetic_scans() -> list[np.ndarray]:
    return [synthetic_scan(s) for s in SEEDS]


@pytest.fixture(scope="module")
def real_scans() -> list[np.ndarray]:
    assert len(REAL_FILES) == 5, f"expected the 5 real HDL-64E fixtures in {FIXTURES}"
    return [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in REAL_FILES]


def test_scan_is_a_kitti_format_point_cloud(synthetic_scans):
    for pts in synthetic_scans[:3]:
        assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 4
        assert 90_000 <= len(pts) <= 135_000  # KITTI HDL-64E scans have ~120k points
        assert np.isfinite(pts).all()
        rng_m = np.linalg.norm(pts[:, :3], axis=1)
        assert rng_m.min() >= 0.9 and rng_m.max() <= 120.0
        refl = pts[:, 3]
        assert refl.min() >= 0.0 and refl.max() <= 1.0
        np.testing.assert_allclose(refl * 100, np.round(refl * 100), atol=1e-3)  # 0.01 steps, as KITTI


def test_same_seed_same_scan_and_seeds_differ(synthetic_scans):
    a = synthetic_scans[3]
    np.testing.assert_array_equal(synthetic_scan(np.int64(3)), a)
    huge = synthetic_scan(2**70)
    others = [synthetic_scans[4], synthetic_scan(-3), huge]
    for other in others:
        assert other.shape != a.shape or not np.array_equal(other, a)
    np.testing.assert_array_equal(synthetic_scan(2**70), huge)
    assert _digest(others[1:]) == DIGEST_SCANS_NEG3_HUGE


def test_scans_and_scenes_are_bit_identical_to_the_recorded_generator(synthetic_scans):
    assert _digest(synthetic_scans) == DIGEST_SCANS_0_7
    scenes = [build_scene(synthetic._rng(seed), sensor_model("hdl64e")) for seed in range(8, 40)]
    assert {sc.style for sc in scenes} == {"urban", "residential", "suburban", "rural"}
    assert _digest([table for sc in scenes for table in sc.arrays()]) == DIGEST_SCENES_8_39


def test_bad_seed_or_sensor_raises_clear_error():
    for bad in (1.5, "3", None):
        with pytest.raises(ValueError, match="seed"):
            synthetic_scan(bad)
    with pytest.raises(ValueError) as err:
        synthetic_scan(0, sensor="hdl128x")
    for name in SENSOR_NAMES:
        assert name in str(err.value)


def test_points_come_ring_by_ring_like_kitti(synthetic_scans):
    """Beam-major order, each beam one turn in azimuth: the KITTI ring recovery finds 64 rings."""
    pts = synthetic_scans[0].astype(np.float64)
    az = np.arctan2(pts[:, 1], pts[:, 0])
    step = np.mod(np.diff(az) + np.pi, 2 * np.pi) - np.pi
    turns = np.floor((az[0] + np.concatenate([[0.0], np.cumsum(step)])) / (2 * np.pi) + 0.02)
    assert int(turns.max() - turns.min()) + 1 == 64


def test_road_is_at_kitti_mounting_height(synthetic_scans, real_scans):
    """Ground returns of the steep lower beams sit ~1.75 m below the sensor, as in KITTI."""

    def ground_z(pts):
        d = np.linalg.norm(pts[:, :3], axis=1)
        steep = pts[:, 2] / d < np.sin(np.deg2rad(-15.0))
        return np.median(pts[steep, 2])

    real = np.median([ground_z(p) for p in real_scans])
    syn = np.median([ground_z(p) for p in synthetic_scans])
    assert abs(syn - real) < 0.1, (syn, real)


def test_range_image_statistics_match_real_kitti(synthetic_scans, real_scans):
    """Synthetic vs real KITTI range images (64x1024), averaged over 8 seeds and 5 real scans.

    Tolerances: the real scans' own spread sets the scale. KITTI sequence 00 vs the SemanticKITTI
    frame (a different drive) differ by depth-histogram TV 0.078, reflectance-histogram TV 0.105,
    per-row valid-fraction MAE 0.054 and per-row correlation 0.954. The synthetic mean measured
    0.06 / 0.08 / 0.035 / 0.98 against the real mean when this test was written (valid fraction
    0.781 vs 0.785); the bounds below allow about one real-vs-real distance, and fail for a wrong
    beam table (row pattern), a missing ego-car mask, the wrong mounting height or scenes that
    are too open / too cluttered.
    """
    syn = [_image_stats(p) for p in synthetic_scans]
    real = [_image_stats(p) for p in real_scans]
    assert abs(_mean(syn, "valid") - _mean(real, "valid")) <= 0.05
    assert _tv(_mean(syn, "depth_hist"), _mean(real, "depth_hist")) <= 0.10
    assert _tv(_mean(syn, "refl_hist"), _mean(real, "refl_hist")) <= 0.12
    rows_syn, rows_real = _mean(syn, "rows"), _mean(real, "rows")
    assert np.abs(rows_syn - rows_real).mean() <= 0.06
    assert np.corrcoef(rows_syn, rows_real)[0, 1] >= 0.9
    # No single scene is degenerate (empty or a wall all around).
    assert all(0.6 <= s["valid"] <= 0.9 for s in syn)


@pytest.mark.parametrize("name", [n for n in SENSOR_NAMES if n != "hdl64e"])
def test_other_sensors_use_their_preset_beams(name):
    sensor = get_sensor(name)
    pts = synthetic_scan(1, sensor=name)
    assert pts.dtype == np.float32 and pts.shape[1] == 4 and np.isfinite(pts).all()
    steps = round(360.0 / sensor.horizontal_resolution_deg)
    assert 0.4 * sensor.beams * steps <= len(pts) <= sensor.beams * steps
    # Seen from the sensor's optical centre, every point lies on one of the preset's beams ...
    rel = pts[:, :3].astype(np.float64) - np.asarray(sensor.origin_m)
    elev = np.degrees(np.arcsin(rel[:, 2] / np.linalg.norm(rel, axis=1)))
    table = np.sort(sensor.beam_elevations_deg)
    i = np.clip(np.searchsorted(table, elev), 1, table.size - 1)
    nearest = np.minimum(np.abs(elev - table[i - 1]), np.abs(elev - table[i]))
    assert nearest.max() < 0.1
    # ... and every beam that clears the recording car returns points (its own row of the image).
    # The generic car body under the sensor (0.85 m below it, 2.2 m ahead) hides beams steeper
    # than about -21 deg, as a real roof-mounted OS0 (+-45 deg) sees its own car.
    depth, _ = points_to_depth_reflectance(pts, sensor)
    clear = np.asarray(sensor.elevation_table_deg()) > -20.0
    assert clear.sum() >= sensor.beams // 2
    assert (depth[clear] > 0).mean(axis=1).min() > 0.05
    np.testing.assert_array_equal(synthetic_scan(1, sensor=sensor), pts)  # a Sensor works too
    assert _digest([pts]) == DIGEST_OTHER_SENSORS[name]
