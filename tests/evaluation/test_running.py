"""`lidarup_jax.evaluation.evaluate`: determinism, known answers, uncertainty entries, labels, errors."""

import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax import evaluation
from lidarup_jax.data.formats import read_kitti_bin
from lidarup_jax.data.sources import BinDirectorySource
from lidarup_jax.diffusion import sampling
from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.evaluation.methods import REGISTRY, Method, Prediction
from lidarup_jax.geometry.projection import point_index_image, scan_to_image
from lidarup_jax.model.config import ImageSpec

from helpers import FIXTURES

KITTI = FIXTURES / "lidar" / "kitti_hdl64e"
SEMANTIC = FIXTURES / "lidar" / "semantickitti_hdl64e"
SMALL = ImageSpec(height=16, width=64)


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


def _eval(params, source, **kw):
    settings = evaluation.EvalSettings(**{"methods": ("bilinear", "ours"), "steps": (1,), "example_scans": 3, **kw})
    return evaluation.evaluate(source, settings, params=params, progress=False, log=lambda m: None)


@pytest.fixture(scope="module")
def three_with_samples(micro_params, kitti_small):
    """3 scans in one batch, 2 samples each, std filter (shapes shared by two tests: one compile)."""
    return _eval(micro_params, kitti_small, batch_size=3, max_scans=3, samples=2, filter_std=0.05)


def test_results_do_not_depend_on_batch_size_and_follow_the_seed(micro_params, kitti_small, three_with_samples):
    two = _eval(micro_params, kitti_small, batch_size=2, max_scans=3)  # batches of 2 and 1 (padded)
    a = {k: v for k, v in _numbers(two.results["methods"]["ours@1"]).items() if "seconds" not in k}
    b = _numbers(three_with_samples.results["methods"]["ours@1"])
    assert a.keys() <= b.keys()
    for k in a:  # also: adding --samples does not change the single-sample entry (it is sample 0)
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=k)
    # scan i is what sampling.upsample gives for its documented key
    keys = jnp.stack([evaluation.sample_key(0, "ours", ex["index"]) for ex in two.examples])
    sparse = np.stack([ex["gt"][::4] for ex in two.examples])
    ref = np.asarray(sampling.upsample(micro_params, sparse, 1, key=keys))
    np.testing.assert_allclose(np.stack([ex["preds"]["ours@1"] for ex in two.examples]), ref, atol=1e-5)
    other = _eval(micro_params, kitti_small, batch_size=2, max_scans=3, seed=1)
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



def test_project_labels_uses_the_image_pixel_rule():
    points = read_kitti_bin(SEMANTIC / "000720.bin")
    labels = np.arange(len(points), dtype=np.int32) + 1  # label = point id + 1
    img = scan_to_image(points, SMALL)
    lab = evaluation.project_labels(points, labels, SMALL, img)
    idx = point_index_image(points, SMALL)
    np.testing.assert_array_equal(lab, np.where(idx >= 0, idx + 1, 0))
    np.testing.assert_array_equal(lab > 0, img[..., 0] > -1)



def test_settings_reject_bad_values():
    with pytest.raises(ValueError, match="unknown method"):
        evaluation.EvalSettings(methods=("linear",))
    with pytest.raises(ValueError, match="samples >= 2"):
        evaluation.EvalSettings(filter_std=0.1)
    with pytest.raises(ValueError, match="needs a conditional checkpoint"):
        evaluation.evaluate([{"image": np.zeros((16, 64, 2), np.float32)}], evaluation.EvalSettings(methods=("ours",)), spec=SMALL)


def test_validity_aware_fill_baseline_on_real_scans():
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


def test_a_new_method_is_one_registry_entry(kitti_small, monkeypatch):
    """A method that needs a model (here: a scale applied to the ground truth) is one `Method`."""
    oracle = Method(
        group="supervised", table_group="II", label="Oracle",
        entries=lambda s: [("oracle", {"method": "oracle", "group": "supervised", "nfe": 1})],
        predict=lambda batch, s, scale: {"oracle": Prediction(batch.gt * scale, 0.0)},
        model="a scale (models={'oracle': ...})",
    )  # fmt: skip
    monkeypatch.setitem(REGISTRY, "oracle", oracle)
    settings = evaluation.EvalSettings(methods=("nearest", "oracle"), point_metrics=False, max_scans=2, example_scans=0)
    out = evaluation.evaluate(kitti_small, settings, spec=SMALL, models={"oracle": 1.0}, progress=False, log=lambda m: None)
    res = out.results["methods"]
    assert res["oracle"]["masked"]["depth_mae_m"] == 0.0 < res["nearest"]["masked"]["depth_mae_m"]
    assert "| II | Oracle | – | 1 |" in evaluation.results_to_markdown(out.results)
    with pytest.raises(ValueError, match="evaluate: method 'oracle' needs a scale"):
        evaluation.evaluate(kitti_small, settings, spec=SMALL, progress=False)
