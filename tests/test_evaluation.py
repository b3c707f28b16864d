"""Evaluation pipeline and `python -m experiments.evaluate`: outputs, determinism, known answers, errors."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax import baselines, evaluation, metrics, sampling
from lidarup_jax.checkpoint import save_checkpoint
from lidarup_jax.config import ImageSpec
from lidarup_jax.data.sources import BinDirectorySource
from lidarup_jax.model import init_params

from experiments import evaluate as cli
from helpers import FIXTURES, micro_config

KITTI = FIXTURES / "lidar" / "kitti_hdl64e"
SEMANTIC = FIXTURES / "lidar" / "semantickitti_hdl64e"
SMALL = ImageSpec(height=16, width=64)


def _nonzero(params):
    # the output layers start at zero; give every weight a value so samples depend on the network
    return params.replace(weights=jax.tree_util.tree_map(lambda w: w + 0.01 * jnp.cos(jnp.arange(w.size).reshape(w.shape)), params.weights))


@pytest.fixture(scope="module")
def models():
    return {name: _nonzero(init_params(micro_config(name), jax.random.key(0))) for name in ("c", "r2dm")}


@pytest.fixture(scope="module")
def checkpoints(models, tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    return {name: str(save_checkpoint(root / name, p)) for name, p in models.items()}


@pytest.fixture(scope="module")
def kitti_small():
    """The real KITTI fixture scans projected at the micro model's 16x64 spec."""
    return BinDirectorySource(KITTI, SMALL)


def _numbers(tree, prefix=""):
    """Flatten nested dicts into {path: float} for the numeric leaves (lists skipped)."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_numbers(v, f"{prefix}{k}/"))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[f"{prefix}{k}"] = float(v)
    return out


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


def _eval(models, source, **kw):
    settings = evaluation.EvalSettings(**{"methods": ("bilinear", "ours"), "steps": (1,), "example_scans": 3, **kw})
    return evaluation.evaluate(source, settings, params=models["c"], progress=False, log=lambda m: None)


@pytest.fixture(scope="module")
def three_with_samples(models, kitti_small):
    """3 scans in one batch, 2 samples each, std filter (shapes shared by two tests: one compile)."""
    return _eval(models, kitti_small, batch_size=3, max_scans=3, samples=2, filter_std=0.05)


def test_results_do_not_depend_on_batch_size_and_follow_the_seed(models, kitti_small, three_with_samples):
    two = _eval(models, kitti_small, batch_size=2, max_scans=3)  # batches of 2 and 1 (padded)
    a = {k: v for k, v in _numbers(two.results["methods"]["ours@1"]).items() if "seconds" not in k}
    b = _numbers(three_with_samples.results["methods"]["ours@1"])
    assert a.keys() <= b.keys()
    for k in a:  # also: adding --samples does not change the single-sample entry (it is sample 0)
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=k)
    # scan i is what sampling.upsample gives for its documented key
    keys = jnp.stack([evaluation.sample_key(0, "ours", ex["index"]) for ex in two.examples])
    sparse = np.stack([ex["gt"][::4] for ex in two.examples])
    ref = np.asarray(sampling.upsample(models["c"], sparse, 1, key=keys))
    np.testing.assert_allclose(np.stack([ex["preds"]["ours@1"] for ex in two.examples]), ref, atol=1e-5)
    other = _eval(models, kitti_small, batch_size=2, max_scans=3, seed=1)
    assert other.results["methods"]["ours@1"]["seed"]["depth_mae_m"] != a["seed/depth_mae_m"]
    assert other.results["methods"]["bilinear"]["seed"] == two.results["methods"]["bilinear"]["seed"]


def test_uncertainty_entries_and_dropped_pixels(three_with_samples):
    out = three_with_samples
    m = out.results["methods"]
    assert {"ours@1", "ours@1/mean2", "ours@1/mean2/filtered"} <= set(m)
    frac = m["ours@1/mean2/filtered"]["info"]["dropped_fraction"]
    assert 0.0 < frac <= 1.0
    # dropped pixels leave the masked protocol: fewer pixels counted than for the unfiltered mean
    assert m["ours@1/mean2/filtered"]["masked"]["num_pixels"] < m["ours@1/mean2"]["masked"]["num_pixels"]
    assert m["ours@1/mean2/filtered"]["seed"]["num_pixels"] == m["ours@1/mean2"]["seed"]["num_pixels"]
    ex = out.examples[0]
    known = ~evaluation.generated_mask(16, 64, 4)
    np.testing.assert_array_equal(ex["preds"]["ours@1/mean2"][known], ex["gt"][known])
    assert np.all(ex["depth_std_m"]["ours@1/mean2"][known] == 0)
    filtered = ex["preds"]["ours@1/mean2/filtered"]
    assert np.any(np.all(filtered == -1, axis=-1) & ~np.all(ex["preds"]["ours@1/mean2"] == -1, axis=-1))


class _Labelled:
    """Scans with a raw SemanticKITTI label image: road (raw 40) below -1.2 m, building (raw 50) above."""

    def __init__(self, source, spec):
        self.source, self.spec = source, spec

    def __len__(self):
        return len(self.source)

    def __getitem__(self, i):
        el = dict(self.source[i])
        train = evaluation.height_segmenter(el["image"][None], self.spec)[0]
        el["label"] = np.select([train == 9, train == 13], [40, 50], 0).astype(np.int32)
        return el


def test_identical_prediction_scores_zero_error_and_perfect_iou(kitti_small):
    """ratio 1 keeps every row: every baseline is the ground truth itself."""
    seg = lambda img: evaluation.height_segmenter(img, SMALL)  # noqa: E731
    settings = evaluation.EvalSettings(ratio=1, methods=("nearest", "bicubic"), point_metrics=True, max_scans=2)
    out = evaluation.evaluate(_Labelled(kitti_small, SMALL), settings, spec=SMALL, segmenter=seg, progress=False, log=lambda m: None)
    for name in ("nearest", "bicubic"):
        seed = out.results["methods"][name]["seed"]
        assert seed["depth_mae_m"] == 0.0 and seed["reflectance_rmse"] == 0.0
        assert seed["chamfer_mean_m"] == 0.0 and seed["voxel_tulip_f1"] == 1.0
        assert seed["miou_present_pct"] == 100.0  # segmenter on prediction == on ground truth
        assert seed["miou_present_gt_labels_pct"] == 100.0  # raw 40 / 50 mapped to train ids 9 / 13
        assert seed["miou_pct"] == pytest.approx(100.0 * 3 / 20)  # unlabeled, road, building of 20 classes
    assert out.results["meta"]["scans_with_labels"] == 2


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


def test_project_labels_uses_the_image_pixel_rule():
    from lidarup_jax.data.formats import read_kitti_bin
    from lidarup_jax.projection import point_index_image, scan_to_image

    points = read_kitti_bin(SEMANTIC / "000720.bin")
    labels = np.arange(len(points), dtype=np.int32) + 1  # label = point id + 1
    img = scan_to_image(points, SMALL)
    lab = evaluation.project_labels(points, labels, SMALL, img)
    idx = point_index_image(points, SMALL)
    np.testing.assert_array_equal(lab, np.where(idx >= 0, idx + 1, 0))
    np.testing.assert_array_equal(lab > 0, img[..., 0] > -1)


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


def test_settings_reject_bad_values():
    with pytest.raises(ValueError, match="unknown method"):
        evaluation.EvalSettings(methods=("linear",))
    with pytest.raises(ValueError, match="samples >= 2"):
        evaluation.EvalSettings(filter_std=0.1)
    with pytest.raises(ValueError, match="needs a conditional checkpoint"):
        evaluation.evaluate([{"image": np.zeros((16, 64, 2), np.float32)}], evaluation.EvalSettings(methods=("ours",)), spec=SMALL)


def test_validity_aware_fill_baseline_on_real_scans():
    from lidarup_jax.prior import column_fill

    src = BinDirectorySource(KITTI, ImageSpec())  # full 64x1024 HDL-64E images
    settings = evaluation.EvalSettings(methods=("bilinear", "fill"), point_metrics=False, example_scans=1, max_scans=2)
    out = evaluation.evaluate(src, settings, spec=ImageSpec(), progress=False, log=lambda m: None)
    res = out.results["methods"]
    assert res["fill"]["info"]["group"] == "interpolation"
    gt = out.examples[0]["gt"][None]
    mask = np.broadcast_to(evaluation.generated_mask(64, 1024, 4)[None], (1, 64, 1024)).astype(np.float32)
    np.testing.assert_allclose(out.examples[0]["preds"]["fill"], np.asarray(column_fill(gt, mask, ImageSpec()))[0], rtol=0, atol=1e-6)
    # on real scans, not blending ray drops in is a large gain over plain bilinear (masked protocol)
    assert res["fill"]["masked"]["depth_mae_m"] < 0.5 * res["bilinear"]["masked"]["depth_mae_m"]
    assert "| Validity-aware linear |" in evaluation.results_to_markdown(out.results)


def test_cli_scan_files_across_directories(tmp_path):
    files = [str(KITTI / "odometry00_000015.bin"), str(SEMANTIC / "000720.bin")]
    argv = ["--scan-files", *files, "--methods", "nearest", "fill", "--no-point-metrics", "--no-figures", "--out", str(tmp_path), "--quiet"]
    assert cli.main(argv) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["methods"]["fill"]["masked"]["num_scans"] == 2
    assert "odometry00_000015.bin, 000720.bin" in (tmp_path / "results.md").read_text()
    with pytest.raises(SystemExit, match="--scan-files: .*nope.bin is not a file"):
        cli.main(["--scan-files", str(tmp_path / "nope.bin"), "--out", str(tmp_path / "o"), "--quiet"])
