"""experiments.other_sensors: the command end to end on synthetic scans with micro models (no shared data)."""

import dataclasses

import jax
import numpy as np
import pytest
from helpers import micro_config

from experiments import other_sensors
from lidarup_jax.data.formats import write_points
from lidarup_jax.geometry.sensors import VLP32C_BEAM_ELEVATIONS_DEG
from lidarup_jax.model.config import ImageSpec
from lidarup_jax.model.denoiser import init_params
from lidarup_jax.regression import regression_config


def _wall_scan(elevations_deg, columns: int = 64, radius: float = 12.0) -> np.ndarray:
    """A cylinder wall of ``radius`` m around the sensor, one point per beam and column (N, 4)."""
    el = np.deg2rad(np.asarray(elevations_deg))[:, None]
    az = np.deg2rad(180.0 - 360.0 * (np.arange(columns) + 0.5) / columns)[None, :]
    el, az = np.broadcast_arrays(el, az)
    xyz = np.stack([radius * np.cos(az), radius * np.sin(az), radius * np.tan(el)], axis=-1).reshape(-1, 3)
    refl = np.full((xyz.shape[0], 1), 0.3)
    return np.concatenate([xyz, refl], axis=1).astype(np.float32)


@pytest.fixture(scope="module")
def _regression_model():
    """An untrained one-level 64x64 regression model: its zero last layer reproduces `fill` exactly
    (one small network keeps these tests fast; the diffusion path is `upsample_clouds`'s own tests')."""
    base = micro_config()
    small = dataclasses.replace(base, image=ImageSpec(height=64, width=64),
                                model=dataclasses.replace(base.model, channel_multipliers=(1,), attention_levels=(False,)))
    return init_params(regression_config(small), jax.random.key(0))


@pytest.fixture
def micro_models(monkeypatch, _regression_model):
    """The command's models replaced by the micro regression model alone."""
    models = {"regression": _regression_model}
    monkeypatch.setattr(other_sensors, "MODELS", tuple(models))
    monkeypatch.setattr(other_sensors, "load_model", lambda name: (models[name], f"<micro {name}>"))
    return models


def _shared_with_wall(tmp_path):
    shared = tmp_path / "shared"
    cadc = shared / "other_sensors" / "cadc_vlp32c"
    cadc.mkdir(parents=True)
    write_points(cadc / "scan_0.bin", _wall_scan(VLP32C_BEAM_ELEVATIONS_DEG), fmt="kitti")
    return shared


def test_regression_rows_equal_fill_and_real_rows_are_kept(tmp_path, micro_models):
    """The untrained regression model outputs `fill`: identical statistics; its real rows are the
    scan's own, the horizontal beam seeing the wall at its 12 m."""
    res = other_sensors.run_sparse_case(other_sensors.CASES[2], _shared_with_wall(tmp_path), micro_models)
    s = res["scans"][0]["summary"]
    assert s["regression"]["steps"] == pytest.approx(s["fill"]["steps"], nan_ok=True)
    assert s["regression"]["generated"] == pytest.approx(s["fill"]["generated"], nan_ok=True)
    assert s["regression"]["real"] == pytest.approx(s["fill"]["real"])
    assert s["fill"]["real"]["return_fraction"] == 1.0  # every beam of the wall returns
    real_depth = np.sort(res["scans"][0]["rows"]["fill"]["median_depth_m"][::2])
    assert real_depth[0] == pytest.approx(12.0, rel=1e-3)
    assert res["clouds"]["regression"].num_generated > 0


def test_command_writes_markdown_and_figure(tmp_path, micro_models):
    shared = _shared_with_wall(tmp_path)
    out = tmp_path / "docs" / "other_sensors"
    rc = other_sensors.main(["--shared", str(shared), "--out", str(out), "--cases", "vlp32c_cadc", "hdl32e_koide",
                             "--no-cli-check"])
    assert rc == 0
    md = (tmp_path / "docs" / "other_sensors.md").read_text()
    assert "## Velodyne VLP-32C, CADC (.bin)" in md
    assert "`other_sensors/cadc_vlp32c/scan_0.bin`" in md and "2,048 points in" in md
    assert "| real rows | 1.000 |" in md
    assert "Not run: no file matches other_sensors/hdl32e_koide/*.pcd" in md
    assert "![vlp32c_cadc](other_sensors/vlp32c_cadc.png)" in md
    png = out / "vlp32c_cadc.png"
    assert png.stat().st_size < 150_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
