"""The model shipped in the package restores and upsamples a real KITTI scan out of the box."""

import jax
import numpy as np

from helpers import FIXTURES
from lidarup_jax import sampling
from lidarup_jax.checkpoint import read_meta, restore_params
from lidarup_jax.cli import default_checkpoint_path
from lidarup_jax.data.formats import read_kitti_bin
from lidarup_jax.projection import scan_to_image


def test_shipped_model_upsamples_a_real_scan():
    path = default_checkpoint_path()
    params = restore_params(path)
    assert params.config.name == "tiny" and (params.config.image.height, params.config.image.width) == (64, 1024)
    assert "synthetic" in read_meta(path)["extra"]["note"]
    truth = scan_to_image(read_kitti_bin(FIXTURES / "lidar" / "kitti_hdl64e" / "odometry00_000015.bin"), params.config.image)
    out = np.asarray(sampling.upsample(params, truth[::4], steps=4, key=jax.random.key(0)))
    np.testing.assert_array_equal(out[::4], truth[::4])
    assert np.all(np.isfinite(out)) and np.abs(out).max() <= 1.01  # x0 is clamped; the last step adds sigma(15) ~ 5e-4 noise
    # generated rows resemble the scan: most generated pixels are valid where the truth is valid
    gen = np.arange(64) % 4 != 0
    valid_truth = truth[gen, :, 0] > -1
    valid_out = out[gen, :, 0] > -0.99
    assert (valid_out & valid_truth).sum() > 0.7 * valid_truth.sum()
