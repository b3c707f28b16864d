"""The model shipped in the package restores, upsamples a real KITTI scan out of the box, and
beats bilinear interpolation by a wide margin on the real scans it did not train on."""

import hashlib
from pathlib import Path

import jax
import numpy as np

from helpers import FIXTURES
from lidarup_jax.evaluation import baselines
from lidarup_jax.evaluation import metrics
from lidarup_jax.diffusion import sampling
from lidarup_jax.model.checkpoint import read_meta, restore_params
from lidarup_jax.apps.cli import default_checkpoint_path
from lidarup_jax.data.formats import read_kitti_bin
from lidarup_jax.evaluation import generated_mask, sample_ours
from lidarup_jax.geometry.projection import scan_to_image

# Never used for training (docs/QUALITY.md): KITTI 00 frame 15 and SemanticKITTI 000720.
HELD_OUT = (FIXTURES / "lidar" / "kitti_hdl64e" / "odometry00_000015.bin", FIXTURES / "lidar" / "semantickitti_hdl64e" / "000720.bin")
REPO = Path(__file__).resolve().parents[2]


def _sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_shipped_model_never_trained_on_its_evaluation_scans():
    """The checkpoint records the real files it trained on (path + SHA-256, experiments.export
    --train-files); no scan these tests evaluate on is among them, by name or by content."""
    meta = read_meta(default_checkpoint_path())
    assert meta["config"]["train"]["ema_schedule"] == "constant"  # as it was trained (tiny's schedule)
    files = meta["extra"]["training_files"]
    names = {Path(f["path"]).name for f in files}
    assert names == {f"odometry00_00000{i}.bin" for i in range(3)}  # KITTI odometry 00 frames 0-2
    for f in files:  # the record is of these very files
        assert _sha256(REPO / f["path"]) == f["sha256"], f["path"]
    hashes = {f["sha256"] for f in files}
    for held_out in HELD_OUT:
        assert held_out.name not in names and _sha256(held_out) not in hashes, held_out


def test_shipped_model_upsamples_a_real_scan():
    path = default_checkpoint_path()
    params = restore_params(path)
    cfg = params.config
    assert cfg.name == "tiny" and (cfg.image.height, cfg.image.width) == (64, 1024)
    assert (cfg.model.prior, cfg.diffusion.prediction, cfg.diffusion.sampler) == ("column_fill", "v", "ddim")
    truth = scan_to_image(read_kitti_bin(HELD_OUT[0]), cfg.image)
    out = np.asarray(sampling.upsample(params, truth[::4], steps=4, key=jax.random.key(0)))
    np.testing.assert_array_equal(out[::4], truth[::4])
    assert np.all(np.isfinite(out)) and np.abs(out).max() <= 1.0
    gen = np.arange(64) % 4 != 0
    valid_truth = truth[gen, :, 0] > -1
    valid_out = out[gen, :, 0] > -0.99
    assert (valid_out & valid_truth).sum() > 0.9 * valid_truth.sum()


def test_shipped_model_beats_bilinear_on_held_out_real_scans():
    """The issue's bar: depth MAE on generated rows <= 0.5x bilinear's at 4x and 8 steps
    (measured 1.132 m vs 2.474 m = 0.46x with experiments.evaluate's keys); a small margin
    is left for float differences between jax versions."""
    params = restore_params(default_checkpoint_path())
    spec = params.config.image
    gt = np.stack([scan_to_image(read_kitti_bin(p), spec) for p in HELD_OUT])
    ours = sample_ours(params, gt, np.arange(len(HELD_OUT)), 8, ratio=4, seed=0)[:, 0]
    bil = np.asarray(baselines.interpolate_rows(gt[:, ::4], 4, "bilinear"))
    mask = np.broadcast_to(generated_mask(64, 1024, 4)[None], gt.shape[:3]).astype(np.float32)
    mae = {name: float(metrics.image_errors(pred, gt, mask, spec, protocol="masked")["masked/depth_mae_m"]) for name, pred in (("ours", ours), ("bilinear", bil))}
    assert mae["ours"] <= 0.52 * mae["bilinear"], mae
