"""Plot diffusion models' one-pass x̂0 error against noise level, beside fill and the regression.

    python -m experiments.noise_levels --data-dir data/real \\
        --model shipped=lidarup_jax/assets/default_model --model x0l1=campaigns/x0l1/best

writes ``docs/noise_levels.md`` (the table) and ``docs/figures/x0_error_vs_noise.png``: masked
depth MAE [m] on the validation part (4×, row offset 0) of prior + x̂0 at each log-SNR λ
(`lidarup_jax.evaluation.noise_levels`), with `fill` (the prior alone, a residual of zero) and
the shipped regression model (one pass, never dropping) as horizontal lines.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from lidarup_jax import regression  # noqa: E402
from lidarup_jax.data.parts import load_part  # noqa: E402
from lidarup_jax.diffusion.prior import column_fill  # noqa: E402
from lidarup_jax.evaluation.noise_levels import masked_depth_mae_m, x0_error_by_noise  # noqa: E402
from lidarup_jax.geometry.projection import denormalize, validity_threshold  # noqa: E402
from lidarup_jax.model.checkpoint import default_checkpoint_path, restore_params  # noqa: E402

LOGSNRS = (-10.0, -5.0, -2.0, 0.0, 2.0, 5.0, 8.0, 12.0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.noise_levels", description=__doc__.split("\n\n")[0])
    p.add_argument("--data-dir", default="data/real", help="the gathered real scans (python -m experiments.gather_real)")
    p.add_argument("--part", default="val", choices=("train", "val"), help="split part scored (never test)")
    p.add_argument("--model", action="append", default=[], metavar="NAME=CHECKPOINT",
                   help="a diffusion model to plot (repeatable); default: the shipped one")  # fmt: skip
    p.add_argument("--out", default="docs/noise_levels.md")
    return p


def _models(specs):
    specs = specs or [f"shipped={default_checkpoint_path()}"]
    out = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep:
            raise ValueError(f"--model {spec!r}: expected NAME=CHECKPOINT")
        out[name] = restore_params(path)
    return out


def fill_anatomy(images, mask, spec) -> dict:
    """Where `fill`'s masked depth error lies (metres, on generated pixels whose truth has a
    return): its mean, the share carried by pixels more than 10 % off and by pixels fill leaves
    empty, and an oracle that picks per pixel the best of fill, the known row above and the one
    below (what choosing the right surface at a depth edge could reach at most)."""
    images, mask = np.asarray(images, np.float32), np.asarray(mask) > 0.5
    thr = validity_threshold(spec)

    def metres(img):  # (..., H, W, 2) -> depth [m], 0 where there is no return
        return denormalize(img, spec)[0]

    fill = np.asarray(column_fill(images, mask.astype(np.float32), spec))
    rows = np.arange(images.shape[1])
    known_rows = np.flatnonzero(~mask[0, :, 0])
    above = known_rows[np.clip(np.searchsorted(known_rows, rows, side="right") - 1, 0, None)]
    below = known_rows[np.clip(np.searchsorted(known_rows, rows), None, len(known_rows) - 1)]
    truth = metres(images)
    counted = mask & (images[..., 0] > thr)
    err = {name: np.abs(metres(img) - truth)[counted] for name, img in
           (("fill", fill), ("above", images[:, above]), ("below", images[:, below]))}  # fmt: skip
    f = err["fill"]
    far = f / np.maximum(truth[counted], 1e-6) > 0.1
    empty = metres(fill)[counted] == 0.0
    return {"fill_m": float(f.mean()), "far_pixels": float(far.mean()), "far_share": float(f[far].sum() / f.sum()),
            "empty_pixels": float(empty.mean()), "empty_share": float(f[empty].sum() / f.sum()),
            "oracle_m": float(np.minimum(f, np.minimum(err["above"], err["below"])).mean())}  # fmt: skip


def measure(models: dict, images, mask) -> dict:
    """{name: {λ: MAE}} for each diffusion model, plus the flat ``fill`` and ``regression``."""
    spec = next(iter(models.values())).config.image
    rows = {name: x0_error_by_noise(p, images, mask, LOGSNRS, jax.random.key(0)) for name, p in models.items()}
    fill = masked_depth_mae_m(column_fill(images, mask, spec), images, mask, spec)
    reg = restore_params(default_checkpoint_path(model="regression"))
    keep = regression.predict_readings(reg, images, mask, (0.0,), regression.RegressionSettings())[0]
    return {"models": rows, "fill": fill, "regression": masked_depth_mae_m(keep, images, mask, spec),
            "anatomy": fill_anatomy(images, mask, spec)}


def write(results: dict, out: Path, part: str, n_scans: int, command: str = "python -m experiments.noise_levels") -> None:
    fig_path = out.parent / "figures" / "x0_error_vs_noise.png"
    fig_path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 3.6), constrained_layout=True)
    for name, errs in results["models"].items():
        ax.plot(list(errs), list(errs.values()), marker="o", label=f"{name}: prior + x̂0")
    ax.axhline(results["fill"], color="k", ls="--", label="fill (residual 0)")
    ax.axhline(results["regression"], color="tab:green", ls=":", label="regression (one pass)")
    ax.set_xlabel("log-SNR λ (right: less noise)")
    ax.set_ylabel(f"masked depth MAE on {part} [m]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.savefig(fig_path, dpi=110)
    plt.close(fig)
    head = "| model | " + " | ".join(f"λ = {lam:g}" for lam in LOGSNRS) + " |"
    lines = ["# x̂0 error against noise level", "",
             f"Made by `{command}`;", f"{part} part ({n_scans} scans), 4×, row offset 0, one network",
             "pass per λ with the generated pixels' residual noised (known rows clean); masked depth MAE [m] of",
             f"prior + x̂0. `fill` (a residual of zero) scores {results['fill']:.3f} m, the shipped regression model",
             f"{results['regression']:.3f} m.", "", f"![x0 error]({fig_path.relative_to(out.parent)})", "",
             head, "|:--|" + "--:|" * len(LOGSNRS)]  # fmt: skip
    for name, errs in results["models"].items():
        lines.append(f"| {name} | " + " | ".join(f"{errs[lam]:.3f}" for lam in LOGSNRS) + " |")
    a = results["anatomy"]
    lines += ["", "## Where fill's error lies", "",
              f"On the same pixels `fill` scores {a['fill_m']:.3f} m. Pixels more than 10 % off (the wrong surface at a",
              f"depth edge) are {a['far_pixels']:.1%} of them and carry {a['far_share']:.0%} of the error; pixels fill leaves",
              f"empty though the truth has a return (no valid known neighbour in the column) are {a['empty_pixels']:.1%}",
              f"and carry {a['empty_share']:.0%}. An oracle that picks per pixel the best of fill, the known row above and",
              f"the one below scores {a['oracle_m']:.3f} m ({a['oracle_m'] / a['fill_m']:.2f}× fill): choosing the right",
              "surface alone cannot reach 0.8× fill; the rest must come from filling the empty pixels and from",
              "surfaces that are neither neighbour."]  # fmt: skip
    out.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        models = _models(args.model)
        spec = next(iter(models.values())).config.image
        images, _ = load_part(args.part, args.data_dir, spec)
        gen_rows = np.arange(images.shape[1]) % 4 != 0
        mask = np.broadcast_to(gen_rows[None, :, None], images.shape[:3]).astype(np.float32)
        results = measure(models, images, mask)
    except ValueError as exc:
        print(f"noise_levels: {exc}", file=sys.stderr)
        return 2
    argv = sys.argv[1:] if argv is None else list(argv)
    command = " ".join(["python -m experiments.noise_levels", *map(shlex.quote, argv)])
    write(results, Path(args.out), args.part, len(images), command)
    print(Path(args.out).read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
