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

# Never used for training: SemanticKITTI 000720 is in the scene split's val part (the campaign that
# made the shipped model trains on the train part only; the odometry 00 fixtures are train scans).
HELD_OUT = (FIXTURES / "lidar" / "semantickitti_hdl64e" / "000720.bin",)
REPO = Path(__file__).resolve().parents[2]


def _sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_shipped_model_never_trained_on_its_evaluation_scans():
    """The checkpoint records the real files it trained on (the split's train part: path in the
    gathered folder + SHA-256, `campaign export`); every one is a train-part line of the packaged
    split, and no scan these tests evaluate on is among them, by name or by content."""
    from lidarup_jax.data import splits

    meta = read_meta(default_checkpoint_path())
    files = meta["extra"]["training_files"]
    train = {(e.file, e.sha256) for e in splits.read_split() if e.part == "train"}
    assert {(f["path"], f["sha256"]) for f in files} == train
    hashes, names = {f["sha256"] for f in files}, {Path(f["path"]).name for f in files}
    for held_out in HELD_OUT:
        assert held_out.name not in names and _sha256(held_out) not in hashes, held_out
    assert meta["extra"]["chosen_on_validation"].startswith(f"ours@{meta['config']['sample_steps']}")


def test_shipped_model_upsamples_a_real_scan():
    path = default_checkpoint_path()
    params = restore_params(path)
    cfg = params.config
    assert (cfg.image.height, cfg.image.width) == (64, 1024)
    assert (cfg.model.prior, cfg.diffusion.prediction, cfg.diffusion.sampler) == ("column_fill", "x0", "ddim")
    assert cfg.model.validity_channel and cfg.model.image_channels == 2
    truth = scan_to_image(read_kitti_bin(HELD_OUT[0]), cfg.image)
    gen = np.arange(64) % 4 != 0
    valid_truth = truth[gen, :, 0] > -1
    for reading in ("drop", "keep"):
        out = np.asarray(sampling.upsample(params, truth[::4], steps=cfg.sample_steps, key=jax.random.key(0), reading=reading))
        np.testing.assert_array_equal(out[::4], truth[::4])
        assert np.all(np.isfinite(out)) and np.abs(out).max() <= 1.0
        covered = (out[gen, :, 0] > -0.99) & valid_truth
        # without drops every surface is filled; with them most, less the predicted ray drop
        assert covered.sum() > (0.97 if reading == "keep" else 0.8) * valid_truth.sum(), reading


def test_shipped_model_beats_fill_and_bilinear_on_a_held_out_real_scan():
    """At its own step count and read without drops, the shipped model's depth MAE on the
    generated rows of a val scan is below validity-aware linear interpolation's and far below
    bilinear's (measured with experiments.evaluate's keys; docs/QUALITY.md, issue 29)."""
    from lidarup_jax.diffusion.prior import column_fill

    params = restore_params(default_checkpoint_path())
    spec = params.config.image
    gt = np.stack([scan_to_image(read_kitti_bin(p), spec) for p in HELD_OUT])
    ours = sample_ours(params, gt, np.arange(len(HELD_OUT)), params.config.sample_steps, ratio=4, seed=0, reading="keep")[:, 0]
    bil = np.asarray(baselines.interpolate_rows(gt[:, ::4], 4, "bilinear"))
    mask = np.broadcast_to(generated_mask(64, 1024, 4)[None], gt.shape[:3]).astype(np.float32)
    fill = np.asarray(column_fill(gt, mask, spec))
    mae = {name: float(metrics.image_errors(pred, gt, mask, spec, protocol="masked")["masked/depth_mae_m"])
           for name, pred in (("ours", ours), ("bilinear", bil), ("fill", fill))}  # fmt: skip
    assert mae["ours"] < mae["fill"] and mae["ours"] <= 0.4 * mae["bilinear"], mae
