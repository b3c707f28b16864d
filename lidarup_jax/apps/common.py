"""What the ``lidarup`` sub-commands share: one-line errors, model and sensor lookup, the
compilation cache, input discovery, per-file output and the progress / note lines.

CLI side only: `lidarup_jax.cli` and the command modules of `lidarup_jax.apps` import this; the
library modules (`lidarup_jax.cloud`, `lidarup_jax.recordings`, `lidarup_jax.captures`,
`lidarup_jax.rerun_view`) never do.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lidarup_jax.checkpoint import default_checkpoint_path
from lidarup_jax.cloud import Geometry, describe_table, report_maes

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


def load_model(checkpoint: Optional[str]):
    """(ModelParams, path) from --checkpoint or the default model; CLIError on any problem."""
    from lidarup_jax.checkpoint import restore_params

    if checkpoint is None:
        try:
            path = default_checkpoint_path()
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
    """`lidarup_jax.sensors.get_sensor`, with CLIError for an unknown name."""
    from lidarup_jax.sensors import get_sensor as lookup

    try:
        return lookup(name)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def show_sensor(sensor, width: Optional[int]):
    """``sensor`` with ``width`` range-image columns (unchanged for None)."""
    if width is None:
        return sensor
    spec = dataclasses.replace(sensor.image_spec, width=width)
    return dataclasses.replace(sensor, image_spec=spec)


def positive(name, value, minimum=1):
    """CLIError when the option ``name`` was given a ``value`` below ``minimum`` (None passes)."""
    if value is not None and value < minimum:
        raise CLIError(f"{name} must be >= {minimum}, got {value}")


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
    import jax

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
    from lidarup_jax.data.formats import SUPPORTED_EXTENSIONS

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
    """One line naming ``path`` and the problem ``exc`` (format errors already name the file)."""
    from lidarup_jax.data.formats import PointCloudFormatError

    if isinstance(exc, PointCloudFormatError):
        return one_line(exc)
    return one_line(f"{path}: {exc}")


def skip(path, exc) -> None:
    """Report a skipped file on stderr without breaking a progress bar."""
    from tqdm import tqdm

    tqdm.write(f"{PROG}: skipped {problem_text(path, exc)}", file=sys.stderr)  # keeps a progress bar intact


def say(text: str, quiet: bool) -> None:
    """A per-file line on stdout that does not break the progress bar (on stderr)."""
    if quiet:
        return
    from tqdm import tqdm

    tqdm.write(text, file=sys.stdout)


def progress(total: Optional[int], quiet: bool, unit: str = "scan"):
    """A tqdm bar on stderr ("upsampling"), off with ``quiet``."""
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc="upsampling", file=sys.stderr, disable=True if quiet else None,
                dynamic_ncols=True)


def notes(config, geom: Geometry, replaced: bool, args) -> None:
    """The notes printed before upsampling: the chosen mode/ratio when picked automatically, a
    replaced ray-angle table, an unconditional model, a ratio the model was not trained for."""
    from lidarup_jax.masks import upsample_factors_drawn

    if args.quiet:
        return
    masks = config.masks
    if args.mode == "auto" or args.ratio is None:
        src = geom.input.image_spec.height if geom.mode == "sparse" else geom.height // geom.ratio + (geom.height % geom.ratio > 0)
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
    from lidarup_jax.data.formats import write_points

    prep = cloud.prepared
    extras = None
    if fmt in HOLDS_FIELDS:
        extras = {"generated": cloud.generated.astype(np.uint8)}
        if samples:
            extras["uncertainty"] = cloud.uncertainty
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt in ("las", "laz"):  # LAS 1.4 via laspy (lidarup_jax.data.las); generated/uncertainty as extra dims
        from lidarup_jax.data.las import write_las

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
