"""`python -m experiments.finetune` end to end on CPU: split, before / after table, checkpoint.

The command runs in-process through its `main(argv)` (what `python -m` calls), which saves a
second interpreter's imports."""

import dataclasses
import json
import re
import shutil

import jax
import numpy as np
import pytest

from experiments import finetune
from helpers import FIXTURES, micro_config
from lidarup_jax.model.checkpoint import restore_params, save_checkpoint
from lidarup_jax.model.denoiser import init_params


def test_finetune_end_to_end(tmp_path):
    data = tmp_path / "my_scans"
    data.mkdir()
    for f in sorted((FIXTURES / "lidar" / "kitti_hdl64e").glob("*.bin")):
        shutil.copy(f, data / f.name)
    cfg = micro_config("c", batch_size=2)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, prior="column_fill"))
    start = save_checkpoint(tmp_path / "start", init_params(cfg, jax.random.key(0)))
    out = tmp_path / "ft"
    argv = ["--data-dir", str(data), "--out", str(out), "--init-from", str(start), "--holdout", "2", "--steps", "4",
            "--mix-synthetic", "2", "--checkpoint-every", "2", "--eval-steps", "2", "--quiet", "--no-sample-panels"]
    assert finetune.main(argv) == 0
    log = [json.loads(line) for line in (out / "logs" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r][-1] == 4 and not any(r.get("image") for r in log)  # no panels
    table = (out / "finetune.md").read_text()
    for row in ("Bilinear", "Validity-aware linear", "Ours, before fine-tuning", "Ours, after fine-tuning"):
        assert f"| {row} |" in table
    assert "held out: odometry00_000002.bin, odometry00_000015.bin" in table
    record = json.loads((out / "finetune.json").read_text())
    assert record["train_scans"] == 2 and record["train"]["final_step"] == 4
    before, after = record["before"], record["after"]
    # the interpolations see the same held-out inputs before and after
    assert before["bilinear"]["masked"]["depth_mae_m"] == after["bilinear"]["masked"]["depth_mae_m"]
    for res_ in (before, after):
        assert np.isfinite(res_["ours@2"]["masked"]["depth_mae_m"]) and res_["ours@2"]["masked"]["num_scans"] == 2
    tuned = restore_params(out / "checkpoints")
    assert tuned.config.model == cfg.model
    start_w = jax.tree_util.tree_leaves(restore_params(start).weights)
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(start_w, jax.tree_util.tree_leaves(tuned.weights)))


def test_finetune_needs_a_held_out_scan(tmp_path):
    data = tmp_path / "one"
    data.mkdir()
    shutil.copy(sorted((FIXTURES / "lidar" / "kitti_hdl64e").glob("*.bin"))[0], data / "a.bin")
    with pytest.raises(SystemExit, match=re.escape("--holdout 2: need 0 < K < 1")):
        finetune.main(["--data-dir", str(data), "--out", str(tmp_path / "o")])
