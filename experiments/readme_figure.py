"""The README's first picture: a real held-out scan thinned to 16 beams, upsampled by the shipped
model, next to the real 64-beam scan.

    python -m experiments.readme_figure                        # writes docs/figures/readme_scan.png

The scan is SemanticKITTI 000720 (``tests/fixtures/lidar/semantickitti_hdl64e/000720.bin``), a
``val`` scan of the scene split (``lidarup_jax/data/kitti_split.tsv``): no model was trained on
it. Rows 0, 4, 8, ... of its 64 x 1024 range image are the input; the shipped diffusion model
(``restore_params(default_checkpoint_path())``) generates the rest with
``upsample(params, sparse, steps=N)`` at the model's own step count N (seed 0, deterministic). Top: bird's-eye views of input,
output and truth; below: their depth images. The title carries the depth MAE of the generated
rows where the truth has a return (the ``masked`` protocol of ``docs/evaluation.md``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import lidarup_jax as lj
from lidarup_jax.data.formats import read_points
from lidarup_jax.evaluation import viz
from lidarup_jax.geometry.projection import denormalize, image_to_points

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SCAN = REPO / "tests/fixtures/lidar/semantickitti_hdl64e/000720.bin"
DEFAULT_OUT = REPO / "docs/figures/readme_scan.png"
RATIO = 4


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.readme_figure", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    p.add_argument("--scan", default=str(DEFAULT_SCAN), help="a dense 64-beam KITTI .bin scan (not a train scan)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="PNG to write")
    p.add_argument("--steps", type=int, default=None, help="reverse diffusion steps (default: the model's own, its sample_steps)")
    p.add_argument("--extent", type=float, default=32.0, help="bird's-eye half-width [m]")
    return p


def _sparse_on_dense_grid(dense: np.ndarray, ratio: int) -> np.ndarray:
    """The input drawn on the dense grid: rows 0, r, 2r, ... kept, the others empty (-1)."""
    out = np.full_like(dense, -1.0)
    out[::ratio] = dense[::ratio]
    return out


def _depth_strips(fig, images: dict, spec) -> None:
    """One depth image per entry (log colour scale in metres, no return = black), stacked."""
    mpl = viz._mpl()
    norm = mpl.colors.LogNorm(vmin=max(spec.min_depth, 2.0), vmax=spec.max_depth)
    cmap = mpl.colormaps[viz.DEPTH_CMAP].with_extremes(bad=viz.INVALID_COLOR)
    axes = fig.subplots(len(images), 1, squeeze=False)[:, 0]
    im = None
    for ax, (name, img) in zip(axes, images.items()):
        depth, _, valid = (np.asarray(a) for a in denormalize(img, spec))
        im = ax.imshow(np.ma.masked_array(depth, ~valid), cmap=cmap, norm=norm, aspect="auto", interpolation="nearest")
        ax.set_title(f"{name}: depth image ({int(valid.sum()):,} returns)", fontsize=9, loc="left")
        viz._azimuth_ticks(ax, depth.shape[1])
        ax.set_yticks([])
        ax.tick_params(labelsize=7)
    cb = fig.colorbar(im, ax=list(axes), fraction=0.02, pad=0.01)
    ticks = [2, 5, 10, 20, 50]
    cb.ax.yaxis.set_minor_locator(mpl.ticker.NullLocator())
    cb.set_ticks(ticks)
    cb.set_ticklabels([str(t) for t in ticks])
    cb.set_label("depth [m]", fontsize=8)
    cb.ax.tick_params(labelsize=7)


def make_figure(scan: Path, steps: int | None = None, extent: float = 32.0):
    """(Figure, masked depth MAE [m] of the generated rows) for one dense scan; ``steps`` None:
    the shipped model's own step count."""
    params = lj.restore_params(lj.default_checkpoint_path())
    steps = int(params.config.sample_steps) if steps is None else steps
    spec = params.config.image
    truth = lj.scan_to_image(read_points(scan), spec)  # (64, 1024, 2)
    sparse = truth[::RATIO]  # a 16-beam scan
    dense = np.asarray(lj.upsample(params, sparse, steps=steps))
    depth_t, _, valid_t = (np.asarray(a) for a in denormalize(truth, spec))
    depth_o, _, _ = (np.asarray(a) for a in denormalize(dense, spec))
    gen = (np.arange(truth.shape[0]) % RATIO != 0)[:, None] & valid_t
    mae = float(np.abs(depth_o - depth_t)[gen].mean())
    images = {"input, 16 beams": _sparse_on_dense_grid(truth, RATIO), f"ours, 64 beams ({steps} step{'s' if steps != 1 else ''})": dense,
              "truth, 64 beams": truth}  # fmt: skip
    points = {name: image_to_points(img, spec) for name, img in images.items()}
    fig = viz._mpl().Figure(figsize=(15.0, 10.0), layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=[5.4, 4.2])
    viz.bev_panel(points, extent=extent, point_size=1.2, fig=top)
    _depth_strips(bottom, images, spec)
    fig.suptitle(f"{scan.name} (a held-out real KITTI scan): 16 -> 64 beams with the shipped diffusion model; "
                 f"depth MAE of the generated rows {mae:.2f} m", fontsize=11)  # fmt: skip
    return fig, mae


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, mae = make_figure(Path(args.scan), steps=args.steps, extent=args.extent)
    viz.save_figure(fig, out, dpi=80, palette=True)
    print(f"wrote {out} (masked depth MAE {mae:.3f} m, {time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
