"""`lidarup_jax.data.parts.load_part`: one part of a scene split as range images."""

import numpy as np
import pytest

from helpers import micro_config, write_synthetic_split
from lidarup_jax.data import splits
from lidarup_jax.data.parts import load_part

SPEC = micro_config("c").image


def test_load_part_projects_the_parts_scans_in_split_order(tmp_path):
    split = write_synthetic_split(tmp_path, parts=("train", "val", "train"))
    images, names = load_part("train", tmp_path, SPEC, split)
    assert names == ["s0.bin", "s2.bin"] and images.shape == (2, SPEC.height, SPEC.width, 2) and images.dtype == np.float32
    assert np.all(images >= -1.0) and np.all(images <= 1.0) and (images[..., 0] > -1.0).mean() > 0.3


def test_a_missing_scan_names_the_gather_command(tmp_path):
    split = write_synthetic_split(tmp_path, parts=("train", "val"))
    (tmp_path / "scans" / "s1.bin").unlink()
    with pytest.raises(splits.SplitError, match="experiments.gather_real"):
        load_part("val", tmp_path, SPEC, split)
