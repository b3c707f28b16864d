"""Image errors of range-image upsampling (depth MAE / RMSE in metres, reflectance MAE / RMSE).

Pure `jax.numpy`, batched, jittable (`protocol`, `reduction` and `spec` are static). Two protocols:

* ``"seed"`` — what the authors' evaluation code does (``evaluate_inpaint.py`` of the paper's
  public fork of R2DM). Both images are de-normalised with R2DM's ``revert_depth``
  (`denormalize_r2dm`): depth = (d_max + 1)^((v + 1) / 2) − 1, then *zeroed* wherever it is not
  strictly inside (min_depth, max_depth); reflectance = (v + 1) / 2 with no masking. An invalid
  pixel (normalised −1 in both channels) therefore becomes depth 81^0 − 1 = 0 m and
  reflectance 0, and a prediction below min_depth (or at/above max_depth) also becomes 0 m.
  The error is then averaged over **every pixel of the image** — known rows (error 0 there,
  since the known rows are copied) and invalid pixels (0 vs 0, or 0 vs a depth where one side
  is invalid) included — per scan, then over scans.
* ``"masked"`` — the paper's text ("each metric is only calculated for the generated area
  decided by the mask"): only pixels with mask == 1 (generated) *and* a valid ground truth
  (de-normalised GT depth > 0) count. The prediction is de-normalised exactly as in ``seed``
  (so a prediction the model leaves invalid counts as 0 m against a valid GT depth); only the
  set of pixels differs between the two protocols.

Averaging (``reduction``): ``"per_scan"`` (default, as the authors' code) takes each scan's
mean over its counted pixels (RMSE: root of the scan's mean squared error), then the mean
over scans; a scan with no counted pixel is left out of the mean. ``"pooled"`` sums errors over
all counted pixels of all scans and divides once (RMSE = root of the pooled mean square).
Under ``seed`` every scan has H·W pixels, so per-scan and pooled MAE agree; RMSE does not.

Output keys name the protocol, e.g. ``"seed/depth_mae_m"``, ``"masked+pooled/depth_rmse_m"``.
"""

from __future__ import annotations

from typing import Mapping

import jax.numpy as jnp
import numpy as np

from lidarup_jax.model.config import ImageSpec

__all__ = [
    "PROTOCOLS",
    "REDUCTIONS",
    "denormalize_r2dm",
    "per_scan_image_errors",
    "image_errors",
    "image_errors_init",
    "image_errors_update",
    "image_errors_result",
]

PROTOCOLS = ("seed", "masked")
REDUCTIONS = ("per_scan", "pooled")


def check_protocol(protocol: str, reduction: str = "per_scan", *, where: str) -> None:
    """ValueError (prefixed with ``where``) unless `protocol` / `reduction` are known."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"{where}: unknown protocol {protocol!r}; known: {PROTOCOLS}")
    if reduction not in REDUCTIONS:
        raise ValueError(f"{where}: unknown reduction {reduction!r}; known: {REDUCTIONS}")


def _label(protocol: str, reduction: str) -> str:
    return protocol if reduction == "per_scan" else f"{protocol}+pooled"


def check_images(pred, gt, mask, spec: ImageSpec, protocol: str, *, where: str) -> None:
    """ValueError unless pred / gt are matching (B, H, W, 2) images of `spec` (and, for
    ``masked``, `mask` is a (B, H, W) array)."""
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"{where}: pred must have shape (B,H,W,2), got {pred.shape}")
    if gt.shape != pred.shape:
        raise ValueError(f"{where}: gt shape {gt.shape} differs from pred shape {pred.shape}")
    if pred.shape[1:3] != (spec.height, spec.width):
        raise ValueError(
            f"{where}: images are {pred.shape[1]}x{pred.shape[2]} but the ImageSpec is {spec.height}x{spec.width}"
        )
    if protocol == "masked" and mask is None:
        raise ValueError(f"{where}: protocol 'masked' needs the mask (B,H,W), 1 = generated pixel")
    if mask is not None and tuple(mask.shape) != tuple(pred.shape[:3]):
        raise ValueError(f"{where}: mask must have shape {tuple(pred.shape[:3])}, got {tuple(mask.shape)}")




def denormalize_r2dm(img, spec: ImageSpec = ImageSpec()):
    """Normalised image -> (depth metres, reflectance), exactly as R2DM's ``revert_depth``.

    depth = (max_depth + 1)^((v_d + 1) / 2) − 1, set to 0 unless min_depth < depth < max_depth
    (strict, as R2DM's ``get_mask``); reflectance = (v_r + 1) / 2, not masked. The invalid
    marker −1 thus gives depth 0 m and reflectance 0. Because the bounds are strict, a pixel at
    exactly min_depth or max_depth (e.g. a prediction clamped to +1) may also become 0 m
    depending on float rounding — faithful to the seed code.

    Args:
      img: (..., H, W, 2) normalised image in [−1, 1] (numpy or jax).
      spec: the ImageSpec (min_depth, max_depth).
    Returns:
      depth (..., H, W) float32 metres (0 = invalid), reflectance (..., H, W) float32.
    """
    img = jnp.asarray(img, jnp.float32)
    v = (img[..., 0] + 1.0) * 0.5
    depth = jnp.power(jnp.float32(spec.max_depth + 1.0), v) - 1.0
    inside = (depth > spec.min_depth) & (depth < spec.max_depth)
    depth = jnp.where(inside, depth, 0.0)
    reflectance = (img[..., 1] + 1.0) * 0.5
    return depth, reflectance


def per_scan_image_errors(pred, gt, mask=None, spec: ImageSpec = ImageSpec(), *, protocol: str = "seed"):
    """Per-scan error sums under a protocol (jittable; `spec`, `protocol` static).

    Args:
      pred, gt: (B, H, W, 2) normalised images in [−1, 1] (depth, reflectance channels).
      mask: (B, H, W), 1 on generated pixels, 0 on known ones; required for ``"masked"``,
        ignored by ``"seed"``.
      spec: ImageSpec of the images.
      protocol: ``"seed"`` or ``"masked"`` (see the module docstring).
    Returns:
      dict of (B,) float32 arrays: ``count`` (pixels counted), ``depth_abs`` / ``depth_sq``
      (sums of |error| and error² in m and m²), ``reflectance_abs`` / ``reflectance_sq``.
    """
    check_protocol(protocol, where="per_scan_image_errors")
    pred = jnp.asarray(pred, jnp.float32)
    gt = jnp.asarray(gt, jnp.float32)
    check_images(pred, gt, mask, spec, protocol, where="per_scan_image_errors")
    d_pred, r_pred = denormalize_r2dm(pred, spec)
    d_gt, r_gt = denormalize_r2dm(gt, spec)
    if protocol == "seed":
        weight = jnp.ones(d_gt.shape, jnp.float32)
    else:
        generated = jnp.asarray(mask).astype(jnp.float32) > 0.5
        weight = (generated & (d_gt > 0.0)).astype(jnp.float32)
    dd = d_pred - d_gt
    dr = r_pred - r_gt
    axes = (1, 2)
    return {
        "count": weight.sum(axes),
        "depth_abs": (weight * jnp.abs(dd)).sum(axes),
        "depth_sq": (weight * dd * dd).sum(axes),
        "reflectance_abs": (weight * jnp.abs(dr)).sum(axes),
        "reflectance_sq": (weight * dr * dr).sum(axes),
    }


def _reduce(sums: Mapping, reduction: str, xp):
    count = sums["count"]
    if reduction == "pooled":
        n = count.sum()
        safe = xp.where(n > 0, n, 1.0)
        nan = xp.where(n > 0, 0.0, xp.nan)
        return {
            "depth_mae_m": sums["depth_abs"].sum() / safe + nan,
            "depth_rmse_m": xp.sqrt(sums["depth_sq"].sum() / safe) + nan,
            "reflectance_mae": sums["reflectance_abs"].sum() / safe + nan,
            "reflectance_rmse": xp.sqrt(sums["reflectance_sq"].sum() / safe) + nan,
            "num_scans": (count > 0).sum(),
            "num_pixels": n,
        }
    has = count > 0
    safe = xp.where(has, count, 1.0)
    n_scans = has.sum()
    denom = xp.where(n_scans > 0, n_scans, 1)
    nan = xp.where(n_scans > 0, 0.0, xp.nan)

    def mean_over_scans(per_scan):
        return xp.where(has, per_scan, 0.0).sum() / denom + nan

    return {
        "depth_mae_m": mean_over_scans(sums["depth_abs"] / safe),
        "depth_rmse_m": mean_over_scans(xp.sqrt(sums["depth_sq"] / safe)),
        "reflectance_mae": mean_over_scans(sums["reflectance_abs"] / safe),
        "reflectance_rmse": mean_over_scans(xp.sqrt(sums["reflectance_sq"] / safe)),
        "num_scans": n_scans,
        "num_pixels": count.sum(),
    }


def image_errors(
    pred,
    gt,
    mask=None,
    spec: ImageSpec = ImageSpec(),
    *,
    protocol: str = "seed",
    reduction: str = "per_scan",
) -> dict:
    """Depth MAE / RMSE (metres) and reflectance MAE / RMSE of one batch, under a protocol.

    Args:
      pred, gt: (B, H, W, 2) normalised images in [−1, 1].
      mask: (B, H, W), 1 = generated pixel; required for ``protocol="masked"``.
      spec: ImageSpec.
      protocol: ``"seed"`` (authors' code: all pixels) or ``"masked"`` (paper's text: generated
        pixels with valid ground truth).
      reduction: ``"per_scan"`` (mean per scan, then over scans) or ``"pooled"``.
    Returns:
      dict with keys ``"<label>/depth_mae_m"``, ``"<label>/depth_rmse_m"``,
      ``"<label>/reflectance_mae"``, ``"<label>/reflectance_rmse"``, ``"<label>/num_scans"``,
      ``"<label>/num_pixels"`` where label is the protocol, with ``+pooled`` appended for the
      pooled reduction. Values are jax scalars (NaN when nothing was counted).
      For a whole data set use the accumulator (`image_errors_init` / `_update` / `_result`).
    """
    check_protocol(protocol, reduction, where="image_errors")
    sums = per_scan_image_errors(pred, gt, mask, spec, protocol=protocol)
    label = _label(protocol, reduction)
    return {f"{label}/{k}": v for k, v in _reduce(sums, reduction, jnp).items()}


def image_errors_init(protocol: str = "seed") -> dict:
    """Empty accumulator for `image_errors_update` (host-side numpy float64 state)."""
    check_protocol(protocol, where="image_errors_init")
    state = {"protocol": protocol}
    for k in ("count", "depth_abs", "depth_sq", "reflectance_abs", "reflectance_sq"):
        state[k] = np.zeros((0,), np.float64)
    return state


def image_errors_update(state: dict, pred, gt, mask=None, spec: ImageSpec = ImageSpec()) -> dict:
    """Return a new accumulator with one batch's per-scan sums appended (pure: `state` unchanged).

    The per-scan sums (a few floats per scan) are kept so that both reductions can be chosen at
    `image_errors_result` time.
    """
    sums = per_scan_image_errors(pred, gt, mask, spec, protocol=state["protocol"])
    new = {"protocol": state["protocol"]}
    for k, v in sums.items():
        new[k] = np.concatenate([state[k], np.asarray(v, np.float64)])
    return new


def image_errors_result(state: dict, reduction: str = "per_scan") -> dict:
    """Metrics over everything accumulated; same keys as `image_errors` (python floats)."""
    check_protocol(state["protocol"], reduction, where="image_errors_result")
    label = _label(state["protocol"], reduction)
    with np.errstate(invalid="ignore"):
        out = _reduce({k: v for k, v in state.items() if k != "protocol"}, reduction, np)
    return {f"{label}/{k}": float(v) for k, v in out.items()}
