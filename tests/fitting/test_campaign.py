"""Campaigns (`lidarup_jax.fitting.campaign`, `python -m experiments.campaign`): a plan, a
committed work directory, exact resume, SIGTERM, the curve and the report.

Every campaign here trains a one-level micro network on generated scans written as a small
scene split (`helpers.write_synthetic_split`), so a step takes milliseconds.
"""

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from helpers import micro_config, write_synthetic_split
from lidarup_jax.fitting import campaign
from lidarup_jax.model.checkpoint import restore_params
from lidarup_jax.model.config import ModelConfig, config_to_dict

REPO = Path(__file__).resolve().parents[2]


def _micro_base(tmp_path: Path) -> Path:
    cfg = micro_config("c")
    cfg = dataclasses.replace(
        cfg,
        model=ModelConfig(base_channels=8, channel_multipliers=(1,), num_res_blocks=1, attention_levels=(False,), num_groups=4,
                          prior="column_fill"),
    )  # fmt: skip
    path = tmp_path / "micro.json"
    path.write_text(json.dumps(config_to_dict(cfg)))
    return path


def _plan(tmp_path: Path, name="c1", total_steps=50, **fields) -> Path:
    split = write_synthetic_split(tmp_path / "data", parts=("train", "train", "train", "val", "val"))
    (tmp_path / "pyproject.toml").write_text("")  # the plan's repository root
    plan = {"name": name, "base_config": str(_micro_base(tmp_path)), "diffusion": {"prediction": "x0"},
            "train": {"objective": "l1_x0", "ignore_ray_drop": True, "batch_size": 2, "total_steps": total_steps, "warmup_steps": 1,
                      "ema_start": 1, "log_every": 1},
            "crop_width": 32, "data_dir": "data", "gather_from": None, "split": str(split), "eval_every": 2,
            "eval_steps": [2], **fields}  # fmt: skip
    (tmp_path / "campaigns").mkdir(exist_ok=True)
    path = tmp_path / "campaigns" / f"{name}.json"
    path.write_text(json.dumps(plan))
    return path


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_campaign_resumes_exactly_and_keeps_one_checkpoint(tmp_path):
    path = _plan(tmp_path, stop_at_step=3)
    plan = campaign.load_plan(path)
    status = campaign.run_campaign(plan, log=lambda m: None)
    wd = tmp_path / "campaigns" / "c1"
    assert status["step"] == 3 and not (wd / campaign.PID_FILE).exists()
    curve = campaign.read_curve(plan)
    assert [r["step"] for r in curve] == [0, 2, 3]  # fill's bar, eval_every 2, the stop
    assert set(curve[0]["scores"]) == {"fill"} and set(curve[1]["scores"]) == {"ours@2"}
    assert {"masked_depth_mae_m", "seed_depth_mae_m", "masked_chamfer_m", "masked_voxel_f1"} <= set(curve[1]["scores"]["ours@2"])
    # the untrained x0 model samples fill, so its first score is fill's (to the last step's noise)
    assert curve[1]["scores"]["ours@2"]["masked_depth_mae_m"] == pytest.approx(curve[0]["scores"]["fill"]["masked_depth_mae_m"], rel=0.05)
    # a second period with a later stop continues from step 3
    path.write_text(path.read_text().replace('"stop_at_step": 3', '"stop_at_step": 5'))
    status = campaign.run_campaign(campaign.load_plan(path), log=lambda m: None)
    assert status["step"] == 5 and [p["first_step"] for p in status["periods"]] == [0, 3]
    assert sorted(p.name for p in (wd / "state").iterdir() if p.name.isdigit()) == ["5"]  # only the newest state
    assert not (wd / "state" / "5" / "params").exists()  # the EMA weights once, in best/, not twice
    assert status["cpu_hours"] > 0 and status["best"] is not None
    assert [p.name for p in (wd / "best").iterdir() if p.name.isdigit()] == [str(status["best"]["step"])]  # one step
    best = restore_params(wd / "best")
    assert best.config.diffusion.prediction == "x0"
    shipped = restore_params(campaign.export_best(plan, tmp_path / "ship"))
    assert shipped.config.sample_steps == 2 and shipped.config.model == best.config.model  # the plan scores 2 steps
    for x, y in zip(_leaves(shipped.weights), _leaves(best.weights)):
        np.testing.assert_array_equal(x, y)
    # the same five steps in one period give the same weights
    other = tmp_path / "straight"
    other.mkdir()
    straight = _plan(other, name="c1", stop_at_step=5)
    campaign.run_campaign(campaign.load_plan(straight), log=lambda m: None)
    from lidarup_jax.model.checkpoint import TrainCheckpointer
    from lidarup_jax.diffusion.training import init_train_state

    template = init_train_state(campaign.build_config(plan), jax.random.key(0))
    with TrainCheckpointer(wd / "state", keep=1) as a, TrainCheckpointer(other / "campaigns" / "c1" / "state", keep=1) as b:
        sa, sb = a.restore_latest(template)[0], b.restore_latest(template)[0]
    for x, y in zip(_leaves(sa.weights), _leaves(sb.weights)):
        np.testing.assert_array_equal(x, y)


def test_plan_errors_are_named(tmp_path):
    path = _plan(tmp_path)
    raw = json.loads(path.read_text())
    for change, match in (({"epochs": 3}, "unknown plan fields"), ({"name": "other"}, "its file name"),
                          ({"base_config": "zz"}, "zz"), ({"train": {"objective": "l2"}}, "objective"),
                          ({"eval_steps": []}, "eval_steps")):  # fmt: skip
        path.write_text(json.dumps({**raw, **change}))
        with pytest.raises(campaign.CampaignError, match=match):
            campaign.load_plan(path)
    path.write_text("{not json")
    with pytest.raises(campaign.CampaignError, match="not a readable plan"):
        campaign.load_plan(path)


def test_a_running_campaign_is_not_started_twice(tmp_path):
    plan = campaign.load_plan(_plan(tmp_path))
    wd = campaign.work_dir(plan)
    wd.mkdir(parents=True)
    (wd / campaign.PID_FILE).write_text("1\n")  # PID 1 is alive
    with pytest.raises(campaign.CampaignError, match="already running"):
        campaign.run_campaign(plan, log=lambda m: None)
    assert (wd / campaign.PID_FILE).read_text() == "1\n"  # the other run's file is left alone
    assert campaign.running_pid(plan) == 1 and campaign.campaign_status(plan)["running_pid"] == 1
    (wd / campaign.PID_FILE).write_text("999999999\n")  # a killed run's stale file names no process
    assert campaign.running_pid(plan) is None and campaign.campaign_status(plan)["running_pid"] is None
    (wd / campaign.PID_FILE).write_text("garbage")
    assert campaign.running_pid(plan) is None


def test_changed_train_settings_are_refused_on_resume(tmp_path):
    path = _plan(tmp_path, stop_at_step=1)
    campaign.run_campaign(campaign.load_plan(path), log=lambda m: None)
    path.write_text(path.read_text().replace('"total_steps": 50', '"total_steps": 60'))
    with pytest.raises(campaign.CampaignError, match="other train settings"):
        campaign.run_campaign(campaign.load_plan(path), log=lambda m: None)


def test_start_and_stop_through_the_command_line(tmp_path):
    """``start`` trains in the background with RUNNING.pid; ``stop`` (SIGTERM) checkpoints, the
    file goes, and ``status`` / ``report`` read the committed state."""
    path = _plan(tmp_path, total_steps=100_000, eval_every=100_000)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cli = [sys.executable, "-m", "experiments.campaign"]
    run = subprocess.run(cli + ["start", "--plan", str(path)], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    wd = tmp_path / "campaigns" / "c1"
    pid = int((wd / campaign.PID_FILE).read_text())
    deadline = time.time() + 240
    while time.time() < deadline and "step 3:" not in (wd / "log.txt").read_text():
        time.sleep(1)
    stop = subprocess.run(cli + ["stop", "--plan", str(path)], cwd=REPO, env=env, capture_output=True, text=True, timeout=400)
    assert stop.returncode == 0, stop.stdout + stop.stderr
    assert not Path(f"/proc/{pid}").exists() and not (wd / campaign.PID_FILE).exists()
    periods = [json.loads(x) for x in (wd / "periods.jsonl").read_text().splitlines()]
    assert periods[-1]["stop"] == "signal" and periods[-1]["last_step"] >= 3
    assert [p.name for p in (wd / "state").iterdir() if p.name.isdigit()] == [str(periods[-1]["last_step"])]
    status = subprocess.run(cli + ["status", "--plan", str(path)], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert f"step {periods[-1]['last_step']}" in status.stdout and "not running" in status.stdout
    out = tmp_path / "docs" / "campaign.md"
    report = subprocess.run(cli + ["report", "--plan", str(path), "--out", str(out)], cwd=REPO, env=env, capture_output=True,
                            text=True, timeout=120)  # fmt: skip
    assert report.returncode == 0, report.stderr
    text = out.read_text()
    assert "## c1" in text and "| 0 | 0.00 | fill |" in text and (out.parent / "figures" / "campaign_curves.png").stat().st_size > 0


def test_unknown_plan_file_is_a_one_line_error(tmp_path):
    run = subprocess.run([sys.executable, "-m", "experiments.campaign", "status", "--plan", str(tmp_path / "none.json")],
                         cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode == 2 and run.stderr.startswith("campaign:") and len(run.stderr.strip().splitlines()) == 1


def test_a_second_phase_starts_from_another_campaigns_weights(tmp_path):
    """``init_from``: a new campaign (another schedule) starts from a finished one's best weights,
    with fresh optimiser moments; a checkpoint of another network is refused before training."""
    first = campaign.load_plan(_plan(tmp_path, name="c1", stop_at_step=4))
    campaign.run_campaign(first, log=lambda m: None)
    start = restore_params(tmp_path / "campaigns" / "c1" / "best")
    second = campaign.load_plan(_plan(tmp_path, name="c2", stop_at_step=2, init_from="campaigns/c1/best",
                                      train={"objective": "l1_x0", "ignore_ray_drop": True, "batch_size": 2,
                                             "total_steps": 20, "learning_rate": 1e-4, "warmup_steps": 1,
                                             "ema_start": 1, "log_every": 1}))  # fmt: skip
    from lidarup_jax.model.checkpoint import TrainCheckpointer

    logs = []
    campaign.work_dir(second).mkdir()
    run = campaign._Run(second, logs.append)
    with TrainCheckpointer(tmp_path / "fresh", keep=1) as ckpt:
        state = run.restore(ckpt)
    assert int(state.step) == 0 and any("starting from the weights of" in m for m in logs)
    for x, y, z in zip(_leaves(state.weights), _leaves(state.ema_weights), _leaves(start.weights)):
        np.testing.assert_array_equal(x, z)
        np.testing.assert_array_equal(y, z)
    assert all(not np.any(m) for m in _leaves(state.opt_state) if m.dtype.kind == "f")  # fresh AdamW moments
    assert campaign.run_campaign(second, log=lambda m: None)["step"] == 2  # and it trains from there
    assert campaign.read_curve(second)[0]["init_from"] == "campaigns/c1/best"
    shipped = campaign.export_best(second, tmp_path / "ship2")
    from lidarup_jax.model.checkpoint import read_meta

    assert read_meta(shipped)["extra"]["init_from"]["checkpoint"] == "campaigns/c1/best"
    assert campaign.read_curve(second)[0]["init_step"] == int(json.loads((tmp_path / "campaigns/c1/best/scores.json").read_text())["step"])
    # the first phase's network with another width cannot start the second
    other = campaign.load_plan(_plan(tmp_path, name="c3", init_from="campaigns/c1/best", model={"base_channels": 16}))
    with pytest.raises(campaign.CampaignError, match="other model settings"):
        campaign.run_campaign(other, log=lambda m: None)
