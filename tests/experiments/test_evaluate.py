"""`python -m experiments.evaluate`: the files it writes, its numbers, labels and one-line errors."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax import evaluation
from lidarup_jax.data.sources import BinDirectorySource
from lidarup_jax.evaluation import baselines, metrics
from lidarup_jax.model.checkpoint import save_checkpoint
from lidarup_jax.model.config import ImageSpec
from lidarup_jax.model.denoiser import init_params

from experiments import evaluate as cli
from helpers import FIXTURES, micro_config

KITTI = FIXTURES / "lidar" / "kitti_hdl64e"
SEMANTIC = FIXTURES / "lidar" / "semantickitti_hdl64e"
SMALL = ImageSpec(height=16, width=64)


@pytest.fixture(scope="module")
def checkpoints(micro_params, tmp_path_factory):
    """The conditional micro model (conftest) and an unconditional one with non-zero output layers."""
    r2dm = init_params(micro_config("r2dm"), jax.random.key(0))
    r2dm = r2dm.replace(weights=jax.tree_util.tree_map(lambda w: w + 0.01 * jnp.cos(jnp.arange(w.size).reshape(w.shape)), r2dm.weights))
    root = tmp_path_factory.mktemp("ckpt")
    return {name: str(save_checkpoint(root / name, p)) for name, p in (("c", micro_params), ("r2dm", r2dm))}


@pytest.fixture(scope="module")
def kitti_small():
    """The real KITTI fixture scans projected at the micro model's 16x64 spec."""
    return BinDirectorySource(KITTI, SMALL)


@pytest.fixture(scope="module")
def cli_run(checkpoints, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    argv = [
        "--checkpoint", checkpoints["c"], "--r2dm-checkpoint", checkpoints["r2dm"], "--scans-dir", str(KITTI),
        "--max-scans", "3", "--ratio", "4", "--steps", "1", "2", "--methods", "nearest", "bilinear", "bicubic", "ours", "r2dm",
        "--repaint-steps", "2", "--resamples", "2", "--batch-size", "2", "--figure-scans", "1", "--out", str(out), "--quiet",
    ]  # fmt: skip
    assert cli.main(argv) == 0
    return out


def test_cli_results_json_has_every_method_protocol_and_metric(cli_run, kitti_small):
    res = json.loads((cli_run / "results.json").read_text())
    methods = res["methods"]
    assert list(methods) == ["nearest", "bilinear", "bicubic", "ours@1", "ours@2", "r2dm"]
    keys = ("depth_mae_m", "depth_rmse_m", "reflectance_mae", "reflectance_rmse", "chamfer_mean_m",
            "chamfer_tulip_m2", "voxel_tulip_f1", "voxel_iln_iou", "fscore_0.1m")  # fmt: skip
    for name, entry in methods.items():
        for protocol in ("seed", "masked"):
            for k in keys:
                v = entry[protocol][k]
                assert isinstance(v, float) and math.isfinite(v), (name, protocol, k, v)
            assert entry[protocol]["num_scans"] == 3
        assert entry["info"]["nfe"] >= 0
    assert methods["ours@2"]["info"]["steps"] == 2 and methods["ours@2"]["info"]["nfe"] == 2
    # R2DM ran RePaint with an unconditional micro checkpoint: 2 steps x 2 resamples -> 3 NFE
    assert methods["r2dm"]["info"]["nfe"] == evaluation.repaint_nfe(2, 2, 1) == 3
    assert res["meta"]["num_scans"] == 3 and res["meta"]["image"]["height"] == 16
    # masked counts exactly the generated pixels with a valid ground truth
    gt = np.stack([kitti_small[i]["image"] for i in range(3)])
    gen = evaluation.generated_mask(16, 64, 4)
    expected = int(((gt[..., 0] > -1) & gen[None]).sum())
    assert methods["bilinear"]["masked"]["num_pixels"] == expected
    assert methods["bilinear"]["seed"]["num_pixels"] == 3 * 16 * 64


def test_cli_numbers_are_the_metrics_of_the_documented_inputs(cli_run, kitti_small):
    """The baseline entry equals metrics.image_errors of interpolate_rows(rows 0, r, 2r, ...)."""
    res = json.loads((cli_run / "results.json").read_text())
    gt = np.stack([kitti_small[i]["image"] for i in range(3)])
    pred = baselines.interpolate_rows(gt[:, ::4], 4, "bicubic")
    mask = np.broadcast_to(evaluation.generated_mask(16, 64, 4)[None], gt.shape[:3])
    for protocol in ("seed", "masked"):
        direct = metrics.image_errors(pred, gt, mask, SMALL, protocol=protocol)
        got = res["methods"]["bicubic"][protocol]
        for k in ("depth_mae_m", "depth_rmse_m", "reflectance_mae", "reflectance_rmse"):
            np.testing.assert_allclose(got[k], float(direct[f"{protocol}/{k}"]), rtol=1e-6)


def test_cli_markdown_table_and_figures(cli_run):
    md = (cli_run / "results.md").read_text()
    for protocol in ("seed", "masked"):
        assert f"## Protocol `{protocol}`" in md
    sections = md.split("## Protocol")[1:]
    assert len(sections) == 2
    for section in sections:
        rows = [line for line in section.splitlines() if line.startswith("| I")]
        labels = [r.split("|")[2].strip() for r in rows]
        assert labels == ["Nearest-neighbor", "Bilinear", "Bicubic", "Ours", "Ours", "R2DM (RePaint)"]
        assert "Depth MAE [m]" in section and "Refl. RMSE" in section and "Chamfer [m]" in section
    figures = sorted(p.name for p in (cli_run / "figures").iterdir())
    assert figures == ["scan_00.png", "steps_masked.png", "steps_seed.png"]
    for name in figures:
        data = (cli_run / "figures" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000



def test_cli_semantickitti_labels_and_segmenter(tmp_path):
    out = tmp_path / "sk"
    argv = ["--scans-dir", str(SEMANTIC), "--methods", "nearest", "bilinear", "--segmenter",
            "lidarup_jax.evaluation:height_segmenter", "--no-point-metrics", "--no-figures", "--out", str(out), "--quiet"]  # fmt: skip
    assert cli.main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["meta"]["scans_with_labels"] == 1 and res["meta"]["image"]["width"] == 1024
    for protocol in ("seed", "masked"):
        entry = res["methods"]["bilinear"][protocol]
        assert 0.0 < entry["miou_pct"] <= 100.0 and 0.0 < entry["miou_gt_labels_pct"] <= 100.0
        assert len(entry["iou_per_class_gt_labels"]) == 20
    assert "IoU % (labels)" in (out / "results.md").read_text()



@pytest.mark.parametrize(
    "argv, message",
    [
        (["--checkpoint", "/nonexistent/ckpt", "--synthetic", "1", "--methods", "ours"], "no such checkpoint"),
        (["--synthetic", "1", "--methods", "nearest", "splines"], "unknown method"),
        (["--synthetic", "1", "--methods", "ours"], "needs --checkpoint"),
        (["--synthetic", "1", "--samples", "1", "--filter-std", "0.05"], "needs --samples >= 2"),
    ],
)
def test_cli_errors_are_one_line(argv, message, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv + ["--out", str(tmp_path / "o")])
    text = str(exc.value.code)
    assert message in text and "\n" not in text


def test_cli_empty_scans_dir_is_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as exc:
        cli.main(["--scans-dir", str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    text = str(exc.value.code)
    assert "no .bin scans" in text and "\n" not in text



def test_cli_scan_files_across_directories(tmp_path):
    files = [str(KITTI / "odometry00_000015.bin"), str(SEMANTIC / "000720.bin")]
    argv = ["--scan-files", *files, "--methods", "nearest", "fill", "--no-point-metrics", "--no-figures", "--out", str(tmp_path), "--quiet"]
    assert cli.main(argv) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["methods"]["fill"]["masked"]["num_scans"] == 2
    assert "odometry00_000015.bin, 000720.bin" in (tmp_path / "results.md").read_text()
    with pytest.raises(SystemExit, match="--scan-files: .*nope.bin is not a file"):
        cli.main(["--scan-files", str(tmp_path / "nope.bin"), "--out", str(tmp_path / "o"), "--quiet"])
