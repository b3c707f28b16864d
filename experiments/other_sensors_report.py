"""Figures and markdown of `experiments.other_sensors`: one PNG per sensor (`case_figure`: range
images, a zoom straight ahead, bird's-eye and side views, per-row plots) and ``OUT.md``
(`write_markdown`: how it was made, one paragraph per sensor from its numbers, tables, the scans
not used). Everything here reads the result dicts of `other_sensors.run_sparse_case` /
`run_thinned_case`; nothing is computed that the markdown does not show.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from experiments.row_statistics import BRACKET_TOL, empty_rows, fill_image, image_parts
from lidarup_jax.evaluation import viz
from lidarup_jax.geometry.projection import normalize, row_is_kept
from lidarup_jax.io.fileio import atomic_write

__all__ = ["case_figure", "write_markdown", "format_number"]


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
        label = f"{name}" + (f" ({res['steps']} step{'s' if res['steps'] != 1 else ''})" if name == "diffusion" else " (one pass)")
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
    parts = {"fill": image_parts(fill_image(next(iter(clouds.values())).prepared.sparse, geom.ratio, spec), spec)}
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


def format_number(v, fmt="{:.2f}") -> str:
    """`v` formatted with `fmt`, or "–" for None / NaN / inf."""
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _summary_table(scan: dict) -> list[str]:
    lines = ["| rows | return fraction | median depth [m] | p90 depth [m] | mean refl. | step to real neighbours [m] | real-real step [m] | step ratio | outside bracket |",
             "|---|--:|--:|--:|--:|--:|--:|--:|--:|"]  # fmt: skip
    s = scan["summary"]
    first = next(iter(s.values()))
    real = first["real"]
    lines.append(f"| real rows | {format_number(real['return_fraction'], '{:.3f}')} | {format_number(real['median_depth_m'])} | {format_number(real['p90_depth_m'])} | "
                 f"{format_number(real['mean_reflectance'], '{:.3f}')} | | {format_number(first['steps']['real_step_m'], '{:.3f}')} | | |")
    for name, sm in s.items():
        g, st = sm["generated"], sm["steps"]
        label = "truth (thinned-out beams)" if name == "truth" else f"{name}: generated rows"
        lines.append(f"| {label} | {format_number(g['return_fraction'], '{:.3f}')} | {format_number(g['median_depth_m'])} | {format_number(g['p90_depth_m'])} | "
                     f"{format_number(g['mean_reflectance'], '{:.3f}')} | {format_number(st['gen_step_m'], '{:.3f}')} | | {format_number(st['step_ratio'])} | "
                     f"{format_number(100 * st['outside_fraction'], '{:.1f} %')} |")
    for name, sm in s.items():
        e = sm["extrapolated"]
        if math.isfinite(e["return_fraction"]) and name != "truth":
            lines.append(f"| {name}: extrapolated row(s) below the lowest beam | {format_number(e['return_fraction'], '{:.3f}')} | "
                         f"{format_number(e['median_depth_m'])} | {format_number(e['p90_depth_m'])} | {format_number(e['mean_reflectance'], '{:.3f}')} | | | | |")
    return lines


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
    for m in res["clouds"]:  # the models run, in their order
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
                   steps: int, seed: int, batch: int) -> Path:
    """``OUT.md``: how it was made, per sensor a paragraph, tables and the figure, then the skipped scans."""
    rel = Path(fig_dir.name) if fig_dir.parent == out_md.parent else fig_dir
    lines = [
        "# `lidarup upsample` on other sensors",
        "",
        f"Generated by `{command}` ({total_s:.0f} s on this machine); every number below comes from it. Each "
        f"real 32-beam scan was upsampled as `lidarup upsample --sensor S FILES` does it (sparse mode, seed {seed}, "
        f"batch {batch}; the same library calls, checked against the command itself below), once with "
        f"`--model diffusion` ({steps} step{'s' if steps != 1 else ''}) and once with `--model regression`. The Ouster frame has 128 beams, "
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
            lines += ["Check, the first file through the `lidarup upsample` command itself (`--format npz`): "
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
                lines.append(f"| {k} | {v['masked']:.3f} | {v['masked'] / res['mae']['fill']['masked']:.2f}× | {format_number(v['both'], '{:.3f}')} | "
                             f"{100 * v['missed']:.1f} % | {100 * v['invented']:.1f} % |")
            lines.append("")
    if skipped:
        lines += ["## Scans not used", "", "| files | why |", "|---|---|"]
        lines += [f"| `{f}` | {why} |" for f, why in skipped] + [""]
    atomic_write(out_md, lambda f: f.write("\n".join(lines).encode()))
    return out_md
