"""What the ``lidarup`` sub-commands share: one-line errors, model and sensor lookup, the
compilation cache, input discovery, per-file output and the progress / note lines.

CLI side only: `lidarup_jax.apps.cli` and the command modules of `lidarup_jax.apps` import this; the
library modules (`lidarup_jax.cloud`, `lidarup_jax.io.recordings`, `lidarup_jax.io.captures`,
`lidarup_jax.io.rerun_view`) never do.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
import sys
from pathlib import Path
from typing import Optional, Sequence

import jax
import numpy as np
from tqdm import tqdm

from lidarup_jax.checks import positive_int
from lidarup_jax.cloud import Geometry, describe_table, plan_geometry, prepare_model
from lidarup_jax.data.formats import SUPPORTED_EXTENSIONS, PointCloudFormatError, write_points
from lidarup_jax.data.las import write_las
from lidarup_jax.diffusion.masks import upsample_factors_drawn
from lidarup_jax.evaluation.baselines import interpolate_rows
from lidarup_jax.evaluation.metrics import image_errors
from lidarup_jax.geometry.projection import normalize, row_is_kept
from lidarup_jax.geometry.sensors import get_sensor as _lookup_sensor
from lidarup_jax.model.checkpoint import default_checkpoint_path, restore_params

PROG = "lidarup"
EXIT_OK, EXIT_FILES_FAILED, EXIT_ERROR = 0, 1, 2
OUTPUT_FORMATS = ("bin", "ply", "pcd", "npy", "npz", "las", "laz")
EXT = {"bin": ".bin", "ply": ".ply", "pcd": ".pcd", "npy": ".npy", "npz": ".npz", "las": ".las", "laz": ".laz"}
WRITE_FMT = {"bin": "kitti", "ply": "ply", "pcd": "pcd", "npy": "npy", "npz": "npz"}
DEFAULT_OUT = {"bin": "bin", "nuscenes": "bin", "pcd": "pcd", "ply": "ply", "npy": "npy", "npz": "npz"}
HOLDS_FIELDS = ("ply", "pcd", "npz", "las", "laz")  # formats with room for 'generated' / 'uncertainty'


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def one_line(text) -> str:
    """``text`` with every run of whitespace (newlines included) as one space."""
    return " ".join(str(text).split())


# The `lidarup_jax.data.formats.read_points` keyword arguments and the flags of `lidarup upsample`
# and `lidarup show` that set them (`read_options`). The library's messages hint at the keywords
# ("pass drop_nonfinite=True to drop them"); `cli_message` names the flags instead.
READ_FLAGS = {"drop_nonfinite": "--drop-nonfinite", "fill_reflectance": "--fill-reflectance",
              "reflectance_scale": "--reflectance-scale", "columns": "--columns"}
_KEYWORD_HINT = re.compile(r"\b(" + "|".join(READ_FLAGS) + r")=([^\s,;)]*)")


def read_options(args) -> dict:
    """The `read_points` keyword arguments of the `READ_FLAGS` in ``args`` (defaults where unset)."""
    return {"drop_nonfinite": bool(getattr(args, "drop_nonfinite", False)),
            "fill_reflectance": getattr(args, "fill_reflectance", None),
            "reflectance_scale": getattr(args, "reflectance_scale", None),
            "columns": getattr(args, "columns", None)}


def _flag_for(match) -> str:
    name, value = match.group(1), match.group(2)
    if name == "drop_nonfinite":  # a switch: "drop_nonfinite=True" -> "--drop-nonfinite"
        return READ_FLAGS[name]
    return f"{READ_FLAGS[name]} {value or 'VALUE'}"


def cli_message(text) -> str:
    """`one_line` of ``text`` with the library's keyword hints written as the `READ_FLAGS` that
    do the same: "pass drop_nonfinite=True" -> "pass --drop-nonfinite", "columns=4" -> "--columns 4",
    "reflectance_scale=" -> "--reflectance-scale VALUE"."""
    return _KEYWORD_HINT.sub(_flag_for, one_line(text))


# --------------------------------------------------------------------------------------------
# Model, sensor, numbers
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def quiet_absl():
    """Silence orbax/absl INFO and WARNING chatter (e.g. 'read only' notes) during restores."""
    logger = logging.getLogger("absl")
    old = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(old)


def load_model(checkpoint: Optional[str], model: str = "diffusion"):
    """(ModelParams, path) from --checkpoint or the packaged `model` ("diffusion" or "regression",
    see `default_checkpoint_path`); CLIError on any problem."""
    if checkpoint is None:
        try:
            path = default_checkpoint_path(model=model)
        except FileNotFoundError as exc:
            raise CLIError(str(exc)) from None
    else:
        path = Path(checkpoint)
        if not path.exists():
            raise CLIError(f"checkpoint {path} does not exist")
        if not path.is_dir():
            hint = " (an R2DM .pth? convert it first: lidarup convert-r2dm FILE.pth OUTDIR)" if path.suffix == ".pth" else ""
            raise CLIError(f"checkpoint {path} is a file, expected a lidarup-jax checkpoint directory{hint}")
    try:
        with quiet_absl():
            params = restore_params(path)
    except ValueError as exc:  # CheckpointError and config errors
        raise CLIError(one_line(exc)) from None
    return params, path


def get_sensor(name):
    """`lidarup_jax.geometry.sensors.get_sensor`, with CLIError for an unknown name."""
    try:
        return _lookup_sensor(name)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def show_sensor(sensor, width: Optional[int]):
    """``sensor`` with ``width`` range-image columns (unchanged for None)."""
    if width is None:
        return sensor
    spec = dataclasses.replace(sensor.image_spec, width=width)
    return dataclasses.replace(sensor, image_spec=spec)


def positive(name, value, minimum=1):
    """`lidarup_jax.checks.positive_int` for the option ``name`` as a CLIError (None passes)."""
    if value is None:
        return None
    try:
        return positive_int(value, name, where=PROG, minimum=minimum)
    except ValueError as exc:
        raise CLIError(str(exc).removeprefix(f"{PROG}: ")) from None


def model_for(args, sensor, *, report_needs_thin: bool = False):
    """(params prepared for the geometry, geometry) of --checkpoint / --sensor / --mode / --ratio,
    with the notes printed and the compilation cache enabled."""
    params, ckpt_path = load_model(args.checkpoint, getattr(args, "model", None) or "diffusion")
    geom = plan_geometry(params.config, sensor, args.mode, args.ratio, checkpoint_name=f"checkpoint {ckpt_path}")
    if report_needs_thin and args.report and geom.mode != "thin":
        raise CLIError("--report compares generated rows with the scan itself and needs --mode thin")
    params, replaced = prepare_model(params, geom)
    notes(params.config, geom, replaced, args)
    enable_compile_cache(args.compile_cache)
    return params, geom


# --------------------------------------------------------------------------------------------
# Compilation cache
# --------------------------------------------------------------------------------------------


def compile_cache_dir(arg: Optional[str], env=None) -> Optional[Path]:
    """Where to keep JAX's persistent compilation cache: --compile-cache, else $LIDARUP_COMPILE_CACHE,
    else $XDG_CACHE_HOME/lidarup-jax/xla (~/.cache/...); None for "off"."""
    env = os.environ if env is None else env
    value = arg if arg is not None else env.get("LIDARUP_COMPILE_CACHE")
    if value is not None:
        return None if value.strip().lower() in ("", "off", "none", "0", "no") else Path(value).expanduser()
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lidarup-jax" / "xla"


def enable_compile_cache(arg: Optional[str]) -> None:
    """Point JAX's persistent compilation cache at `compile_cache_dir` (unless off or already set)."""
    path = compile_cache_dir(arg)
    if path is None or jax.config.jax_compilation_cache_dir:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # an unwritable cache only costs compile time
    jax.config.update("jax_compilation_cache_dir", str(path))


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


def strip_ext(name: str) -> str:
    """A file name without its point-cloud extension (``.pcd.bin`` counts as one)."""
    low = name.lower()
    for ext in (".pcd.bin", ".bin", ".pcd", ".ply", ".npy", ".npz"):
        if low.endswith(ext):
            return name[: -len(ext)]
    return Path(name).stem


def _supported(path: Path) -> bool:
    low = path.name.lower()
    return not path.name.startswith(".") and any(low.endswith(e) for e in SUPPORTED_EXTENSIONS)


def collect_inputs(paths: Sequence[str], exclude: Optional[Path] = None):
    """Expand files and directories (recursively, supported extensions, no hidden files).

    Returns (items, problems): items are (path, name relative to its argument), problems are
    one-line messages for arguments that do not exist or hold nothing to read.
    """
    items, problems = [], []
    exclude = exclude.resolve() if exclude is not None else None
    for arg in paths:
        p = Path(arg)
        if p.is_dir():
            found = []
            for f in sorted(p.rglob("*")):
                if not f.is_file() or not _supported(f):
                    continue
                if exclude is not None and exclude in f.resolve().parents:
                    continue
                if any(part.startswith(".") for part in f.relative_to(p).parts):
                    continue
                found.append((f, f.relative_to(p)))
            if not found:
                problems.append(f"{p}: directory holds no point-cloud files (.bin, .pcd.bin, .pcd, .ply, .npy, .npz)")
            items.extend(found)
        elif p.exists():
            items.append((p, Path(p.name)))
        else:
            problems.append(f"{p}: no such file or directory")
    return items, problems


# --------------------------------------------------------------------------------------------
# Lines on the terminal
# --------------------------------------------------------------------------------------------


def problem_text(path, exc) -> str:
    """One line naming ``path`` and the problem ``exc`` (format errors already name the file), with
    the library's keyword hints as CLI flags (`cli_message`)."""
    if isinstance(exc, PointCloudFormatError):
        return cli_message(exc)
    return cli_message(f"{path}: {exc}")


def skip(path, exc) -> None:
    """Report a skipped file on stderr without breaking a progress bar."""
    tqdm.write(f"{PROG}: skipped {problem_text(path, exc)}", file=sys.stderr)  # keeps a progress bar intact


def say(text: str, quiet: bool) -> None:
    """A per-file line on stdout that does not break the progress bar (on stderr)."""
    if quiet:
        return
    tqdm.write(text, file=sys.stdout)


def progress(total: Optional[int], quiet: bool, unit: str = "scan"):
    """A tqdm bar on stderr ("upsampling"), off with ``quiet``."""
    return tqdm(total=total, unit=unit, desc="upsampling", file=sys.stderr, disable=True if quiet else None,
                dynamic_ncols=True)


def notes(config, geom: Geometry, replaced: bool, args) -> None:
    """The notes printed before upsampling: the chosen mode/ratio when picked automatically, a
    replaced ray-angle table, an unconditional model, a ratio the model was not trained for."""
    if args.quiet:
        return
    masks = config.masks
    if args.mode == "auto" or args.ratio is None:
        src = geom.input.image_spec.height if geom.mode == "sparse" else int(row_is_kept(geom.height, geom.ratio).sum())
        print(f"{PROG}: {geom.mode} mode, ratio {geom.ratio}: {src} -> {geom.height} rows "
              f"({geom.dense.image_spec.width} columns)", file=sys.stderr)
    if replaced:
        print(
            f"{PROG}: note: ray angles for the model set to the {geom.dense.name} grid "
            f"({geom.height}x{geom.dense.image_spec.width}, {describe_table(geom.dense.image_spec)}); "
            f"the model was trained on {describe_table(config.image)}",
            file=sys.stderr,
        )
    if masks.unconditional:
        print(f"{PROG}: note: {config.name!r} is an unconditional model; its upsampling may be poor", file=sys.stderr)
    elif "upsample" in masks.families and geom.ratio not in upsample_factors_drawn(masks):
        print(f"{PROG}: note: the model was trained for ratio(s) {list(upsample_factors_drawn(masks))}, running at {geom.ratio}",
              file=sys.stderr)


def _masked_depth_mae(pred_img, truth_img, geom: Geometry):
    """(depth MAE [m], pixels) under the evaluation protocol 'masked' (`lidarup_jax.evaluation.metrics`):
    generated rows whose ground truth is valid; an empty prediction there counts as 0 m."""
    spec = geom.dense.image_spec
    mask = np.broadcast_to(~row_is_kept(spec.height, geom.ratio)[:, None], truth_img.shape[:2])
    m = image_errors(np.asarray(pred_img)[None], np.asarray(truth_img)[None], mask[None], spec, protocol="masked")
    return float(m["masked/depth_mae_m"]), int(m["masked/num_pixels"])


def report_maes(depth, refl, valid, sparse, truth_img, geom: Geometry):
    """(ours, bilinear) masked depth MAE, the same numbers `experiments.evaluate` reports."""
    spec = geom.dense.image_spec
    ours = normalize(np.where(valid, depth, 0.0), np.where(valid, refl, 0.0), spec)
    bilinear = np.asarray(interpolate_rows(np.asarray(sparse)[None], geom.ratio, "bilinear"))[0, : spec.height]
    return _masked_depth_mae(ours, truth_img, geom), _masked_depth_mae(bilinear, truth_img, geom)[0]


def print_mae_summary(maes, base_maes) -> None:
    """The closing line of a ``--report`` run (nothing when no scan was scored)."""
    if maes:
        print(f"{PROG}: mean depth MAE of generated rows over {len(maes)} scan(s): {np.nanmean(maes):.3f} m "
              f"(bilinear interpolation: {np.nanmean(base_maes):.3f} m)")


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def write_cloud(path, out: Path, fmt: str, cloud, geom: Geometry, *, samples: Optional[int], report: bool):
    """Write one `lidarup_jax.cloud.UpsampledCloud` to ``out`` in ``fmt`` (`OUTPUT_FORMATS`).

    ply/pcd/npz/las/laz get the per-point 'generated' flag and, with ``samples``, 'uncertainty'.
    Returns (the per-file line naming ``path``, points written, (ours, bilinear) depth MAE of the
    generated rows [m] with ``report``, else None).
    """
    prep = cloud.prepared
    extras = None
    if fmt in HOLDS_FIELDS:
        extras = {"generated": cloud.generated.astype(np.uint8)}
        if samples:
            extras["uncertainty"] = cloud.uncertainty
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt in ("las", "laz"):  # LAS 1.4 via laspy (lidarup_jax.data.las); generated/uncertainty as extra dims
        write_las(out, cloud.points, extra_fields=extras)
    else:
        write_points(out, cloud.points, fmt=WRITE_FMT[fmt], extra_fields=extras)
    unc = cloud.uncertainty[cloud.generated]
    line = f"{path} -> {out}: {cloud.num_input:,} points in"
    if geom.mode == "thin":
        line += f" ({prep.kept.shape[0]:,} on kept beams)"
    line += f", {cloud.points.shape[0]:,} out ({cloud.num_generated:,} generated"
    if samples:
        line += f", median uncertainty {float(np.median(unc)) if unc.size else 0.0:.2f} m"
    line += ")"
    mae = None
    if report:
        (m, n), b = report_maes(cloud.depth_m, cloud.reflectance, cloud.valid, prep.sparse, prep.truth, geom)
        mae = (m, b)
        line += f", depth MAE {m:.3f} m on {n:,} px (protocol 'masked'; bilinear {b:.3f} m)"
    return line, cloud.points.shape[0], mae
