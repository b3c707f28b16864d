"""What a user gets from ``lidarup upsample`` on sensors other than the HDL-64E (issue 14, item 5).

    python -m experiments.other_sensors --shared ../shared/data/lidar --out docs/other_sensors

reads the real scans of other sensors from ``--shared`` (the folder the user names; nothing is
copied into the project), upsamples each one exactly as ``lidarup upsample --sensor S`` does (sparse
mode: `lidarup_jax.cloud.plan_geometry` / `prepare_model` / `scan_keys` / `upsample_clouds`, the
calls of `lidarup_jax.apps.upsample`, file i of a run keyed ``scan_keys(key(seed), [i])``), with
both packaged models (``--model diffusion``, 8 steps, and ``--model regression``), and writes
``OUT.md`` (default ``docs/other_sensors.md``: tables, one paragraph per sensor, figure links) and
one PNG per sensor into ``OUT/``. Every number in the markdown comes from this command.

There is no ground truth for a real 32-beam scan, so the upsampled rows are judged against the
real rows around them (`row_statistics`, `step_statistics`): fraction of pixels with a return,
median / 90th-percentile depth and mean reflectance per row, and the depth step from a generated
row to the real rows above and below it compared with the step between the two real rows.
``fill`` (validity-aware linear interpolation of the same known rows) is reported beside the
models as the reference a user could get without a network. Where ground truth exists (an
Ouster OS-1-128 frame thinned to every 4th beam and upsampled x2 back, `run_thinned_case`) the
depth MAE of the generated rows is given against ``fill`` and bilinear interpolation.

Scans the command cannot use are listed with the reason (format without a reader, several
sensors merged in the vehicle frame, more beams than the model has rows); for NCLT's packed
``.bin`` and for a 128-beam file, what ``lidarup upsample`` does with it is measured, not assumed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.apps import common
from lidarup_jax.cloud import (
    GeometryError,
    UpsampledCloud,
    plan_geometry,
    prepare_model,
    scan_keys,
    upsample_clouds,
)
from lidarup_jax.data.formats import read_fields, read_points
from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.evaluation import viz
from lidarup_jax.evaluation.baselines import interpolate_rows
from lidarup_jax.evaluation.metrics import image_errors
from lidarup_jax.geometry.projection import denormalize, normalize, row_is_kept, scan_to_image
from lidarup_jax.geometry.sensors import get_sensor, sensor_from_ouster_metadata, sparse_sensor
from lidarup_jax.io.fileio import atomic_write

__all__ = [
    "Case",
    "CASES",
    "MODELS",
    "row_statistics",
    "step_statistics",
    "summarize_rows",
    "upsample_like_cli",
    "run_sparse_case",
    "run_thinned_case",
    "empty_rows",
    "main",
]

MODELS = ("diffusion", "regression")
STEPS = 8
SEED = 0
BATCH = 4  # lidarup upsample's default --batch-size
BRACKET_TOL = 0.05  # a generated depth more than 5 % outside its two real neighbours is "outside"


@dataclasses.dataclass(frozen=True)
class Case:
    """One sensor: the files of one ``lidarup upsample --sensor SENSOR FILES`` run.

    Attributes:
      name: file stem of the figure (``OUT/<name>.png``).
      title: sensor and dataset, for the markdown.
      sensor: preset name given as ``--sensor``.
      patterns: glob patterns relative to ``--shared``; the run's files in this order (sorted
        within a pattern, as the command sorts a folder).
      thin: 0 for a real sparse sensor; k > 0 for a dense frame thinned to every k-th beam
        (`run_thinned_case`, ground truth exists).
    """

    name: str
    title: str
    sensor: str
    patterns: tuple[str, ...]
    thin: int = 0


CASES = (
    Case("hdl32e_nuscenes", "Velodyne HDL-32E, nuScenes LIDAR_TOP (.pcd.bin)", "hdl32e",
         ("nuscenes_hdl32e/*.pcd.bin", "other_sensors/nuscenes_hdl32e/*.pcd.bin")),
    Case("hdl32e_koide", "Velodyne HDL-32E, ndt_omp sample scans (.pcd)", "hdl32e", ("other_sensors/hdl32e_koide/*.pcd",)),
    Case("vlp32c_cadc", "Velodyne VLP-32C, CADC (.bin)", "vlp32c", ("other_sensors/cadc_vlp32c/*.bin",)),
    Case("os1_128_thinned", "Ouster OS-1-128 frame thinned to every 4th beam (32 beams) and upsampled x2 back",
         "os1-128", ("ouster/*_frame0.npz",), thin=4),
    Case("os1_128_thinned_x4", "Ouster OS-1-128 frame thinned to every 8th beam (16 beams) and upsampled x4 back "
         "(the ratio the models were trained for)", "os1-128", ("ouster/*_frame0.npz",), thin=8),
)  # fmt: skip


def load_model(name: str):
    """(params, path) of the packaged model ``name`` (what ``--model NAME`` loads)."""
    return common.load_model(None, name)


# --------------------------------------------------------------------------------------------
# Per-row statistics of a dense image
# --------------------------------------------------------------------------------------------


def _row_sets(height: int, ratio: int):
    """Boolean (H,) masks: real rows (0, r, 2r, ...), interior generated rows (a real row above and
    below) and extrapolated rows (after the last real row)."""
    real = np.asarray(row_is_kept(height, ratio))
    last_real = (height - 1) // ratio * ratio
    rows = np.arange(height)
    return real, ~real & (rows < last_real), ~real & (rows > last_real)


def row_statistics(depth_m, reflectance, valid) -> dict:
    """Per-row statistics of an (H, W) range image.

    Args:
      depth_m: (H, W) depth [m]; reflectance: (H, W) in [0, 1]; valid: (H, W) bool (a return).
    Returns:
      dict of (H,) float64 arrays: ``return_fraction`` (valid pixels / W), ``median_depth_m``,
      ``p90_depth_m`` and ``mean_reflectance`` over the row's valid pixels (NaN for a row
      without a return).
    """
    depth = np.asarray(depth_m, np.float64)
    refl = np.asarray(reflectance, np.float64)
    valid = np.asarray(valid, bool)
    if depth.ndim != 2 or depth.shape != refl.shape or depth.shape != valid.shape:
        raise ValueError(f"row_statistics: need (H, W) depth, reflectance and valid, got {depth.shape}, {refl.shape}, {valid.shape}")
    h = depth.shape[0]
    out = {k: np.full(h, np.nan) for k in ("median_depth_m", "p90_depth_m", "mean_reflectance")}
    out["return_fraction"] = valid.mean(axis=1)
    for i in range(h):
        d = depth[i, valid[i]]
        if d.size:
            out["median_depth_m"][i] = np.median(d)
            out["p90_depth_m"][i] = np.percentile(d, 90.0)
            out["mean_reflectance"][i] = refl[i, valid[i]].mean()
    return out


def step_statistics(depth_m, valid, ratio: int, tol: float = BRACKET_TOL) -> dict:
    """Depth steps between generated rows and the real rows around them (a plausibility check).

    Real rows are 0, r, 2r, ...; an interior generated row g lies between the real rows
    a = r floor(g / r) and b = a + r. Over the columns where the rows involved have a return:

    * ``gen_step_m``: median |d_g - d_a| and |d_g - d_b| (both neighbours pooled);
    * ``real_step_m``: median |d_b - d_a| over the pairs of adjacent real rows;
    * ``step_ratio``: gen_step_m / real_step_m (a generated row on a smooth surface halfway
      between its real rows gives about 1/2 at r = 2; a row as noisy as a new beam gives ~1);
    * ``outside_fraction``: fraction of generated pixels (g, a, b all returning) whose depth
      lies outside [min(d_a, d_b) (1 - tol), max(d_a, d_b) (1 + tol)]: off the surface the two
      real beams span (linear interpolation gives 0);
    * ``pixels``: the number of generated pixels with both neighbours returning.

    Args:
      depth_m: (H, W) depth [m]; valid: (H, W) bool; ratio: r >= 2; tol: relative bracket slack.
    """
    depth = np.asarray(depth_m, np.float64)
    valid = np.asarray(valid, bool)
    r = int(ratio)
    if depth.ndim != 2 or depth.shape != valid.shape:
        raise ValueError(f"step_statistics: need (H, W) depth and valid, got {depth.shape}, {valid.shape}")
    if r < 2:
        raise ValueError(f"step_statistics: ratio must be >= 2 (there are no generated rows at {ratio})")
    _, interior, _ = _row_sets(depth.shape[0], r)
    gen_steps, inside, real_steps = [], [], []
    for a in range(0, depth.shape[0] - r, r):
        b = a + r
        both = valid[a] & valid[b]
        real_steps.append(np.abs(depth[b] - depth[a])[both])
        lo = np.minimum(depth[a], depth[b]) * (1.0 - tol)
        hi = np.maximum(depth[a], depth[b]) * (1.0 + tol)
        for g in range(a + 1, b):
            if not interior[g]:
                continue
            for n in (a, b):
                m = valid[g] & valid[n]
                gen_steps.append(np.abs(depth[g] - depth[n])[m])
            m = valid[g] & both
            inside.append(((depth[g] >= lo) & (depth[g] <= hi))[m])
    gen = np.concatenate(gen_steps) if gen_steps else np.zeros(0)
    real = np.concatenate(real_steps) if real_steps else np.zeros(0)
    ins = np.concatenate(inside) if inside else np.zeros(0, bool)
    gen_med = float(np.median(gen)) if gen.size else math.nan
    real_med = float(np.median(real)) if real.size else math.nan
    return {
        "gen_step_m": gen_med,
        "real_step_m": real_med,
        "step_ratio": gen_med / real_med if real_med > 0 else math.nan,
        "outside_fraction": float(1.0 - ins.mean()) if ins.size else math.nan,
        "pixels": int(ins.size),
    }


def _pooled(depth, refl, valid, rows) -> dict:
    """Return fraction, median / p90 depth and mean reflectance pooled over the rows ``rows``."""
    v = valid[rows]
    d, f = depth[rows][v], refl[rows][v]
    return {
        "return_fraction": float(v.mean()) if v.size else math.nan,
        "median_depth_m": float(np.median(d)) if d.size else math.nan,
        "p90_depth_m": float(np.percentile(d, 90.0)) if d.size else math.nan,
        "mean_reflectance": float(f.mean()) if f.size else math.nan,
    }


def summarize_rows(depth_m, reflectance, valid, ratio: int) -> dict:
    """Scan-level summary: pooled statistics of the real rows, the interior generated rows and the
    extrapolated rows (`_pooled`), and the `step_statistics` of the generated rows."""
    depth = np.asarray(depth_m, np.float64)
    refl = np.asarray(reflectance, np.float64)
    valid = np.asarray(valid, bool)
    real, interior, extra = _row_sets(depth.shape[0], ratio)
    return {
        "real": _pooled(depth, refl, valid, real),
        "generated": _pooled(depth, refl, valid, interior),
        "extrapolated": _pooled(depth, refl, valid, extra),
        "steps": step_statistics(depth, valid, ratio),
    }


# --------------------------------------------------------------------------------------------
# Upsampling, as the command does it
# --------------------------------------------------------------------------------------------


def upsample_like_cli(params, clouds: Sequence[np.ndarray], geom, *, steps: int = STEPS, seed: int = SEED,
                      batch: int = BATCH):
    """``lidarup upsample``'s loop over ``clouds`` (files in plan order) for prepared ``params``.

    Chunks of ``min(batch, len(clouds))`` scans, each padded to that size, file i keyed
    ``scan_keys(key(seed), [i])`` (`lidarup_jax.apps.upsample`). Returns (clouds, seconds, error):
    the UpsampledClouds, the sampling seconds (compilation included), and the one-line error
    the command prints when it skips the files (then the clouds are None).
    """
    batch = min(batch, len(clouds))
    base = jax.random.key(seed)
    out, error = [], None
    t0 = time.perf_counter()
    for b0 in range(0, len(clouds), batch):
        chunk = list(clouds[b0 : b0 + batch])
        keys = scan_keys(base, list(range(b0, b0 + len(chunk))))
        try:
            out += upsample_clouds(params, chunk, geom, steps=steps, samples=1, keys=keys, pad_to=batch)
        except ValueError as exc:
            return None, time.perf_counter() - t0, common.one_line(exc)
    return out, time.perf_counter() - t0, error


_column_fill = jax.jit(column_fill, static_argnames=("spec",))  # one compilation instead of op-by-op dispatch


def _fill_image(sparse: np.ndarray, ratio: int, spec) -> np.ndarray:
    """(H, W, 2) ``fill`` (validity-aware linear interpolation) of (H/r, W, 2) sparse rows."""
    h = sparse.shape[0] * ratio
    dense = np.full((1, h, sparse.shape[1], 2), -1.0, np.float32)
    dense[0, ::ratio] = sparse
    mask = np.broadcast_to(~np.asarray(row_is_kept(h, ratio))[None, :, None], dense.shape[:3]).astype(np.float32)
    return np.asarray(_column_fill(jnp.asarray(dense), jnp.asarray(mask), spec=spec))[0]


def _image_parts(img, spec):
    depth, refl, valid = (np.asarray(a) for a in denormalize(np.asarray(img), spec))
    return np.where(valid, depth, 0.0), np.where(valid, refl, 0.0), valid


def _method_images(cloud: UpsampledCloud, geom) -> dict:
    """{"fill": (depth, refl, valid)} of the cloud's own known rows (the reference)."""
    return {"fill": _image_parts(_fill_image(cloud.prepared.sparse, geom.ratio, geom.dense.image_spec), geom.dense.image_spec)}


def _scan_result(path: str, points: np.ndarray, clouds: dict, geom) -> dict:
    """Statistics of one scan: per method (fill, diffusion, regression) the row summary and the
    per-row statistics; the number of input points and of those outside the model's depth range."""
    spec = geom.dense.image_spec
    r = np.linalg.norm(points[:, :3], axis=1)
    images = _method_images(next(iter(clouds.values())), geom)
    for name, c in clouds.items():
        images[name] = (np.where(c.valid, c.depth_m, 0.0), np.where(c.valid, c.reflectance, 0.0), c.valid)
    return {
        "path": path,
        "points": int(points.shape[0]),
        "beyond_max": int(np.count_nonzero(r > spec.max_depth)),
        "generated_points": {name: c.num_generated for name, c in clouds.items()},
        "summary": {name: summarize_rows(*im, geom.ratio) for name, im in images.items()},
        "rows": {name: row_statistics(*im) for name, im in images.items()},
    }


def _case_files(shared: Path, case: Case) -> list[Path]:
    files = []
    for pattern in case.patterns:
        files += sorted(shared.glob(pattern))
    return files


def run_sparse_case(case: Case, shared: Path, models: dict, *, steps: int = STEPS, seed: int = SEED) -> dict:
    """Upsample one real sparse sensor's files with every model (`upsample_like_cli`).

    Returns {"case", "files" (relative paths), "geometry" (text), "scans" (`_scan_result` each),
    "clouds" (the first scan's {model: UpsampledCloud}), "points" (first scan's input),
    "timing" {model: seconds}, "errors" {model: message}} or {"case", "missing": text}.
    """
    files = _case_files(shared, case)
    if not files:
        return {"case": case, "missing": f"no file matches {', '.join(case.patterns)} under {shared}"}
    clouds_in = [read_points(f) for f in files]
    sensor = common.get_sensor(case.sensor)
    per_model, timing, errors, geom = {}, {}, {}, None
    for name, params in models.items():
        geom = plan_geometry(params.config, sensor, "auto", None, checkpoint_name=f"the packaged {name} model")
        prepared, _ = prepare_model(params, geom)
        clouds, secs, err = upsample_like_cli(prepared, clouds_in, geom, steps=steps, seed=seed)
        timing[name] = secs
        if err:
            errors[name] = err
        if clouds is not None:
            per_model[name] = clouds
    scans = [_scan_result(str(f.relative_to(shared)), pts, {m: c[i] for m, c in per_model.items()}, geom)
             for i, (f, pts) in enumerate(zip(files, clouds_in))]
    return {
        "case": case, "files": [str(f.relative_to(shared)) for f in files], "geom": geom,
        "geometry": _geometry_text(geom), "scans": scans, "clouds": {m: c[0] for m, c in per_model.items()},
        "points": clouds_in[0], "timing": timing, "errors": errors, "steps": steps,
    }  # fmt: skip


def _geometry_text(geom) -> str:
    el = np.asarray(geom.dense.image_spec.beam_elevations_deg)
    beams = el[:: geom.ratio]
    return (f"{geom.input.image_spec.height} beams ({beams[0]:+.2f}° .. {beams[-1]:+.2f}°) -> {geom.height} rows x "
            f"{geom.dense.image_spec.width} columns, ratio {geom.ratio}; generated rows at {el[1]:+.2f}° .. {el[-1]:+.2f}°, "
            f"the last one extrapolated {abs(el[-1] - beams[-1]):.2f}° below the lowest beam; depth "
            f"{geom.dense.image_spec.min_depth:g}-{geom.dense.image_spec.max_depth:g} m (the model's)")


def cli_check(path: Path, sensor: str, clouds: dict, *, steps: int = STEPS) -> dict:
    """Run the real command (``lidarup upsample PATH --sensor S --model M --format npz``) in-process
    on one file and compare its output with ``clouds`` {model: UpsampledCloud of that file}.

    Returns {model: one line}: exit status and stderr's last line, and for a written file the point
    counts and the largest coordinate difference [m].
    """
    from lidarup_jax.apps import cli

    out = {}
    for model, cloud in clouds.items():
        with tempfile.TemporaryDirectory() as tmp:
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = cli.main(["upsample", str(path), "--sensor", sensor, "--model", model, "-o", tmp, "--format", "npz",
                               "--seed", str(SEED), "--steps", str(steps), "-q"])
            lines = [ln for ln in err.getvalue().splitlines() if ln.startswith(common.PROG)]
            files = sorted(Path(tmp).glob("*.npz"))
            if files:
                pts = read_points(files[0])
                same = pts.shape == cloud.points.shape
                diff = float(np.max(np.abs(pts[:, :3] - cloud.points[:, :3]))) if same else math.nan
                out[model] = (f"exit {rc}, {pts.shape[0]:,} points written (this study: {cloud.points.shape[0]:,}), "
                              f"largest coordinate difference {_f(diff, '{:.2g}')} m")
            else:
                out[model] = f"exit {rc}, nothing written: {lines[-1] if lines else 'no message'}"
    return out


# --------------------------------------------------------------------------------------------
# A dense frame thinned: ground truth exists
# --------------------------------------------------------------------------------------------


def _organised_points(npz_path: Path):
    """(points (N, 4), native row (N,)) of an organised Ouster frame (.npz with xyz, range_mm,
    reflectivity): the pixels with a return, reflectance = reflectivity / 255 (as `read_points`)."""
    with np.load(npz_path) as z:
        xyz = np.asarray(z["xyz"], np.float32)
        ok = np.asarray(z["range_mm"]) > 0
        refl = np.asarray(z["reflectivity"], np.float32) / 255.0
    rows = np.broadcast_to(np.arange(xyz.shape[0])[:, None], ok.shape)[ok]
    return np.concatenate([xyz[ok], refl[ok][:, None]], axis=1), rows


def _masked_mae(pred_img, truth_img, ratio: int, spec) -> dict:
    """Errors of the generated rows against the truth: ``masked`` = depth MAE [m] where the truth
    returns (the evaluation's protocol 'masked': a missing prediction counts as 0 m);
    ``both`` = depth MAE [m] where both return; ``missed`` = fraction of the truth's returns
    without a prediction; ``invented`` = fraction of the predicted returns where the truth has none."""
    mask = np.broadcast_to(~np.asarray(row_is_kept(spec.height, ratio))[:, None], truth_img.shape[:2])
    m = image_errors(np.asarray(pred_img)[None], np.asarray(truth_img)[None], mask[None], spec, protocol="masked")
    pd, _, pv = _image_parts(pred_img, spec)
    td, _, tv = _image_parts(truth_img, spec)
    both = mask & pv & tv
    return {
        "masked": float(m["masked/depth_mae_m"]),
        "both": float(np.abs(pd - td)[both].mean()) if both.any() else math.nan,
        "missed": float(np.count_nonzero(mask & tv & ~pv) / max(np.count_nonzero(mask & tv), 1)),
        "invented": float(np.count_nonzero(mask & pv & ~tv) / max(np.count_nonzero(mask & pv), 1)),
    }


def run_thinned_case(case: Case, shared: Path, models: dict, *, steps: int = STEPS, seed: int = SEED) -> dict:
    """A dense frame (``case.sensor``'s beams, e.g. OS-1-128) thinned to every ``case.thin``-th beam,
    then upsampled as that sparse sensor (`sparse_sensor`) by the library path a user of such a
    sensor takes (`upsample_clouds`). The truth of generated row 2k+1 (r = 2) is the native beam
    halfway between the kept ones (beam thin*k + thin/2), projected with its own row.

    Returns the keys of `run_sparse_case` plus "mae" {method: masked depth MAE [m]} and
    "truth_rows" (per-row statistics of the truth).
    """
    files = _case_files(shared, case)
    if not files:
        return {"case": case, "missing": f"no file matches {', '.join(case.patterns)} under {shared}"}
    pts, native = _organised_points(files[0])
    k = int(case.thin)
    base = get_sensor(case.sensor)
    sparse = sparse_sensor(base, k)
    kept = native % k == 0
    per_model, timing, errors, geom = {}, {}, {}, None
    for name, params in models.items():
        geom = plan_geometry(params.config, sparse, "sparse", None, checkpoint_name=f"the packaged {name} model")
        prepared, _ = prepare_model(params, geom)
        clouds, secs, err = upsample_like_cli(prepared, [pts[kept]], geom, steps=steps, seed=seed)
        timing[name] = secs
        if err:
            errors[name] = err
        if clouds is not None:
            per_model[name] = clouds
    r = geom.ratio
    step = k // r  # native beams per dense row
    on_grid = native % step == 0
    truth = scan_to_image(pts[on_grid], geom.dense, rows=native[on_grid] // step)
    spec = geom.dense.image_spec
    result = _scan_result(str(files[0].relative_to(shared)), pts[kept], {m: c[0] for m, c in per_model.items()}, geom)
    sparse_img = next(iter(per_model.values()))[0].prepared.sparse
    mae = {"fill": _masked_mae(_fill_image(sparse_img, r, spec), truth, r, spec),
           "bilinear": _masked_mae(np.asarray(interpolate_rows(sparse_img[None], r, "bilinear"))[0], truth, r, spec)}
    for name, c in per_model.items():
        pred = normalize(np.where(c[0].valid, c[0].depth_m, 0.0), np.where(c[0].valid, c[0].reflectance, 0.0), spec)
        mae[name] = _masked_mae(np.asarray(pred), truth, r, spec)
    t_depth, t_refl, t_valid = _image_parts(truth, spec)
    result["summary"]["truth"] = summarize_rows(t_depth, t_refl, t_valid, r)
    result["rows"]["truth"] = row_statistics(t_depth, t_refl, t_valid)
    return {
        "case": case, "files": [str(files[0].relative_to(shared))], "geom": geom, "geometry": _geometry_text(geom),
        "scans": [result], "clouds": {m: c[0] for m, c in per_model.items()}, "points": pts[kept], "timing": timing,
        "errors": errors, "mae": mae, "truth_points": pts[~kept & on_grid],
        "native_points": int(pts.shape[0]), "kept_points": int(np.count_nonzero(kept)),
        "truth_image": (t_depth, t_refl, t_valid), "steps": steps,
    }  # fmt: skip


# --------------------------------------------------------------------------------------------
# What happens to the scans the study cannot use
# --------------------------------------------------------------------------------------------


def _probe_read(path: Path) -> str:
    """What `read_points` (the command's reader) makes of ``path``, in one line."""
    try:
        pts = read_points(path)
    except (ValueError, OSError) as exc:
        return f"refused: {common.one_line(exc)}"
    with np.errstate(over="ignore", invalid="ignore"):
        r = np.linalg.norm(pts[:, :3].astype(np.float64), axis=1)
    sane = np.isfinite(r) & (r > 0.5) & (r < 250.0)
    return (f"read without complaint as {pts.shape[0]:,} points with fields {', '.join(read_fields(path))}; "
            f"{np.count_nonzero(sane):,} of them at a range of 0.5-250 m")


def probe_skipped(shared: Path, models: dict) -> list[tuple[str, str]]:
    """[(files, why they are not used, with what the command does with them)]."""
    out = []
    diffusion = next(iter(models.values()))
    nclt = sorted(shared.glob("other_sensors/nclt_hdl32e/*.bin"))
    if nclt:
        out.append((", ".join(str(p.relative_to(shared)) for p in nclt),
                    "NCLT's packed format (uint16 x, y, z scaled by 0.005 m minus 100 m, uint8 intensity, uint8 "
                    "laser id; 8-byte records): `lidarup_jax.data.formats` has no reader for it. What "
                    f"`lidarup upsample` does with it: {_probe_read(nclt[0])}."))  # fmt: skip
    pw = sorted(shared.glob("other_sensors/os128_patchwork/*.pcd"))
    if pw:
        out.append((", ".join(str(p.relative_to(shared)) for p in pw),
                    f"a 128-beam organised PCD; the reader: {_probe_read(pw[0])}. Even when read, 128 beams are more "
                    "than the packaged model's 64 rows (see the OS-1-128 line)."))
    meta = sorted(shared.glob("ouster/*.json"))
    if meta:
        try:
            plan_geometry(diffusion.config, sensor_from_ouster_metadata(meta[0]), "auto", None,
                          checkpoint_name="the packaged model")
            msg = "accepted"
        except GeometryError as exc:
            msg = f"refused: {common.one_line(exc)}"
        out.append((", ".join(str(p.relative_to(shared)) for p in sorted(shared.glob("ouster/*.pcap"))) or str(meta[0]),
                    f"the OS-1-128 capture as the command reads it (`--meta` json, 128 beams): {msg}. Used instead: "
                    "the frame thinned to 32 beams (below), where the thinned-out beams are the ground truth."))
    argo = sorted(shared.glob("other_sensors/argoverse1_vlp32c/*.ply")) + sorted(shared.glob("other_sensors/av2_vlp32c/*"))
    if argo:
        ply = [p for p in argo if p.suffix == ".ply"]
        extra = ""
        if ply:
            f = read_fields(ply[0])
            lasers = np.unique(np.asarray(f.get("laser_number", np.zeros(1)))).size
            extra = (f" The Argoverse 1 sweep holds {f['x'].shape[0]:,} points but only {lasers} distinct laser numbers, so "
                     "the two sensors' points cannot be told apart by that field.")
        out.append((", ".join(str(p.relative_to(shared)) for p in argo),
                    "two VLP-32C merged into one sweep in the vehicle frame (origin at the rear axle, not at either "
                    "sensor): there is no single projection centre, so a range image of either sensor's beams cannot "
                    "be formed from the points as they are (and `.feather` has no reader)." + extra))
    pcaps = sorted(shared.glob("other_sensors/hdl32e_veloview/*.pcap"))
    if pcaps:
        out.append((", ".join(str(p.relative_to(shared)) for p in pcaps),
                    "VeloView test captures (HDL-32E packets; one is named vlp-16); `lidarup upsample CAPTURE.pcap` decodes "
                    "them revolution by revolution. Not run here: the nuScenes and ndt_omp scans already cover the HDL-32E."))
    return out


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _side_view(ax, kept, gen, title, half_width_deg=12.0, xmax=40.0):
    """Side view (forward distance vs height) of a narrow sector straight ahead: real points grey,
    generated ones orange; heights limited to the real points' range (+-2 m)."""
    z = kept[:, 2]
    ax.set_ylim(float(np.percentile(z, 0.5)) - 2.0, float(np.percentile(z, 99.5)) + 2.0)
    for pts, colour, label in ((kept, "0.85", "real"), (gen, "tab:orange", "generated")):
        az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
        m = (np.abs(az) < half_width_deg) & (pts[:, 0] > 0) & (pts[:, 0] < xmax)
        ax.scatter(pts[m, 0], pts[m, 2], s=0.6, c=colour, marker=".", linewidths=0, label=label, rasterized=True)
    ax.set_facecolor("0.08")
    ax.set_xlim(0, xmax)
    ax.set_title(title, fontsize=8)
    ax.set_xlabel("x [m] (forward, |azimuth| < 12°)", fontsize=7)
    ax.set_ylabel("z [m]", fontsize=7)
    ax.tick_params(labelsize=6)


def _row_plot(ax_frac, ax_depth, result, elev):
    """Return fraction and median depth per dense row, real rows vs each method's generated rows."""
    rows = result["rows"]
    real = next(iter(rows.values()))
    styles = {"fill": ("tab:blue", "x"), "diffusion": ("tab:orange", "+"), "regression": ("tab:green", "1"), "truth": ("tab:red", "o")}
    kept = np.zeros(len(elev), bool)
    kept[:: result["ratio"]] = True
    for ax, key, label in ((ax_frac, "return_fraction", "return fraction"), (ax_depth, "median_depth_m", "median depth [m]")):
        ax.plot(elev[kept], real[key][kept], "k.-", ms=4, lw=0.8, label="real rows")
        for name, st in rows.items():
            c, m = styles.get(name, ("tab:gray", "."))
            ax.plot(elev[~kept], st[key][~kept], ls="none", marker=m, ms=4, color=c,
                    mfc="none" if m == "o" else None, label=f"{name}: generated rows" if name != "truth" else "truth rows")
        ax.set_xlabel("elevation [°]", fontsize=7)
        ax.set_ylabel(label, fontsize=7)
        ax.tick_params(labelsize=6)
        ax.invert_xaxis()
    ax_frac.legend(fontsize=6, loc="best")


def _zoom(ax, img_parts, ratio, title, cols, norm, cmap):
    depth, _, valid = img_parts
    d = np.ma.masked_array(depth[:, cols], ~valid[:, cols])
    ax.imshow(d, cmap=cmap, norm=norm, aspect="auto", interpolation="nearest")
    gen = ~np.asarray(row_is_kept(depth.shape[0], ratio))
    ax.scatter(np.full(np.count_nonzero(gen), -2.0), np.flatnonzero(gen), s=3, c="tab:orange", marker="s", clip_on=False)
    ax.set_title(title, fontsize=8)
    ax.set_xticks([])
    ax.tick_params(labelsize=6)
    ax.set_ylabel("row (orange: generated)", fontsize=6)


def case_figure(res: dict, path: Path, *, dpi: int = 56) -> Path:
    """One PNG: input / upsampled range images, a zoom straight ahead, bird's-eye views of the
    original and generated points, side views and the per-row plots (palette PNG, small)."""
    mpl = viz._mpl()
    geom = res["geom"]
    spec = geom.dense.image_spec
    clouds = res["clouds"]
    scan = res["scans"][0]
    scan["ratio"] = geom.ratio
    images = {f"input ({geom.input.name}, {geom.input.image_spec.height} beams)": next(iter(clouds.values())).prepared.sparse}
    specs = {next(iter(images)): geom.input}
    for name, c in clouds.items():
        label = f"{name}" + (f" ({res['steps']} steps)" if name == "diffusion" else " (one pass)")
        images[label] = normalize(np.where(c.valid, c.depth_m, 0.0), np.where(c.valid, c.reflectance, 0.0), spec)
        specs[label] = geom.dense
    n_img = len(images)
    fig = mpl.Figure(figsize=(14.0, 2.05 * 2 * n_img + 3.0 + 4.2 + 3.2), layout="constrained")
    top, zoom, bev, bottom = fig.subfigures(4, 1, height_ratios=[2.05 * 2 * n_img, 3.0, 4.2, 3.2])
    viz.range_image_panel(images, specs, fig=top, title=f"{res['case'].title}: {scan['path']}")
    # zoom: 40° straight ahead, every row
    w = spec.width
    cols = np.arange(int(w * (0.5 - 20.0 / 360.0)), int(w * (0.5 + 20.0 / 360.0)))
    norm = mpl.colors.LogNorm(vmin=max(spec.min_depth, 0.5), vmax=spec.max_depth)
    cmap = mpl.colormaps[viz.DEPTH_CMAP].with_extremes(bad=viz.INVALID_COLOR)
    parts = {"fill": _image_parts(_fill_image(next(iter(clouds.values())).prepared.sparse, geom.ratio, spec), spec)}
    parts.update({name: (c.depth_m, c.reflectance, c.valid) for name, c in clouds.items()})
    if "truth_image" in res:
        parts["truth"] = res["truth_image"]
    axes = zoom.subplots(1, len(parts))
    for ax, (name, p) in zip(np.atleast_1d(axes), parts.items()):
        _zoom(ax, p, geom.ratio, f"{name}: depth, azimuth ±20° (all {spec.height} rows)", cols, norm, cmap)
    kept = next(iter(clouds.values())).points[~next(iter(clouds.values())).generated]
    pts = {"original": kept}
    for name, c in clouds.items():
        pts[f"{name}: generated only"] = c.points[c.generated]
    viz.bev_panel(pts, extent=30.0, point_size=0.5, fig=bev)
    axes = bottom.subplots(1, len(clouds) + 2)
    for ax, (name, c) in zip(axes, clouds.items()):
        _side_view(ax, kept, c.points[c.generated], f"side view: real + {name} generated")
    elev = np.asarray(spec.beam_elevations_deg)
    _row_plot(axes[-2], axes[-1], scan, elev)
    rgb = viz.figure_to_array(fig, dpi=dpi)
    return _save_palette_png(rgb, path)


def _save_palette_png(rgb: np.ndarray, path: Path, colours: int = 64) -> Path:
    """Write (H, W, 3) uint8 as an adaptive-palette PNG (a fraction of the RGB size), atomically."""
    from PIL import Image

    img = Image.fromarray(rgb).quantize(colors=colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    atomic_write(path, lambda f: f.write(buf.getvalue()))
    return path


# --------------------------------------------------------------------------------------------
# Markdown
# --------------------------------------------------------------------------------------------


def _f(v, fmt="{:.2f}") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _summary_table(scan: dict) -> list[str]:
    lines = ["| rows | return fraction | median depth [m] | p90 depth [m] | mean refl. | step to real neighbours [m] | real-real step [m] | step ratio | outside bracket |",
             "|---|--:|--:|--:|--:|--:|--:|--:|--:|"]  # fmt: skip
    s = scan["summary"]
    first = next(iter(s.values()))
    real = first["real"]
    lines.append(f"| real rows | {_f(real['return_fraction'], '{:.3f}')} | {_f(real['median_depth_m'])} | {_f(real['p90_depth_m'])} | "
                 f"{_f(real['mean_reflectance'], '{:.3f}')} | | {_f(first['steps']['real_step_m'], '{:.3f}')} | | |")
    for name, sm in s.items():
        g, st = sm["generated"], sm["steps"]
        label = "truth (thinned-out beams)" if name == "truth" else f"{name}: generated rows"
        lines.append(f"| {label} | {_f(g['return_fraction'], '{:.3f}')} | {_f(g['median_depth_m'])} | {_f(g['p90_depth_m'])} | "
                     f"{_f(g['mean_reflectance'], '{:.3f}')} | {_f(st['gen_step_m'], '{:.3f}')} | | {_f(st['step_ratio'])} | "
                     f"{_f(100 * st['outside_fraction'], '{:.1f} %')} |")
    for name, sm in s.items():
        e = sm["extrapolated"]
        if math.isfinite(e["return_fraction"]) and name != "truth":
            lines.append(f"| {name}: extrapolated row(s) below the lowest beam | {_f(e['return_fraction'], '{:.3f}')} | "
                         f"{_f(e['median_depth_m'])} | {_f(e['p90_depth_m'])} | {_f(e['mean_reflectance'], '{:.3f}')} | | | | |")
    return lines


def empty_rows(return_fraction, ratio: int, *, empty: float = 0.1, full: float = 0.5) -> np.ndarray:
    """Indices of the generated rows that are (nearly) empty between returning real rows: return
    fraction < ``empty`` while every real row around them returns on > ``full`` of its pixels
    (extrapolated rows count with the one real row above them)."""
    frac = np.asarray(return_fraction, np.float64)
    h, r = frac.size, int(ratio)
    out = []
    for g in range(h):
        if g % r == 0 or frac[g] >= empty:
            continue
        a = g - g % r
        around = [a] + ([a + r] if a + r < h else [])
        if all(frac[n] > full for n in around):
            out.append(g)
    return np.asarray(out, np.int64)


def _paragraph(res: dict) -> str:
    """The short reading of one sensor, from its numbers."""
    scans = res["scans"]
    case = res["case"]

    def mean(model, part, key):
        vals = [s["summary"][model][part][key] if part != "steps" else s["summary"][model]["steps"][key]
                for s in scans if model in s["summary"]]
        vals = [v for v in vals if math.isfinite(v)]
        return float(np.mean(vals)) if vals else math.nan

    real_ret = mean("fill", "real", "return_fraction")
    bits = [f"Over {len(scans)} scan(s) the real rows return on {100 * real_ret:.0f} % of their pixels."]
    for m in [m for m in MODELS if m in res["clouds"]]:
        gen_ret = mean(m, "generated", "return_fraction")
        ratio = mean(m, "steps", "step_ratio")
        outside = mean(m, "steps", "outside_fraction")
        refl_g, refl_r = mean(m, "generated", "mean_reflectance"), mean(m, "real", "mean_reflectance")
        bits.append(
            f"{m}: generated rows return on {100 * gen_ret:.0f} % of pixels ({'fewer' if gen_ret < real_ret else 'more'} than the "
            f"real rows), their depth steps to the real neighbours are {ratio:.2f}× the real-to-real step (fill: "
            f"{mean('fill', 'steps', 'step_ratio'):.2f}×) and {100 * outside:.1f} % of their pixels lie outside the depth "
            f"bracket of the two real rows around them (fill: {100 * mean('fill', 'steps', 'outside_fraction'):.1f} %); "
            f"mean reflectance {refl_g:.3f} vs {refl_r:.3f} on the real rows.")
        if gen_ret > 0.99 and real_ret < 0.95:
            bits.append(f"{m} never leaves a generated pixel empty: where the real rows have no return (sky, beyond "
                        f"{res['geom'].dense.image_spec.max_depth:g} m, the vehicle's shadow) it invents points.")
        elev = np.asarray(res["geom"].dense.image_spec.beam_elevations_deg)
        holes = [empty_rows(sc["rows"][m]["return_fraction"], res["geom"].ratio) for sc in scans if m in sc["rows"]]
        if holes and any(h.size for h in holes):
            worst = max(holes, key=len)
            bits.append(f"{m} leaves {', '.join(str(len(h)) for h in holes)} generated row(s) per scan (nearly) empty between "
                        f"returning real rows, at {', '.join(f'{elev[g]:+.1f}°' for g in worst)} in the worst scan "
                        f"(the model was trained on +3..-24.6°).")
        ext = mean(m, "extrapolated", "return_fraction")
        if math.isfinite(ext):
            bits.append(f"{m}'s extrapolated row below the lowest beam returns on {100 * ext:.0f} % of its pixels"
                        + (": points at an elevation the sensor never measures." if ext > 0.05 else "."))
    for m, err in res["errors"].items():
        bits.append(f"**`--model {m}` fails here**: the command skips every file with “{err}”.")
    if "mae" in res:
        mae = res["mae"]
        fill = mae["fill"]["masked"]
        parts = ", ".join(f"{k} {v['masked']:.3f} m ({v['masked'] / fill:.2f}× fill)" for k, v in mae.items() if k != "fill")
        bits.append(f"Against the thinned-out beams (ground truth): depth MAE of the generated rows, fill {fill:.3f} m, {parts}.")
    if case.sensor == "vlp32c":
        bits.append("The VLP-32C's beams are far from uniform (0.33° apart around the horizon, 9.4° between the two lowest), so the "
                    "halfway rows of ×2 sit at very different spacings, none like the 0.44° rows the model was trained on.")
    return " ".join(bits)


def write_markdown(results: list, skipped: list, out_md: Path, fig_dir: Path, command: str, total_s: float, *,
                   steps: int = STEPS) -> Path:
    """``OUT.md``: how it was made, per sensor a paragraph, tables and the figure, then the skipped scans."""
    rel = Path(fig_dir.name) if fig_dir.parent == out_md.parent else fig_dir
    lines = [
        "# `lidarup upsample` on other sensors",
        "",
        f"Generated by `{command}` ({total_s:.0f} s on this machine); every number below comes from it. Each "
        f"real 32-beam scan was upsampled as `lidarup upsample --sensor S FILES` does it (sparse mode, seed {SEED}, "
        f"batch {BATCH}; the same library calls, checked against the command itself below), once with "
        f"`--model diffusion` ({steps} steps) and once with `--model regression`. The Ouster frame has 128 beams, "
        "more than the packaged models' 64 rows, so it is thinned and upsampled back through the same calls with "
        "the thinned sensor (`sparse_sensor(get_sensor('os1-128'), k)`, the library path for a sensor without a "
        "preset); there the thinned-out beams are a ground truth. "
        "No ground truth exists for a real 32-beam scan, so the generated rows are compared with the real rows "
        "around them; `fill` (validity-aware linear interpolation of the same real rows) is the reference.",
        "",
        "Columns: *return fraction* = pixels with a return / columns; *median / p90 depth* and *mean refl.* over the "
        "pixels with a return; *step to real neighbours* = median |depth of a generated pixel − depth of the real "
        "pixel above or below it|; *real-real step* = the same between the two real rows around it; *step ratio* = "
        "their quotient (≈ 0.5 on a smooth surface halfway between its beams at ×2; ≈ 1 when a generated row "
        "jumps as far as a new beam would); *outside bracket* = generated pixels whose depth lies more than "
        f"{100 * BRACKET_TOL:.0f} % outside the depths of both real neighbours (a point off the surface they span; "
        "0 for `fill` by construction). Interior generated rows only; the row after the lowest beam "
        "(no real row below it) is listed on its own. The model sees depths up to its 80 m limit only.",
        "",
    ]
    for res in results:
        case = res["case"]
        lines += [f"## {case.title}", ""]
        if "missing" in res:
            lines += [f"Not run: {res['missing']}.", ""]
            continue
        lines += [f"Files ({len(res['files'])}): " + ", ".join(f"`{f}`" for f in res["files"]) + ".",
                  f"Geometry: {res['geometry']}. Sampling time (first call includes compilation): "
                  + ", ".join(f"{m} {t:.1f} s" for m, t in res["timing"].items()) + ".", ""]
        if "cli" in res:
            lines += [f"Check, the first file through the `lidarup upsample` command itself (`--format npz`): "
                      + "; ".join(f"`--model {m}`: {t}" for m, t in res["cli"].items()) + ".", ""]
        if case.thin:
            el = np.asarray(res["geom"].input.image_spec.beam_elevations_deg)
            step = case.thin // res["geom"].ratio
            lines += [f"The frame's {res['native_points']:,} returns: the {res['kept_points']:,} on beams 0, {case.thin}, "
                      f"{2 * case.thin}, … are the input (a {el.size}-beam sensor, {np.mean(-np.diff(el)):.2f}° apart on "
                      f"average); the other beams whose number is a multiple of {step} lie on the generated rows "
                      "and are their truth.", ""]  # fmt: skip
        lines += [_paragraph(res), ""]
        fig = res.get("figure")
        if fig is not None:
            lines += [f"![{case.name}]({rel / fig.name})", ""]
        for scan in res["scans"]:
            gen = ", ".join(f"{m} {n:,}" for m, n in scan["generated_points"].items())
            lines += [f"**`{scan['path']}`**: {scan['points']:,} points in ({scan['beyond_max']:,} beyond the model's "
                      f"80 m), generated points: {gen}.", ""]
            lines += _summary_table(scan) + [""]
        if "mae" in res:
            lines += ["| method | depth MAE [m], protocol `masked` (truth: the thinned-out beams) | vs fill | depth MAE where both return [m] | truth returns missed | predicted returns invented |",
                      "|---|--:|--:|--:|--:|--:|"]  # fmt: skip
            for k, v in res["mae"].items():
                lines.append(f"| {k} | {v['masked']:.3f} | {v['masked'] / res['mae']['fill']['masked']:.2f}× | {_f(v['both'], '{:.3f}')} | "
                             f"{100 * v['missed']:.1f} % | {100 * v['invented']:.1f} % |")
            lines.append("")
    if skipped:
        lines += ["## Scans not used", "", "| files | why |", "|---|---|"]
        lines += [f"| `{f}` | {why} |" for f, why in skipped] + [""]
    atomic_write(out_md, lambda f: f.write("\n".join(lines).encode()))
    return out_md


# --------------------------------------------------------------------------------------------
# Command
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.other_sensors", description=__doc__.split("\n\n")[0])
    p.add_argument("--shared", default="../shared/data/lidar", help="folder of the real scans (default ../shared/data/lidar)")
    p.add_argument("--out", default="docs/other_sensors", help="figure folder; the markdown is OUT.md (default docs/other_sensors)")
    p.add_argument("--cases", nargs="+", default=None, choices=[c.name for c in CASES], help="only these sensors")
    p.add_argument("--steps", type=int, default=STEPS, help=f"diffusion steps (default {STEPS}, the command's default)")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    p.add_argument("--no-cli-check", action="store_true",
                   help="skip re-running the first file through the lidarup command itself")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    shared = Path(args.shared)
    if not shared.is_dir():
        print(f"other_sensors: --shared {shared} is not a folder", file=sys.stderr)
        return 2
    fig_dir = Path(args.out)
    out_md = fig_dir.with_suffix(".md")
    fig_dir.mkdir(parents=True, exist_ok=True)
    models = {}
    with common.quiet_absl():
        for name in MODELS:
            models[name] = load_model(name)[0]
    results = []
    for case in CASES:
        if args.cases and case.name not in args.cases:
            continue
        print(f"other_sensors: {case.name} ...", file=sys.stderr, flush=True)
        run = run_thinned_case if case.thin else run_sparse_case
        res = run(case, shared, models, steps=args.steps)
        if "missing" not in res and not case.thin and not args.no_cli_check and not any("cli" in r for r in results):
            res["cli"] = cli_check(shared / res["files"][0], case.sensor, res["clouds"], steps=args.steps)
        if "missing" not in res and not args.no_figures:
            res["figure"] = case_figure(res, fig_dir / f"{case.name}.png")
        results.append(res)
    skipped = probe_skipped(shared, models)
    command = "python -m experiments.other_sensors " + " ".join(argv if argv is not None else sys.argv[1:])
    write_markdown(results, skipped, out_md, fig_dir, command.strip(), time.perf_counter() - t0, steps=args.steps)
    print(f"other_sensors: wrote {out_md}" + ("" if args.no_figures else f" and {fig_dir}/"), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
