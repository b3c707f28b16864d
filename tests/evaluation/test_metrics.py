"""Tests for lidarup_jax.evaluation.metrics: hand-made cases with known answers."""

import math

import jax
import numpy as np
import pytest

from lidarup_jax.evaluation import metrics as M
from lidarup_jax.model.config import ImageSpec

SPEC = ImageSpec(height=8, width=16)
N_PIX = SPEC.height * SPEC.width


def to_norm(depth, refl, spec=SPEC):
    """Data-representation normalisation (SPEC.md): invalid (depth 0) -> -1 in both channels."""
    depth = np.asarray(depth, np.float64)
    valid = depth > 0
    v_d = np.log2(np.where(valid, depth, 1.0) + 1) / np.log2(spec.max_depth + 1) * 2 - 1
    v_r = np.asarray(refl, np.float64) * 2 - 1
    img = np.stack([np.where(valid, v_d, -1.0), np.where(valid, v_r, -1.0)], -1)
    return img.astype(np.float32)


def scene(b=2, seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(3.0, 60.0, (b, SPEC.height, SPEC.width))
    refl = rng.uniform(0.1, 0.9, depth.shape)
    return depth, refl


def upsample_mask(b=2, r=4):
    m = np.ones((b, SPEC.height, SPEC.width), np.float32)
    m[:, ::r] = 0
    return m


# ------------------------------------------------------------------ de-normalisation


def test_denormalize_r2dm_invalid_is_zero_metres_and_zero_reflectance():
    img = np.full((2, 3, 2), -1.0, np.float32)
    img[0, 0] = to_norm(np.array([10.0]), np.array([0.25]))[0]
    img[1, 1, 0] = 2 * math.log2(1.2 + 1) / math.log2(81) - 1  # 1.2 m: below min_depth
    img[1, 1, 1] = 0.0
    depth, refl = M.denormalize_r2dm(img, SPEC)
    depth, refl = np.asarray(depth), np.asarray(refl)
    np.testing.assert_allclose(depth[0, 0], 10.0, rtol=1e-5)
    np.testing.assert_allclose(refl[0, 0], 0.25, atol=1e-6)
    assert depth[0, 1] == 0.0 and refl[0, 1] == 0.0  # the -1 marker: 81^0 - 1 = 0 m
    assert depth[1, 1] == 0.0  # out of range -> 0 m (R2DM get_mask)
    assert refl[1, 1] == pytest.approx(0.5)  # reflectance is not masked


# ------------------------------------------------------------------ image errors


def test_seed_one_pixel_off_by_two_metres():
    depth, refl = scene()
    gt = to_norm(depth, refl)
    d2 = depth.copy()
    d2[0, 5, 3] += 2.0
    pred = to_norm(d2, refl)
    out = M.image_errors(pred, gt, None, SPEC, protocol="seed")
    # scan 0: MAE 2/N, RMSE sqrt(4/N); scan 1: 0; then the mean over the two scans.
    assert float(out["seed/depth_mae_m"]) == pytest.approx(0.5 * 2.0 / N_PIX, rel=1e-3)
    assert float(out["seed/depth_rmse_m"]) == pytest.approx(0.5 * math.sqrt(4.0 / N_PIX), rel=1e-3)
    assert float(out["seed/reflectance_mae"]) == pytest.approx(0.0, abs=1e-6)
    pooled = M.image_errors(pred, gt, None, SPEC, protocol="seed", reduction="pooled")
    assert float(pooled["seed+pooled/depth_mae_m"]) == pytest.approx(2.0 / (2 * N_PIX), rel=1e-3)
    assert float(pooled["seed+pooled/depth_rmse_m"]) == pytest.approx(math.sqrt(4.0 / (2 * N_PIX)), rel=1e-3)


def test_seed_counts_known_rows_and_invalid_pixels_masked_does_not():
    depth, refl = scene(b=1)
    depth[0, 2, 7] = 0.0  # invalid in GT, a generated row
    gt = to_norm(depth, refl)
    d_pred = depth.copy()
    d_pred[0, 2, 7] = 10.0  # prediction puts a point where GT has none
    d_pred[0, 0, 1] += 3.0  # error on a known row (row 0 is kept at 4x)
    pred = to_norm(d_pred, refl)
    mask = upsample_mask(b=1)
    seed = M.image_errors(pred, gt, mask, SPEC, protocol="seed")
    assert float(seed["seed/depth_mae_m"]) == pytest.approx((10.0 + 3.0) / N_PIX, rel=1e-3)
    assert float(seed["seed/num_pixels"]) == N_PIX
    masked = M.image_errors(pred, gt, mask, SPEC, protocol="masked")
    assert float(masked["masked/depth_mae_m"]) == pytest.approx(0.0, abs=1e-4)
    assert float(masked["masked/num_pixels"]) == mask.sum() - 1  # the invalid-GT pixel is left out


def test_masked_counts_a_prediction_left_invalid_as_zero_metres():
    depth, refl = scene(b=1)
    gt = to_norm(depth, refl)
    pred = gt.copy()
    pred[0, 1, 4] = -1.0  # generated pixel predicted invalid
    mask = upsample_mask(b=1)
    out = M.image_errors(pred, gt, mask, SPEC, protocol="masked")
    n = mask.sum()
    assert float(out["masked/depth_mae_m"]) == pytest.approx(depth[0, 1, 4] / n, rel=1e-4)
    assert float(out["masked/reflectance_mae"]) == pytest.approx(refl[0, 1, 4] / n, rel=1e-4)


def one_pixel_error(error_m, pixel=(0, 1, 0), b=2):
    """(pred, gt, empty mask) of b scans where only `pixel`'s depth is off by `error_m` metres."""
    depth, refl = scene(b=b)
    d_pred = depth.copy()
    d_pred[pixel] += error_m
    return to_norm(d_pred, refl), to_norm(depth, refl), np.zeros((b, SPEC.height, SPEC.width), np.float32)


def test_per_scan_and_pooled_averaging_differ_when_counts_differ():
    pred, gt, mask = one_pixel_error(4.0, (0, 1, 0))
    mask[0, 1, 0] = 1  # scan 0: one counted pixel, error 4 m
    mask[1, 1, :3] = 1  # scan 1: three counted pixels, error 0
    per_scan = M.image_errors(pred, gt, mask, SPEC, protocol="masked")
    pooled = M.image_errors(pred, gt, mask, SPEC, protocol="masked", reduction="pooled")
    assert float(per_scan["masked/depth_mae_m"]) == pytest.approx(4.0 / 2, rel=1e-3)
    assert float(pooled["masked+pooled/depth_mae_m"]) == pytest.approx(4.0 / 4, rel=1e-3)
    assert float(pooled["masked+pooled/depth_rmse_m"]) == pytest.approx(math.sqrt(16.0 / 4), rel=1e-3)


def test_scan_without_counted_pixels_is_left_out_and_all_empty_gives_nan():
    pred, gt, mask = one_pixel_error(1.0, (0, 1, 2))
    mask[0, 1, 2] = 1
    out = M.image_errors(pred, gt, mask, SPEC, protocol="masked")
    assert float(out["masked/depth_mae_m"]) == pytest.approx(1.0, rel=1e-3)
    assert int(out["masked/num_scans"]) == 1
    empty = M.image_errors(pred, gt, np.zeros_like(mask), SPEC, protocol="masked")
    assert math.isnan(float(empty["masked/depth_mae_m"]))


def test_accumulator_over_batches_equals_one_call_over_all_scans():
    depth, refl = scene(b=5, seed=3)
    gt = to_norm(depth, refl)
    rng = np.random.default_rng(1)
    pred = np.clip(gt + rng.normal(0, 0.05, gt.shape), -1, 1).astype(np.float32)
    mask = upsample_mask(b=5)
    mask[3, 5:] = 0  # unequal counts per scan
    for protocol in M.PROTOCOLS:
        state = M.image_errors_init(protocol)
        state = M.image_errors_update(state, pred[:2], gt[:2], mask[:2], SPEC)
        state = M.image_errors_update(state, pred[2:], gt[2:], mask[2:], SPEC)
        for reduction in M.REDUCTIONS:
            acc = M.image_errors_result(state, reduction)
            ref = M.image_errors(pred, gt, mask, SPEC, protocol=protocol, reduction=reduction)
            assert acc.keys() == ref.keys()
            for k in ref:
                assert acc[k] == pytest.approx(float(ref[k]), rel=1e-5), k


def test_image_errors_jit_matches_eager():
    depth, refl = scene(b=2)
    gt = to_norm(depth, refl)
    pred = np.clip(gt + 0.01, -1, 1).astype(np.float32)
    mask = upsample_mask()
    f = jax.jit(M.image_errors, static_argnames=("spec", "protocol", "reduction"))
    for protocol in M.PROTOCOLS:
        a = f(pred, gt, mask, SPEC, protocol=protocol)
        b = M.image_errors(pred, gt, mask, SPEC, protocol=protocol)
        for k in b:
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), rtol=1e-6)


def test_image_errors_reject_bad_input():
    gt = to_norm(*scene(b=1))
    with pytest.raises(ValueError, match="needs the mask"):
        M.image_errors(gt, gt, None, SPEC, protocol="masked")
    with pytest.raises(ValueError, match="unknown protocol"):
        M.image_errors(gt, gt, None, SPEC, protocol="paper")
    with pytest.raises(ValueError, match="ImageSpec"):
        M.image_errors(gt, gt, None, ImageSpec())
    with pytest.raises(ValueError, match="mask must have shape"):
        M.image_errors(gt, gt, np.ones((1, 2, 2)), SPEC, protocol="masked")


# ------------------------------------------------------------------ point-set metrics


def grid_cloud():
    g = np.arange(5, dtype=np.float64)
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * 2.0 + 0.013


def test_nearest_distances_match_brute_force():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(200, 3)), rng.normal(size=(150, 4))
    brute = np.sqrt(((a[:, None] - b[None, :, :3]) ** 2).sum(-1)).min(1)
    np.testing.assert_allclose(M.nearest_distances(a, b), brute, rtol=1e-12)


def test_identical_clouds_score_perfectly():
    pts = grid_cloud()
    out = M.point_set_metrics(pts, pts.copy())
    assert out["chamfer_tulip_m2"] == 0.0 and out["chamfer_mean_m"] == 0.0
    for grid in ("tulip", "iln"):
        for k in ("iou", "precision", "recall", "f1"):
            assert out[f"voxel_{grid}_{k}"] == 1.0
    assert out["fscore_0.1m"] == 1.0


def test_cloud_shifted_along_x_has_known_chamfer_and_fscore():
    pts = grid_cloud()  # points 2 m apart, so each NN is the shifted twin
    moved = pts + np.array([0.05, 0.0, 0.0])
    cd = M.chamfer_distances(moved, pts)
    assert cd["chamfer_tulip_m2"] == pytest.approx(2 * 0.05**2, rel=1e-9)
    assert cd["chamfer_mean_m"] == pytest.approx(2 * 0.05, rel=1e-9)
    assert M.fscore(moved, pts, tau=0.1)["fscore_0.1m"] == 1.0
    assert M.fscore(moved, pts, tau=0.01)["fscore_0.01m"] == 0.0


def test_voxel_scores_disjoint_partial_and_grid_anchoring():
    a = np.array([[0.05, 0.05, 0.05]])
    b = np.array([[1.05, 0.05, 0.05]])
    for grid in ("tulip", "iln"):
        out = M.voxel_scores(a, b, grid=grid)
        assert out[f"voxel_{grid}_iou"] == 0.0 and out[f"voxel_{grid}_f1"] == 0.0
    # pred occupies voxels {A, B}, gt {B, C, D} (unit voxels, origin grid)
    pred = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [1.6, 0.7, 0.2]])
    gt = np.array([[1.5, 0.5, 0.5], [2.5, 0.5, 0.5], [3.5, 0.5, 0.5]])
    out = M.voxel_scores(pred, gt, voxel_size=1.0, grid="iln")
    assert out["voxel_iln_iou"] == pytest.approx(1 / 4)
    assert out["voxel_iln_precision"] == pytest.approx(1 / 2)
    assert out["voxel_iln_recall"] == pytest.approx(1 / 3)
    assert out["voxel_iln_f1"] == pytest.approx(0.4)
    # 0.75 and 1.25 fall in different origin voxels but the same min-anchored voxel
    p, g = np.array([[0.75, 0.0, 0.0]]), np.array([[1.25, 0.0, 0.0]])
    assert M.voxel_scores(p, g, voxel_size=1.0, grid="iln")["voxel_iln_iou"] == 0.0
    assert M.voxel_scores(p, g, voxel_size=1.0, grid="tulip")["voxel_tulip_iou"] == 1.0
    with pytest.raises(ValueError, match="unknown voxel grid"):
        M.voxel_scores(p, g, grid="cube")


def test_fscore_partial_and_empty_cloud():
    gt = np.array([[0.0, 0, 0], [5.0, 0, 0]])
    pred = np.array([[0.02, 0, 0], [2.5, 0, 0], [2.6, 0, 0], [9.0, 0, 0]])
    out = M.fscore(pred, gt, tau=0.1)
    assert out["fscore_0.1m_precision"] == pytest.approx(1 / 4)
    assert out["fscore_0.1m_recall"] == pytest.approx(1 / 2)
    assert out["fscore_0.1m"] == pytest.approx(2 * 0.125 / 0.75)
    empty = M.point_set_metrics(np.zeros((0, 3)), gt)
    assert math.isnan(empty["chamfer_tulip_m2"]) and math.isnan(empty["voxel_tulip_precision"])


def test_point_metrics_from_images():
    depth, refl = scene(b=2)
    depth[0, 3, :5] = 0.0
    img = to_norm(depth, refl)
    same = M.point_metrics_from_images(img, img.copy(), SPEC)
    assert same["chamfer_tulip_m2"] == 0.0 and same["voxel_iln_iou"] == 1.0 and same["num_scans"] == 2
    d2 = depth.copy()
    d2[:, 4, 6] += 1.0  # one point pushed 1 m along its ray in each scan
    moved = M.point_metrics_from_images(to_norm(d2, refl), img, SPEC)
    # only that point moved, by 1 m, so each direction's mean NN distance is at most 1 m / n
    assert 0.0 < moved["chamfer_mean_m"] <= 2.0 / (N_PIX - 5) + 1e-9
    assert moved["voxel_iln_iou"] < 1.0
    with pytest.raises(ValueError, match="ImageSpec"):
        M.point_metrics_from_images(img, img, ImageSpec())


# ------------------------------------------------------------------ semantic IoU


def test_semantickitti_learning_map():
    lut = M.semantickitti_lut()
    assert lut.shape == (260,)
    assert set(M.semantickitti_learning_map.values()) == set(range(20))
    assert len(M.SEMANTICKITTI_CLASSES) == 20 and M.SEMANTICKITTI_CLASSES[0] == "unlabeled"
    for moving, static in ((252, 10), (253, 31), (254, 30), (255, 32), (256, 16), (257, 13), (258, 18), (259, 20)):
        assert lut[moving] == lut[static]
    assert lut[60] == lut[40] == M.SEMANTICKITTI_CLASSES.index("road")
    assert lut[5] == 0  # unused raw id
    raw = np.array([(7 << 16) | 252, 40, (3 << 16) | 81], np.uint32)
    np.testing.assert_array_equal(M.map_semantickitti_labels(raw), [1, 9, 19])
    with pytest.raises(ValueError, match="outside 0..259"):
        M.map_semantickitti_labels(np.array([300], np.uint32))


def brute_iou(pred, gt, c):
    ious = []
    for k in range(c):
        tp = np.sum((pred == k) & (gt == k))
        fp = np.sum((pred == k) & (gt != k))
        fn = np.sum((pred != k) & (gt == k))
        ious.append(tp / (tp + fp + fn) if tp + fp + fn else 0.0)
    return np.array(ious)


def test_iou_accumulator_over_two_batches_equals_one_over_the_union():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 5, (4, 6, 7))
    pred = np.where(rng.random(gt.shape) < 0.7, gt, rng.integers(0, 5, gt.shape))
    s = M.iou_init(6)
    s = M.iou_update(s, pred[:1], gt[:1])
    s = M.iou_update(s, pred[1:], gt[1:])
    whole = M.iou_result(M.iou_update(M.iou_init(6), pred, gt))
    split = M.iou_result(s)
    np.testing.assert_array_equal(split["seed/tp"], whole["seed/tp"])
    np.testing.assert_allclose(split["seed/iou_per_class"], brute_iou(pred, gt, 6))
    # class 5 never occurs: IoU 0, counted in the 6-class mean, not in the present-class mean
    iou = brute_iou(pred, gt, 6)
    assert split["seed/miou_pct"] == pytest.approx(100 * iou.mean())
    assert split["seed/miou_present_pct"] == pytest.approx(100 * iou[:5].mean())


def test_iou_hand_case_and_bad_labels():
    gt = np.array([[[1, 1, 2, 2]]])
    pred = np.array([[[1, 2, 2, 2]]])
    out = M.iou_result(M.iou_update(M.iou_init(3), pred, gt))
    # class 1: tp 1, fn 1 -> 1/2; class 2: tp 2, fp 1 -> 2/3; class 0 absent -> 0
    np.testing.assert_allclose(out["seed/iou_per_class"], [0.0, 0.5, 2 / 3])
    with pytest.raises(ValueError, match="must lie in"):
        M.iou_update(M.iou_init(3), pred + 5, gt)


def depth_bin_segmenter(img):
    """Toy segmenter: class from the depth channel (3 bins -> classes 1..3)."""
    v = np.asarray(img)[..., 0]
    return (np.digitize(v, [-0.2, 0.4]) + 1).astype(np.int64)


def test_semantic_iou_with_segmenter_protocols():
    depth, refl = scene(b=2)
    depth[0, 2, :4] = 0.0  # invalid GT pixels in a generated row
    gt = to_norm(depth, refl)
    mask = upsample_mask()
    labels = M.segment_labels(depth_bin_segmenter, gt, SPEC)
    assert np.all(labels[0, 2, :4] == 0) and np.all(labels[depth > 0] > 0)
    seed = M.semantic_iou_update(M.iou_init(4), depth_bin_segmenter, gt, gt, mask, SPEC)
    res = M.iou_result(seed)
    assert seed["confusion"].sum() == gt[..., 0].size  # every pixel counted
    assert res["seed/miou_present_pct"] == pytest.approx(100.0)
    masked = M.semantic_iou_update(M.iou_init(4, protocol="masked"), depth_bin_segmenter, gt, gt, mask, SPEC)
    assert masked["confusion"].sum() == mask.sum() - 4  # generated and valid only
    # scoring against dataset labels: a wrong label on one counted pixel lowers the IoU
    gt_labels = labels.copy()
    gt_labels[1, 1, 1] = 3 if labels[1, 1, 1] != 3 else 1
    st = M.iou_init(4, protocol="masked", label_source="gt_labels")
    st = M.semantic_iou_update(st, depth_bin_segmenter, gt, gt, mask, SPEC, gt_labels=gt_labels)
    assert M.iou_result(st)["masked+gt_labels/miou_present_pct"] < 100.0
    with pytest.raises(ValueError, match="pass gt_labels"):
        M.semantic_iou_update(M.iou_init(4, label_source="gt_labels"), depth_bin_segmenter, gt, gt, mask, SPEC)
