"""``docs/campaign.md`` and its figure from the campaigns' committed curves (``curve.jsonl``).

`write_report(plans, out)` is what ``python -m experiments.campaign report`` calls: one section
per campaign (its plan, its periods, its validation curve as a table) and one figure of masked
and seed depth MAE against CPU hours, every campaign beside the `fill` bar it must beat.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from lidarup_jax.fitting.campaign import campaign_status, read_curve  # noqa: E402

HOW_TO = (
    "A campaign is one training run that outlives a working period: a plan (`campaigns/<name>.json`,",
    "fixed once started) and a work directory (`campaigns/<name>/`) committed to the repository. The",
    "directory holds only the newest training state (weights, EMA, AdamW moments, PRNG key: about 8 MB",
    "for the 0.5 M-weight `tiny` network), the best-on-validation EMA weights (`best/`), the validation",
    "curve (`curve.jsonl`) and one line per working period (`periods.jsonl`); a fresh clone resumes it",
    "exactly. Recipe trials are short campaigns under `campaigns/trials/` (their curves are committed,",
    "their weights are not). A plan's `init_from` (a checkpoint, e.g. `campaigns/<other>/best`) starts",
    "a second phase from another campaign's weights with a schedule of its own; the curve's first row",
    "records which weights (`init_from`, `init_step`).",
    "",
    "```bash",
    "python -m experiments.campaign start  --plan campaigns/<name>.json   # resume in the background (nice 10)",
    "python -m experiments.campaign status --plan campaigns/<name>.json   # step, CPU hours, last and best validation",
    "python -m experiments.campaign stop   --plan campaigns/<name>.json   # SIGTERM: checkpoint, then exit",
    "git add campaigns/<name> && git commit -m 'campaign: <name> at step N'",
    "python -m experiments.campaign report                                # this page",
    "```",
    "",
    "While it trains, `campaigns/<name>/RUNNING.pid` holds the training process's PID (and only then);",
    "a stop hook that finds it sends SIGTERM, waits for the checkpoint and commits the directory. Each",
    "working period: `start` first thing, `stop` and commit at least 20 minutes before the period ends.",
)

_COLUMNS = (("masked_depth_mae_m", "masked MAE [m]"), ("seed_depth_mae_m", "seed MAE [m]"),
            ("masked_chamfer_m", "masked Chamfer [m]"), ("masked_voxel_f1", "masked voxel F1"),
            ("seed_chamfer_m", "seed Chamfer [m]"), ("seed_voxel_f1", "seed voxel F1"))  # fmt: skip


def _fill(curve: list[dict]) -> dict | None:
    return next((r["scores"]["fill"] for r in curve if "fill" in r["scores"]), None)


def curve_table(curve: list[dict]) -> str:
    """Markdown: one row per validation and entry (fill's row first), with ÷ fill on masked MAE."""
    fill = _fill(curve)
    head = "| step | CPU h | entry | " + " | ".join(t for _, t in _COLUMNS) + " | masked ÷ fill |"
    lines = [head, "|--:|--:|:--|" + "--:|" * (len(_COLUMNS) + 1)]
    for row in curve:
        for entry, s in row["scores"].items():
            ratio = s["masked_depth_mae_m"] / fill["masked_depth_mae_m"] if fill else float("nan")
            cells = " | ".join(f"{s[k]:.3f}" for k, _ in _COLUMNS)
            lines.append(f"| {row['step']:,} | {row['cpu_hours']:.2f} | {entry} | {cells} | {ratio:.2f} |")
    return "\n".join(lines)


def start_hours(curve: list[dict], plans) -> float:
    """CPU hours already spent on a second phase's starting weights: the ``cpu_hours`` of the row
    of the campaign it started from (``init_from`` = ``campaigns/<that>/best``) at ``init_step``;
    0 for a campaign that started from random weights (or from weights of no listed campaign)."""
    first = curve[0] if curve else {}
    if not first.get("init_from"):
        return 0.0
    origin = Path(first["init_from"]).parent.name
    for plan in plans:
        if plan.name == origin:
            rows = [r for r in read_curve(plan) if r["step"] == first.get("init_step")]
            return float(rows[0]["cpu_hours"]) if rows else 0.0
    return 0.0


def plot_curves(plans, path: Path) -> Path:
    """Masked and seed depth MAE against CPU hours for each campaign, fill as a dashed line; a
    second phase starts at the CPU hours of the weights it started from (`start_hours`)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    fill = None
    for plan in plans:
        curve = read_curve(plan)
        fill = fill or _fill(curve)
        offset = start_hours(curve, plans)
        rows = [r for r in curve if any(k.startswith("ours") for k in r["scores"])]
        for entry in sorted({k for r in rows for k in r["scores"]}):
            pts = [(offset + r["cpu_hours"], r["scores"][entry]) for r in rows if entry in r["scores"]]
            for ax, key in zip(axes, ("masked_depth_mae_m", "seed_depth_mae_m")):
                ax.plot([p[0] for p in pts], [p[1][key] for p in pts], marker="o", ms=3, label=f"{plan.name} {entry}")
    for ax, key, title in zip(axes, ("masked_depth_mae_m", "seed_depth_mae_m"), ("masked", "seed")):
        if fill:
            ax.axhline(fill[key], color="k", ls="--", lw=1, label="fill")
            ax.axhline(0.8 * fill[key], color="k", ls=":", lw=1, label="0.8 × fill (target)")
        ax.set_xlabel("training CPU hours")
        ax.set_ylabel(f"{title} depth MAE on val [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plan_json(plan) -> str:
    raw = json.loads(Path(plan._path).read_text())
    return json.dumps(raw, indent=1)


def write_report(plans, out: Path) -> Path:
    """Write ``out`` (markdown) and ``<out's folder>/figures/campaign_curves.png``."""
    figure = plot_curves(plans, out.parent / "figures" / "campaign_curves.png")
    parts = ["# Training campaigns", "", *HOW_TO, "",
             "## Validation curves", "",
             "Made by `python -m experiments.campaign report` from each campaign's committed `curve.jsonl`:",
             "validation part of the scene split (6 scans), 4×, row offset 0, 8 DDIM steps, EMA weights; depth",
             "MAE in metres (`masked`: generated pixels whose truth has a return; `seed`: every pixel); Chamfer",
             "in metres and voxel F1 on the generated rows' points (`masked`) or all points (`seed`). CPU hours:",
             "the training process's user + system time, validations included.", "",
             f"![validation curves]({figure.relative_to(out.parent)})", ""]  # fmt: skip
    for plan in plans:
        status = campaign_status(plan)
        parts += [f"## {plan.name}", "", f"Step {status['step']:,}, {status['cpu_hours']:.2f} CPU hours in "
                  f"{len(status['periods'])} period(s).", "", "Plan:", "", "```json", _plan_json(plan), "```", ""]  # fmt: skip
        if status["periods"]:
            parts += ["| period | steps | CPU h (this period) | stopped by | best step (masked MAE) |", "|--:|:--|--:|:--|:--|"]
            for i, p in enumerate(status["periods"], 1):
                best = f"{p['best_step']} ({p['best_score']:.3f} m)" if p.get("best_step") is not None else "–"
                parts.append(f"| {i} | {p['first_step']:,}–{p['last_step']:,} | {p['cpu_s'] / 3600:.2f} | {p['stop']} | {best} |")
            parts.append("")
        parts += [curve_table(read_curve(plan)), ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(parts))
    return out
