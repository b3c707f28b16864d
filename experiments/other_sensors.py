"""What a user gets from ``lidarup upsample`` on sensors other than the HDL-64E (issue 14, item 5).

    python -m experiments.other_sensors --shared ../shared/data/lidar --out docs/other_sensors

reads the real scans of other sensors from ``--shared`` (the folder the user names; nothing is
copied into the project), upsamples each one exactly as ``lidarup upsample --sensor S`` does (sparse
mode: `lidarup_jax.cloud.plan_geometry` / `prepare_model` / `scan_keys` / `upsample_clouds`, the
calls of `lidarup_jax.apps.upsample`, file i of a run keyed ``scan_keys(key(seed), [i])``), with
both packaged models (``--model diffusion`` at its own step count, and ``--model regression``), and writes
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
import numpy as np

from experiments.other_sensors_report import case_figure, format_number, write_markdown
from experiments.row_statistics import fill_image, image_parts, row_statistics, summarize_rows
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
from lidarup_jax.evaluation.baselines import interpolate_rows
from lidarup_jax.evaluation.metrics import image_errors
from lidarup_jax.geometry.projection import normalize, row_is_kept, scan_to_image
from lidarup_jax.geometry.sensors import get_sensor, sensor_from_ouster_metadata, sparse_sensor

__all__ = [
    "Case",
    "CASES",
    "MODELS",
    "upsample_like_cli",
    "run_sparse_case",
    "run_thinned_case",
    "main",
]

MODELS = ("diffusion", "regression")
STEPS = 8
SEED = 0
BATCH = 4  # lidarup upsample's default --batch-size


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


def _method_images(cloud: UpsampledCloud, geom) -> dict:
    """{"fill": (depth, refl, valid)} of the cloud's own known rows (the reference)."""
    return {"fill": image_parts(fill_image(cloud.prepared.sparse, geom.ratio, geom.dense.image_spec), geom.dense.image_spec)}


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
                              f"largest coordinate difference {format_number(diff, '{:.2g}')} m")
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
    pd, _, pv = image_parts(pred_img, spec)
    td, _, tv = image_parts(truth_img, spec)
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
    mae = {"fill": _masked_mae(fill_image(sparse_img, r, spec), truth, r, spec),
           "bilinear": _masked_mae(np.asarray(interpolate_rows(sparse_img[None], r, "bilinear"))[0], truth, r, spec)}
    for name, c in per_model.items():
        pred = normalize(np.where(c[0].valid, c[0].depth_m, 0.0), np.where(c[0].valid, c[0].reflectance, 0.0), spec)
        mae[name] = _masked_mae(np.asarray(pred), truth, r, spec)
    t_depth, t_refl, t_valid = image_parts(truth, spec)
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
# Command
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.other_sensors", description=__doc__.split("\n\n")[0])
    p.add_argument("--shared", default="../shared/data/lidar", help="folder of the real scans (default ../shared/data/lidar)")
    p.add_argument("--out", default="docs/other_sensors", help="figure folder; the markdown is OUT.md (default docs/other_sensors)")
    p.add_argument("--cases", nargs="+", default=None, choices=[c.name for c in CASES], help="only these sensors")
    p.add_argument("--steps", type=int, default=None, help="diffusion steps (default: the diffusion model's own, "
                   "its config's sample_steps, as `lidarup upsample` uses)")  # fmt: skip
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
    if args.steps is None:  # the diffusion model's own step count (STEPS without one)
        args.steps = int(models["diffusion"].config.sample_steps) if "diffusion" in models else STEPS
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
    write_markdown(results, skipped, out_md, fig_dir, command.strip(), time.perf_counter() - t0, steps=args.steps, seed=SEED,
                   batch=BATCH)
    print(f"other_sensors: wrote {out_md}" + ("" if args.no_figures else f" and {fig_dir}/"), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
