"""Point clouds in, point clouds out: upsampling real scans as a library call.

    import lidarup_jax as lj
    from lidarup_jax.cloud import upsample_points

    params = lj.restore_params(lj.default_checkpoint_path())
    cloud = upsample_points(params, points, sensor="hdl32e", steps=8)   # points: (N, 4) x, y, z, refl
    cloud.points      # (M, 4) float32: the input points that are kept, then the generated ones
    cloud.generated   # (M,) bool

Two situations (``mode``; ``"auto"`` picks sparse when the sensor has fewer beams than the model
has rows, thin when it has as many):

* ``sparse``: the scan comes from a sensor with few beams. It is projected onto the sensor's own
  beam layout (H_s rows) and upsampled ``ratio`` r times in rows, to a dense grid of H_s * r rows
  in which row k*r is real beam k and the r - 1 rows after it lie at elevations interpolated
  between beam k and beam k+1 (`dense_sensor`). The model's image must have exactly that many
  rows; its width is used as the number of columns. The model's ray-angle table is replaced by
  the dense grid's (`model_coords`) unless that grid is the one the model was trained on. Every
  input point is kept.
* ``thin``: the scan is dense (e.g. KITTI HDL-64E); rows 0, r, 2r, ... of its range image are
  kept and the others generated, for evaluation against the scan itself. The points on kept
  rows are kept.

Randomness: scan i of a run uses the key ``scan_keys(key, [i])`` (= fold_in(key, i)) and its
sample j ``fold_in(that key, j)`` (`lidarup_jax.diffusion.keys`, the one derivation the sampler and
the evaluation use too), so a result depends only on (key, i, j): never on how scans are batched.
`scan_keys` is re-exported here.

Range images use the model's depth limits so the network sees the normalisation it was trained
with. Errors in geometry planning raise `GeometryError` (a ValueError with a one-line hint).

A scan is refused, with `EmptyScanError` (a ValueError), when fewer than `MIN_KNOWN_FRACTION` of
the pixels of the rows the model is given (its sparse image) hold a return: e.g. a thinned scan
whose points all lie on generated rows, or a file of ten points. Upsampling it would invent the
scene rather than fill in the rows between measured beams.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import jax.numpy as jnp
import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.diffusion.keys import scan_keys
from lidarup_jax.diffusion.sampling import upsample_samples
from lidarup_jax.diffusion.summary import summarize_samples
from lidarup_jax.geometry.projection import (
    elevation_table_deg,
    pixel_indices,
    ray_angles,
    row_edges_deg,
    row_is_kept,
    scan_to_image,
    thin_rows,
)
from lidarup_jax.geometry.sensors import get_sensor, sparse_sensor
from lidarup_jax.diffusion.validity import READINGS
from lidarup_jax.regression import RegressionSettings, is_regression_model, predict

__all__ = [
    "GeometryError",
    "EmptyScanError",
    "MIN_KNOWN_FRACTION",
    "check_known_rows",
    "Geometry",
    "Prepared",
    "UpsampledCloud",
    "dense_elevations_deg",
    "dense_sensor",
    "plan_geometry",
    "model_coords",
    "prepare_model",
    "prepare_scan",
    "scan_to_image_with_rows",
    "aggregate_samples",
    "pixel_centre_directions",
    "generated_points",
    "describe_table",
    "scan_keys",
    "upsample_clouds",
    "upsample_points",
]


class GeometryError(ValueError):
    """The scans' sensor and ratio do not fit the model's image (one line, with a hint)."""


class EmptyScanError(ValueError):
    """A scan with too few returns on the rows the model is given to be upsampled (`check_known_rows`)."""


# The smallest share of the sparse image's pixels (the rows the model is given: the sensor's own
# beams in sparse mode, rows 0, r, 2r, ... in thin mode) that must hold a return for a scan to be
# upsampled. The real scans of tests/fixtures/lidar hold 34-89 % (64- and 1024-column models), a
# scan cropped to a camera's field of view about a fifth; below 5 % most of the scene would be
# invented, not interpolated.
MIN_KNOWN_FRACTION = 0.05


# --------------------------------------------------------------------------------------------
# Geometry: which grid the input is projected onto, which grid the model fills
# --------------------------------------------------------------------------------------------


def dense_elevations_deg(beams_deg, ratio: int) -> np.ndarray:
    """(H*r,) elevation table [deg] of a grid with r rows per real beam, top first.

    Row k*r is beam k exactly; rows k*r + j (0 < j < r) lie at beam_k + j/r (beam_{k+1} - beam_k);
    after the last beam the last spacing is continued. Needs >= 2 strictly decreasing beams.
    """
    beams = np.asarray(beams_deg, dtype=np.float64)
    r = int(ratio)
    if beams.ndim != 1 or beams.size < 2:
        raise ValueError("dense_elevations_deg: need a table of at least 2 beams")
    if not np.all(np.diff(beams) < 0):
        raise ValueError("dense_elevations_deg: beams must be strictly decreasing (top first)")
    steps = np.append(np.diff(beams), beams[-1] - beams[-2])  # spacing below each beam (negative)
    frac = np.arange(r, dtype=np.float64) / r
    return (beams[:, None] + frac[None, :] * steps[:, None]).reshape(-1)


def dense_sensor(sensor, ratio: int):
    """The Sensor whose grid has ``ratio`` rows per beam of ``sensor`` (row k*r = beam k).

    A linear table stays linear (height * r, same span: row k*r has beam k's angle); a per-beam
    table gets `dense_elevations_deg`. Width, range limits and origin are unchanged. This is the
    inverse of `lidarup_jax.geometry.sensors.sparse_sensor`: ``sparse_sensor(dense_sensor(s, r), r)`` has
    the beams of ``s``.
    """
    sensor = get_sensor(sensor)
    r = positive_int(ratio, "ratio", where="dense_sensor")
    if r == 1:
        return sensor
    if sensor.beam_azimuths_deg is not None:
        raise ValueError(f"sensor {sensor.name!r}: per-beam azimuth offsets cannot be interpolated for a dense grid")
    spec = sensor.image_spec
    if spec.beam_elevations_deg is None:
        new = dataclasses.replace(spec, height=spec.height * r)
    else:
        table = dense_elevations_deg(spec.beam_elevations_deg, r)
        half = 0.5 * (table[-2] - table[-1])
        new = dataclasses.replace(
            spec,
            height=int(table.size),
            beam_elevations_deg=tuple(float(e) for e in table),
            elevation_top_deg=float(max(spec.elevation_top_deg, table[0] + 1e-9)),
            elevation_bottom_deg=float(min(spec.elevation_bottom_deg, table[-1] - half)),
        )
    out = dataclasses.replace(sensor, name=f"{sensor.name}x{r}", image_spec=new)
    row_edges_deg(out)  # validates the table
    return out


@dataclasses.dataclass(frozen=True)
class Geometry:
    """How scans meet the model.

    Attributes:
      mode: "sparse" or "thin".
      ratio: row factor r.
      input: the Sensor the scan is projected onto for the network's known rows (sparse mode:
        the sensor's own beams; thin mode: the thinned grid, for information).
      dense: the Sensor of the model's H x W image (back-projection of generated rows).
    """

    mode: str
    ratio: int
    input: object
    dense: object

    @property
    def height(self) -> int:
        return self.dense.image_spec.height


def _fit_to_model(sensor, model_spec):
    """The sensor with the model's width and depth limits (its beams unchanged)."""
    spec = dataclasses.replace(
        sensor.image_spec, width=model_spec.width, min_depth=model_spec.min_depth, max_depth=model_spec.max_depth
    )
    return dataclasses.replace(sensor, image_spec=spec)


def plan_geometry(config, sensor, mode: str = "auto", ratio: Optional[int] = None, *,
                  checkpoint_name: str = "the checkpoint") -> Geometry:
    """The grids for ``mode`` and ``ratio`` (see the module docstring).

    ``mode="auto"``: "sparse" when the sensor has fewer beams than the model has rows, "thin"
    when it has as many. ``ratio=None``: sparse -> model rows / beams; thin -> the config's
    ``eval_ratio``. Raises GeometryError (one line, with a hint) when the model's rows do not fit.
    """
    mspec = config.image
    fitted = _fit_to_model(sensor, mspec)
    beams = fitted.image_spec.height
    size = f"{mspec.height}x{mspec.width}"
    if mode == "auto":
        if beams == mspec.height:
            mode = "thin"
        elif beams < mspec.height:
            mode = "sparse"
        else:
            raise GeometryError(
                f"{checkpoint_name} works on {size} range images, fewer rows than {sensor.name}'s {beams} beams; "
                "use a checkpoint trained for this sensor"
            )
    if mode == "sparse":
        if ratio is None:
            if mspec.height % beams or mspec.height == beams:
                raise GeometryError(
                    f"{checkpoint_name} works on {size} range images, which is not a whole multiple of "
                    f"{sensor.name}'s {beams} beams; use a checkpoint with k x {beams} rows"
                    + ("; to test the model on these dense scans use --mode thin" if mspec.height == beams else "")
                )
            ratio = mspec.height // beams
        try:
            dense = dense_sensor(fitted, ratio)
        except ValueError as exc:
            raise GeometryError(str(exc)) from None
        if dense.image_spec.height != mspec.height:
            hint = ""
            if mspec.height % beams == 0 and mspec.height // beams >= 2:
                hint = f"; use --ratio {mspec.height // beams}"
            elif beams == mspec.height:
                hint = "; the scans already have the model's row count: to test the model on them use --mode thin"
            raise GeometryError(
                f"{checkpoint_name} works on {size} range images, but {sensor.name} ({beams} beams) at --ratio {ratio} "
                f"gives a {beams * ratio}-row dense image{hint}"
            )
        return Geometry("sparse", ratio, fitted, dense)
    if mode == "thin":
        if beams != mspec.height:
            hint = f"; for a real {beams}-beam sensor use --mode sparse --ratio {mspec.height // beams}" if (
                mspec.height % beams == 0 and mspec.height > beams) else ""
            raise GeometryError(
                f"{checkpoint_name} works on {size} range images, but --mode thin keeps {sensor.name}'s own {beams} rows{hint}"
            )
        ratio = int(config.eval_ratio) if ratio is None else ratio
        return Geometry("thin", ratio, sparse_sensor(fitted, ratio), fitted)
    raise GeometryError(f"unknown --mode {mode!r}; known: auto, sparse, thin")


def model_coords(params, dense):
    """(coords, replaced): the checkpoint's table when ``dense`` is the grid the model was trained
    on (same size and elevation table), else ``ray_angles(dense)`` (H, W, 2) radians."""
    mspec = params.config.image
    dspec = dense.image_spec
    same = (
        (mspec.height, mspec.width) == (dspec.height, dspec.width)
        and dense.beam_azimuths_deg is None
        and np.allclose(elevation_table_deg(mspec), elevation_table_deg(dspec), rtol=0.0, atol=1e-6)
    )
    if same:
        return params.coords, False
    return jnp.asarray(ray_angles(dense), jnp.float32), True


def describe_table(spec) -> str:
    e = elevation_table_deg(spec)
    kind = "linear" if spec.beam_elevations_deg is None else "per-beam"
    return f"{e[0]:+.2f}..{e[-1]:+.2f} deg {kind}"


# --------------------------------------------------------------------------------------------
# Per-scan numerics (numpy)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Prepared:
    sparse: np.ndarray  # (H/r, W, 2) normalised known rows
    kept: np.ndarray  # (M, 4) original points written to the output
    truth: Optional[np.ndarray]  # (H, W, 2) dense image of the scan itself (thin mode)


def scan_to_image_with_rows(points, sensor, rows) -> np.ndarray:
    """(H, W, 2) normalised image of a scan whose beam row per point is given (e.g. a ring field):
    `lidarup_jax.geometry.projection.scan_to_image` with ``rows``; ``rows``: (N,) integers in [0, H)."""
    return scan_to_image(points, sensor, rows=rows)


def prepare_scan(points: np.ndarray, geom: Geometry, rows=None) -> Prepared:
    """Sparse image and the original points that go to the output.

    sparse mode: the scan on its own beams; every input point is kept.
    thin mode: the scan's dense image, rows 0, r, 2r, ... as the sparse image; the points whose
    pixel is on a kept row are kept (points outside the image's range or elevation are dropped).

    ``rows``: optional (N,) beam row of every point (0 = top beam) on the grid the scan is
    projected onto (sparse: the sensor's H_s beams; thin: the dense H rows), e.g. from a ring
    field (`scan_to_image_with_rows`); default (None): the row from each point's elevation.
    """
    if geom.mode == "sparse":
        img = scan_to_image(points, geom.input, rows=rows)
        return Prepared(img, np.asarray(points, np.float32), None)
    truth = scan_to_image(points, geom.dense, rows=rows)
    prow, _, keep = pixel_indices(points, geom.dense, rows=rows)
    kept = points[keep & row_is_kept(prow, geom.ratio)]
    return Prepared(thin_rows(truth, geom.ratio), np.asarray(kept, np.float32), truth)


def check_known_rows(prep: Prepared, geom: Geometry, min_fraction: float = MIN_KNOWN_FRACTION) -> None:
    """Raise `EmptyScanError` (one line) when fewer than ``min_fraction`` of the pixels of the
    (H/r, W, 2) sparse image ``prep.sparse`` hold a return (depth channel > -1): the rule of
    `MIN_KNOWN_FRACTION`; ``min_fraction=0`` accepts every scan."""
    min_fraction = float(min_fraction)
    if not 0.0 <= min_fraction <= 1.0:
        raise ValueError(f"min_known_fraction must lie in [0, 1], got {min_fraction}")
    sparse = np.asarray(prep.sparse)
    total = int(np.prod(sparse.shape[:-1]))
    known = int(np.count_nonzero(sparse[..., 0] > -1.0))
    if min_fraction == 0.0 or (known > 0 and known >= min_fraction * total):
        return
    r = geom.ratio
    rows = f"the kept rows 0, {r}, {2 * r}, ..." if geom.mode == "thin" else "the sensor's beams"
    raise EmptyScanError(
        f"only {known:,} of the {total:,} pixels on {rows} hold a return ({known / max(total, 1):.1%}, at least "
        f"{min_fraction:.0%} needed): too few points to upsample without inventing the scene"
    )


def aggregate_samples(samples: np.ndarray, spec):
    """K samples (K, H, W, 2) -> depth, reflectance, valid, depth std (each (H, W)).

    A pixel is valid when more than half of the samples return a point there; its depth [m] and
    reflectance are the means over those samples and ``std`` their depth standard deviation [m]
    (0 for K = 1): `lidarup_jax.diffusion.summary.summarize_samples` with ``rule="majority"``.
    """
    out = summarize_samples(samples, spec, rule="majority")
    return out["depth_m"], out["reflectance"], out["valid"], out["depth_std_m"]


def pixel_centre_directions(sensor) -> np.ndarray:
    """(H, W, 3) float64 unit ray directions through the centre of every pixel cell.

    Rows: a per-beam table's beam angle (the centre of its cell), or the middle of a linear
    table's row; columns: the middle of each column, 180 - 360 (j + 1/2) / W degrees. (The ray
    angle table `ray_angles` uses cell *edges*, R2DM's convention; points placed there land on
    the edge and re-project into a neighbouring pixel about half of the time.)
    """
    spec = sensor.image_spec
    if spec.beam_elevations_deg is not None:
        elev = np.asarray(spec.beam_elevations_deg, np.float64)
    else:
        edges = row_edges_deg(spec)
        elev = 0.5 * (edges[:-1] + edges[1:])
    azim = 180.0 - 360.0 * (np.arange(spec.width, dtype=np.float64) + 0.5) / spec.width
    e = np.deg2rad(elev)[:, None]
    a = np.deg2rad(azim)[None, :]
    offsets = getattr(sensor, "beam_azimuths_deg", None)
    if offsets is not None:
        a = a + np.deg2rad(np.asarray(offsets, np.float64))[:, None]
    e, a = np.broadcast_arrays(e, a)
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)


def generated_points(depth, refl, valid, std, geom: Geometry):
    """Points of the generated rows (row % r != 0): (G, 4) float32 and their depth std (G,) [m].

    Each generated pixel becomes ``origin + depth * direction`` through the centre of its pixel
    (`pixel_centre_directions`), so the cloud re-projects onto the same grid pixel for pixel.
    """
    spec = geom.dense.image_spec
    gen = valid & ~row_is_kept(spec.height, geom.ratio)[:, None]
    dirs = pixel_centre_directions(geom.dense)[gen]
    origin = np.asarray(getattr(geom.dense, "origin_m", (0.0, 0.0, 0.0)), np.float64)
    xyz = origin + depth[gen].astype(np.float64)[:, None] * dirs
    pts = np.concatenate([xyz, np.clip(refl[gen], 0.0, 1.0)[:, None]], axis=1).astype(np.float32)
    return pts, std[gen].astype(np.float32)


# --------------------------------------------------------------------------------------------
# Point clouds in, point clouds out
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class UpsampledCloud:
    """One upsampled scan.

    Attributes:
      points: (M, 4) float32 x, y, z [m], reflectance in [0, 1]: the kept input points (all of
        them in sparse mode, those on kept rows in thin mode), then the generated ones.
      generated: (M,) bool, True for generated points.
      uncertainty: (M,) float32 depth standard deviation [m] over the samples (0 for input
        points, and for every point with one sample).
      num_input: number of points in the input scan.
      prepared: the scan's sparse image (and, in thin mode, its own dense image).
      depth_m, reflectance, valid, depth_std_m: (H, W) the aggregated dense image
        (`aggregate_samples`).
    """

    points: np.ndarray
    generated: np.ndarray
    uncertainty: np.ndarray
    num_input: int
    prepared: Prepared
    depth_m: np.ndarray
    reflectance: np.ndarray
    valid: np.ndarray
    depth_std_m: np.ndarray

    @property
    def num_generated(self) -> int:
        return int(np.count_nonzero(self.generated))


def prepare_model(params, geom: Geometry):
    """(params with the ray-angle table of ``geom.dense``, replaced) — see `model_coords`."""
    coords, replaced = model_coords(params, geom.dense)
    return params.replace(coords=coords), replaced


def _finish_cloud(prep: Prepared, num_input: int, samples: np.ndarray, geom: Geometry) -> UpsampledCloud:
    depth, refl, valid, std = aggregate_samples(samples, geom.dense.image_spec)
    gen, unc = generated_points(depth, refl, valid, std, geom)
    n_kept = prep.kept.shape[0]
    return UpsampledCloud(
        points=np.concatenate([prep.kept, gen], axis=0),
        generated=np.concatenate([np.zeros(n_kept, bool), np.ones(gen.shape[0], bool)]),
        uncertainty=np.concatenate([np.zeros(n_kept, np.float32), unc]),
        num_input=int(num_input),
        prepared=prep,
        depth_m=depth,
        reflectance=refl,
        valid=valid,
        depth_std_m=std,
    )


def upsample_clouds(params, clouds: Sequence[np.ndarray], geom: Geometry, *, steps: int = 8, samples: int = 1,
                    keys=None, pad_to: Optional[int] = None, rows=None,
                    min_known_fraction: float = MIN_KNOWN_FRACTION, reading: str = "drop") -> list[UpsampledCloud]:
    """Upsample several scans in one batched sampler call.

    Args:
      params: model bundle whose ray-angle table fits ``geom`` (`prepare_model`).
      clouds: B point arrays (N_b, >=4) float32 x, y, z, reflectance.
      geom: from `plan_geometry`.
      steps: reverse diffusion steps; samples: K >= 1 samples per scan (their mean is the
        result, their depth spread the uncertainty).
      keys: (B,) per-scan keys (`scan_keys`; default: scans 0..B-1 of key 0).
      pad_to: repeat the last scan up to this batch size, so that every call of a run has one
        shape and compiles once (the padding's results are dropped).
      rows: optional B per-point beam rows ((N_b,) ints, or None for a scan), see `prepare_scan`.
      min_known_fraction: refuse a scan whose sparse image has fewer returns than this share of
        its pixels (`check_known_rows`, default `MIN_KNOWN_FRACTION`; 0 accepts every scan).
      reading: "drop" (default: no point where the model expects no return, the sensor's look)
        or "keep" (every generated surface, a dense cloud) for a model that says where the sensor
        returns nothing (the regression model, a diffusion model with a validity channel).
    Returns:
      B `UpsampledCloud`s. Raises ValueError for bad points (shape, NaN/inf, range) and
      `EmptyScanError` (naming the scan's position in ``clouds``) for a scan with too few returns.
    """
    if not clouds:
        raise ValueError("upsample_clouds: no scans")
    samples = positive_int(samples, "samples", where="upsample_clouds")
    if rows is None:
        rows = [None] * len(clouds)
    if len(rows) != len(clouds):
        raise ValueError(f"upsample_clouds: rows for {len(rows)} scans, got {len(clouds)} scans")
    regression = is_regression_model(params)
    if regression and samples > 1:
        raise ValueError("upsample_clouds: the regression model is deterministic (one pass); use samples=1")
    preps = [prepare_scan(np.asarray(c), geom, r) for c, r in zip(clouds, rows)]
    b = len(preps)
    for i, prep in enumerate(preps):
        try:
            check_known_rows(prep, geom, min_known_fraction)
        except EmptyScanError as exc:
            raise EmptyScanError(f"scan {i} of {b}: {exc}" if b > 1 else str(exc)) from None
    if keys is None:
        keys = scan_keys(None, range(b))
    if getattr(keys, "ndim", 0) != 1 or keys.shape[0] != b:
        raise ValueError(f"upsample_clouds: need one key per scan ({b}), got {getattr(keys, 'shape', None)}")
    x = np.stack([p.sparse for p in preps])
    if pad_to is not None and pad_to > b:
        x = np.concatenate([x, np.repeat(x[-1:], pad_to - b, axis=0)])
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad_to - b, axis=0)])
    if regression:
        out = regression_samples(params, x, geom.ratio, reading)
    else:
        out = np.asarray(upsample_samples(params, x, steps=steps, num_samples=samples, key=keys, ratio=geom.ratio,
                                          reading=reading))  # fmt: skip
    return [_finish_cloud(p, np.asarray(c).shape[0], out[:, i], geom) for i, (p, c) in enumerate(zip(preps, clouds))]


def regression_samples(params, sparse: np.ndarray, ratio: int, reading: str = "drop") -> np.ndarray:
    """(1, B, H, W, 2): the one-pass regression model's prediction from (B, H/r, W, 2) sparse
    rows (placed at rows 0, r, 2r, ...; "no return" where its validity probability is < 0.5,
    or never for ``reading="keep"``), laid out as one sample of the batch (`upsample_samples`'
    (K, B, ...) order)."""
    if reading not in READINGS:
        raise ValueError(f"unknown reading {reading!r}; known: {READINGS}")
    settings = RegressionSettings(ratio=int(ratio), drop_threshold=0.0 if reading == "keep" else 0.5)
    return np.asarray(predict(params, sparse, ratio, settings=settings))[None]


def upsample_points(params, points, *, sensor, ratio: Optional[int] = None, steps: int = 8, samples: int = 1,
                    key=None, mode: str = "auto", index: int = 0,
                    min_known_fraction: float = MIN_KNOWN_FRACTION, reading: str = "drop") -> UpsampledCloud:
    """Upsample one point cloud.

    Args:
      params: model bundle (`restore_params`).
      points: (N, >=4) float32 x, y, z [m], reflectance in [0, 1].
      sensor: a `lidarup_jax.geometry.sensors.Sensor` or preset name ("hdl64e", "hdl32e", "vlp16", ...).
      ratio, mode: see `plan_geometry` and the module docstring.
      steps: reverse steps; samples: K samples (mean + depth spread).
      key: PRNG key of the run (default key 0); index: this scan's index in the run, so that
        scan ``index`` gets the same result here as in a batched run (`scan_keys`).
      min_known_fraction, reading: see `upsample_clouds` (defaults `MIN_KNOWN_FRACTION`, "drop").
    Returns:
      An `UpsampledCloud`. Raises GeometryError when the sensor does not fit the model,
      `EmptyScanError` when too few of the points lie on the rows the model is given
      (`check_known_rows`), and ValueError for other bad points.
    """
    geom = plan_geometry(params.config, get_sensor(sensor), mode, ratio)
    params, _ = prepare_model(params, geom)
    keys = scan_keys(key, [index])  # key None: the default key 0
    return upsample_clouds(params, [points], geom, steps=steps, samples=samples, keys=keys,
                           min_known_fraction=min_known_fraction, reading=reading)[0]
