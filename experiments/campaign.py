"""Run a training campaign across working periods (`lidarup_jax.fitting.campaign`).

    python -m experiments.campaign start  --plan campaigns/x0l1.json   # resume in the background (niced)
    python -m experiments.campaign status --plan campaigns/x0l1.json   # step, CPU hours, validation
    python -m experiments.campaign stop   --plan campaigns/x0l1.json   # SIGTERM: checkpoint, then exit
    python -m experiments.campaign run    --plan campaigns/x0l1.json   # the same training in the foreground
    python -m experiments.campaign report                              # docs/campaign.md + its figure
    python -m experiments.campaign export --plan campaigns/x0l1v.json --to DIR   # the best weights, to ship

``start`` launches ``run`` as a detached process at nice 10, its output in
``campaigns/<name>/log.txt`` (not committed), and returns once ``RUNNING.pid`` is there. Commit
``campaigns/<name>/`` after ``stop``: that directory is the whole campaign, and a fresh clone
continues from it. ``report`` redraws every campaign's curve (``campaigns/*.json``) from the
committed ``curve.jsonl`` files.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from lidarup_jax.fitting.campaign import (
    PID_FILE,
    CampaignError,
    campaign_status,
    export_best,
    load_plan,
    run_campaign,
    running_pid,
    work_dir,
)

from experiments import campaign_report

START_WAIT_S = 120  # how long `start` waits for the process to write RUNNING.pid (data loading, compile)
STOP_WAIT_S = 300  # how long `stop` waits for the checkpoint after SIGTERM


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=("start", "resume", "run", "status", "stop", "report", "export"),
                   help="resume is start; run trains in the foreground")  # fmt: skip
    p.add_argument("--plan", action="append", default=[], help="campaigns/<name>.json (report: default every campaigns/*.json and campaigns/trials/*.json)")
    p.add_argument("--out", default="docs/campaign.md", help="report: the markdown page (its figure goes to docs/figures/)")
    p.add_argument("--to", default=None, metavar="DIR", help="export: where the best-on-validation model goes "
                   "(e.g. lidarup_jax/assets/default_model to ship it)")  # fmt: skip
    return p


def start(plan, log=print) -> int:
    running = running_pid(plan)
    if running:
        log(f"{plan.name}: already running as PID {running}")
        return 0
    wd = work_dir(plan)
    wd.mkdir(parents=True, exist_ok=True)
    (wd / PID_FILE).unlink(missing_ok=True)  # a stale file of a killed process
    with open(wd / "log.txt", "ab") as out:
        proc = subprocess.Popen(["nice", "-n", "10", sys.executable, "-m", "experiments.campaign", "run", "--plan",
                                 str(plan._path)], stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                cwd=Path(__file__).resolve().parent.parent)  # fmt: skip
    deadline = time.time() + START_WAIT_S
    while time.time() < deadline:
        if running_pid(plan):
            log(f"{plan.name}: training in the background as PID {running_pid(plan)} (log: {wd / 'log.txt'})")
            return 0
        if proc.poll() is not None:
            log(f"{plan.name}: the training process exited with status {proc.returncode}; see {wd / 'log.txt'}")
            return 1
        time.sleep(1)
    log(f"{plan.name}: started (PID {proc.pid}) but no {PID_FILE} after {START_WAIT_S} s; see {wd / 'log.txt'}")
    return 1


def stop(plan, log=print) -> int:
    pid = running_pid(plan)
    if pid is None:
        log(f"{plan.name}: not running")
        return 0
    os.kill(pid, signal.SIGTERM)
    deadline = time.time() + STOP_WAIT_S
    while time.time() < deadline and Path(f"/proc/{pid}").exists():
        time.sleep(1)
    if Path(f"/proc/{pid}").exists():
        log(f"{plan.name}: PID {pid} has not exited after {STOP_WAIT_S} s")
        return 1
    status = campaign_status(plan)
    log(f"{plan.name}: stopped at step {status['step']} ({status['cpu_hours']:.2f} CPU hours); commit {work_dir(plan)}")
    return 0


def _status_lines(plan) -> list[str]:
    s = campaign_status(plan)
    lines = [f"{s['name']}: step {s['step']}, {s['cpu_hours']:.2f} CPU hours, {len(s['periods'])} period(s) ended, "
             + (f"running as PID {s['running_pid']}" if s["running_pid"] else "not running")]  # fmt: skip
    for label in ("last", "best"):
        row = s[label]
        if row:
            scores = "; ".join(f"{k} masked {v['masked_depth_mae_m']:.3f} m, seed {v['seed_depth_mae_m']:.3f} m"
                               for k, v in row["scores"].items())  # fmt: skip
            lines.append(f"  {label}: step {row['step']} ({row['cpu_hours']:.2f} CPU h): {scores}")
    return lines


def _plans(args):
    paths = args.plan or sorted(str(p) for p in Path("campaigns").rglob("*.json") if p.parent.name in ("campaigns", "trials"))
    if not paths:
        raise CampaignError("no plan given (--plan campaigns/<name>.json) and none in campaigns/")
    return [load_plan(p) for p in paths]


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    try:
        plans = _plans(args)
        if args.command == "report":
            out = campaign_report.write_report(plans, Path(args.out))
            log(f"wrote {out}")
            return 0
        if len(plans) != 1 and args.command in ("run", "export"):
            raise CampaignError(f"{args.command} takes one --plan")
        if args.command == "export":
            if not args.to:
                raise CampaignError("export needs --to DIR")
            log(f"exported {plans[0].name}'s best weights to {export_best(plans[0], args.to)}")
            return 0
        rc = 0
        for plan in plans:
            if args.command in ("start", "resume"):
                rc |= start(plan, log)
            elif args.command == "stop":
                rc |= stop(plan, log)
            elif args.command == "status":
                log("\n".join(_status_lines(plan)))
            else:
                status = run_campaign(plan, log=log)
                log(json.dumps({k: status[k] for k in ("name", "step", "cpu_hours")}))
        return rc
    except CampaignError as exc:
        print(f"campaign: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
