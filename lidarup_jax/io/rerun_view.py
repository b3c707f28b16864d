"""An interactive 3D view of scans and their upsampled versions, as a Rerun recording.

    lidarup show --rerun scan.ply dense.ply -o view.rrd      # then: rerun view.rrd
    lidarup show --rerun scans/ dense/                        # opens the Rerun viewer

    from lidarup_jax.io.rerun_view import ViewFrame, record
    record([ViewFrame(index=0, input_points=scan, output_points=cloud.points,
                      generated=cloud.generated, uncertainty=cloud.uncertainty)],
           "view.rrd", sensor="hdl32e", ratio=2)

Every frame is one step of the ``scan`` timeline (and, when it has a time stamp, of the
``capture_time`` timeline), so the user scrubs through a sequence. Entities:

* ``world/input``: the input scan, grey by reflectance;
* ``world/output/measured`` (blue by reflectance) and ``world/output/generated`` (orange): the
  upsampled scan's original and generated points;
* ``world/uncertainty``: the generated points coloured by their depth uncertainty (viridis,
  0 .. the 95th percentile of the recording, metres), when the output carries it;
* ``range/input`` and ``range/output``: the two range images (depth [m], `DepthImage`), on the
  sensor's grid and on the dense grid with ``ratio`` rows per beam, shown as 2D views beside the
  3D one (the recording's default blueprint).

Needs the optional package ``rerun-sdk``: ``pip install "lidarup-jax[rerun]"`` (`RerunError`
names the command when it is missing). The command ``lidarup show --rerun`` is
`lidarup_jax.apps.show.show_rerun`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lidarup_jax.evaluation.viz import compose_dense_image
from lidarup_jax.geometry.projection import denormalize
from lidarup_jax.geometry.sensors import get_sensor

__all__ = ["RerunError", "ViewFrame", "PIP_HINT", "ENTITIES", "record", "log_frames"]

PIP_HINT = 'pip install "lidarup-jax[rerun]"'
ENTITIES = ("world/input", "world/output/measured", "world/output/generated", "world/uncertainty",
            "range/input", "range/output")
_GENERATED_RGB = np.array([255, 140, 0], np.uint8)


class RerunError(ValueError):
    """The view cannot be recorded (one line)."""


@dataclasses.dataclass(frozen=True)
class ViewFrame:
    """One step of the view.

    Attributes:
      index: position on the ``scan`` timeline.
      input_points: (N, 4) x, y, z [m], reflectance [0, 1], or None.
      output_points: (M, 4) upsampled scan, or None.
      generated: (M,) bool, True for generated output points (None: all measured).
      uncertainty: (M,) depth standard deviation [m] (None: not drawn).
      timestamp: capture time [s since the epoch], or None.
      label: text shown in the viewer (e.g. the file names).
    """

    index: int
    input_points: Optional[np.ndarray] = None
    output_points: Optional[np.ndarray] = None
    generated: Optional[np.ndarray] = None
    uncertainty: Optional[np.ndarray] = None
    timestamp: Optional[float] = None
    label: str = ""


def _rr():
    try:
        import rerun as rr
    except ImportError:
        raise RerunError(f"the Rerun view needs the optional package 'rerun-sdk': {PIP_HINT}") from None
    return rr


def _grey(refl, base=(1.0, 1.0, 1.0)) -> np.ndarray:
    level = 0.35 + 0.65 * np.clip(np.asarray(refl, np.float64), 0.0, 1.0)
    return (np.clip(level[:, None] * np.asarray(base)[None], 0.0, 1.0) * 255).astype(np.uint8)


def _viridis(values, top: float) -> np.ndarray:
    from matplotlib import colormaps

    t = np.clip(np.asarray(values, np.float64) / max(top, 1e-6), 0.0, 1.0)
    return (colormaps["viridis"](t)[:, :3] * 255).astype(np.uint8)


def _depth(points, sensor, generated=None, ratio: int = 1) -> np.ndarray:
    img = compose_dense_image(np.asarray(points, np.float32), generated, sensor, ratio)
    depth, _, valid = denormalize(img, sensor)
    return np.where(np.asarray(valid), np.asarray(depth), 0.0).astype(np.float32)


def log_frames(rec, frames: Sequence[ViewFrame], *, sensor="hdl64e", ratio: int = 1) -> None:
    """Log ``frames`` to the Rerun recording stream ``rec`` (see the module docstring)."""
    rr = _rr()
    sensor = get_sensor(sensor)
    ratio = int(ratio)
    uncs = [np.asarray(f.uncertainty)[np.asarray(f.generated, bool)] for f in frames
            if f.uncertainty is not None and f.generated is not None]
    uncs = [u for u in uncs if u.size]
    top = float(np.percentile(np.concatenate(uncs), 95)) if uncs else 1.0
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for f in frames:
        rec.set_time("scan", sequence=int(f.index))
        if f.timestamp is not None and np.isfinite(f.timestamp):
            rec.set_time("capture_time", timestamp=float(f.timestamp))
        if f.label:
            rec.log("label", rr.TextLog(f.label))
        if f.input_points is not None:
            p = np.asarray(f.input_points, np.float32)
            rec.log("world/input", rr.Points3D(p[:, :3], colors=_grey(p[:, 3]), radii=0.02))
            rec.log("range/input", rr.DepthImage(_depth(p, sensor), meter=1.0, colormap="turbo"))
        if f.output_points is not None:
            p = np.asarray(f.output_points, np.float32)
            gen = np.zeros(p.shape[0], bool) if f.generated is None else np.asarray(f.generated, bool)
            rec.log("world/output/measured", rr.Points3D(p[~gen, :3], colors=_grey(p[~gen, 3], (0.55, 0.75, 1.0)),
                                                         radii=0.02))
            rec.log("world/output/generated", rr.Points3D(p[gen, :3], colors=np.broadcast_to(_GENERATED_RGB, (
                int(gen.sum()), 3)), radii=0.02))
            if f.uncertainty is not None:
                u = np.asarray(f.uncertainty, np.float32)[gen]
                rec.log("world/uncertainty", rr.Points3D(p[gen, :3], colors=_viridis(u, top), radii=0.03))
            rec.log("range/output", rr.DepthImage(_depth(p, sensor, gen if f.generated is not None else None, ratio),
                                                  meter=1.0, colormap="turbo"))


def _blueprint(rr):
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="3D: input, output, generated (orange)"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="range/input", name="range image: input"),
                rrb.Spatial2DView(origin="range/output", name="range image: output"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def record(frames: Sequence[ViewFrame], path=None, *, sensor="hdl64e", ratio: int = 1,
           application_id: str = "lidarup") -> Optional[Path]:
    """Record ``frames`` to ``path`` (.rrd, written atomically), or, with ``path=None``, spawn
    the Rerun viewer and stream them to it. Returns the path written (None when spawned)."""
    rr = _rr()
    if not frames:
        raise RerunError("nothing to show")
    rec = rr.RecordingStream(application_id)
    if path is None:
        rec.spawn(default_blueprint=_blueprint(rr))
        log_frames(rec, frames, sensor=sensor, ratio=ratio)
        rec.flush()
        return None
    path = Path(path)
    if not path.parent.is_dir():
        raise RerunError(f"{path}: folder {path.parent} does not exist")
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        rec.save(str(tmp), default_blueprint=_blueprint(rr))
        log_frames(rec, frames, sensor=sensor, ratio=ratio)
        rec.flush()
        rec.disconnect()
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
