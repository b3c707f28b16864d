"""`python -m experiments.train` end to end: resume, multi-device, multi-process, kill-and-resume.

Every run is a real subprocess of the command users type. Runs share a persistent compilation
cache so that each child compiles the (micro) train step once, and only the reference run draws
sample panels (each costs ~3 s of sampling and matplotlib; the other runs pass --no-sample-panels).
"""

import dataclasses
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from helpers import FIXTURES, micro_config
from lidarup_jax.model.checkpoint import TrainCheckpointer
from lidarup_jax.model.config import config_to_dict, load_config
from lidarup_jax.diffusion.training import init_train_state

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    data = root / "scans"
    data.mkdir()
    for f in sorted((FIXTURES / "lidar" / "kitti_hdl64e").glob("*.bin")):
        shutil.copy(f, data / f.name)
    cfg = micro_config("c", batch_size=4, total_steps=8, checkpoint_every=2, log_every=1, keep_checkpoints=20)
    cfg_path = root / "micro.json"
    cfg_path.write_text(json.dumps(config_to_dict(cfg)))
    return {"root": root, "data": data, "config": cfg, "config_path": cfg_path, "cache": root / "jax-cache"}


def _env(setup, devices=1):
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    env["JAX_COMPILATION_CACHE_DIR"] = str(setup["cache"])
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _cmd(setup, workdir, *extra, panels=False):
    return [sys.executable, "-m", "experiments.train", "--config", str(setup["config_path"]), "--data-dir", str(setup["data"]),
            "--workdir", str(workdir), "--num-threads", "1", *(() if panels else ("--no-sample-panels",)), *extra]


def _run(setup, workdir, *extra, devices=1, check=True, panels=False):
    res = subprocess.run(_cmd(setup, workdir, *extra, panels=panels), cwd=REPO, env=_env(setup, devices), capture_output=True, text=True, timeout=600)
    if check and res.returncode != 0:
        raise AssertionError(f"train failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
    return res


def _final_state(setup, workdir):
    template = init_train_state(setup["config"], jax.random.key(0))
    with TrainCheckpointer(Path(workdir) / "checkpoints") as ck:
        state, data_state, step = ck.restore_latest(template)
    return state, step


def _weights(state):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves((state.weights, state.ema_weights))]


@pytest.fixture(scope="module")
def reference(setup):
    workdir = setup["root"] / "reference"
    res = _run(setup, workdir, "--checkpoint-every", "4", panels=True)  # panels at steps 4 and 8
    state, step = _final_state(setup, workdir)
    assert step == 8
    return {"state": state, "stdout": res.stdout, "workdir": workdir}


def test_help_lists_options(capsys):
    from experiments.train import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--config", "c", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--config", "--data-dir", "--workdir", "--steps", "--batch-size", "--seed", "--dataset", "--coordinator-address",
                 "--no-sample-panels"):
        assert flag in out


def test_augment_and_precision_flags_override_the_config():
    from experiments.train import _override_train, build_parser

    parse = build_parser().parse_args
    c, tiny = load_config("c"), load_config("tiny")
    assert _override_train(c, parse([])) == c  # defaults: the config's own
    assert _override_train(tiny, parse([])).train.augment == ("roll", "flip")
    assert _override_train(c, parse(["--augment", "flip,roll"])).train.augment == ("roll", "flip")
    assert _override_train(tiny, parse(["--augment", "none"])).train.augment == ()
    assert _override_train(c, parse(["--augment", "roll"])).train.augment == ("roll",)
    with pytest.raises(SystemExit, match="--augment.*'crop'"):
        _override_train(c, parse(["--augment", "roll,crop"]))
    bf16 = _override_train(c, parse(["--precision", "bfloat16", "--steps", "7"]))
    assert bf16.model.compute_dtype == "bfloat16" and bf16.train.total_steps == 7
    assert dataclasses.replace(bf16.model, compute_dtype="float32") == c.model  # nothing else changes
    with pytest.raises(SystemExit):
        parse(["--precision", "float16"])


def test_training_reports_and_resumes(setup, reference):
    out = reference["stdout"]
    assert "done: 8 steps" in out and "loss fell from" in out and "checkpoint (EMA weights) in" in out
    assert "float32 compute, augment none" in out  # paper config c: no roll / flip
    assert (reference["workdir"] / "summary.json").exists()
    log = [json.loads(l) for l in (reference["workdir"] / "logs" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == list(range(1, 9))
    assert [r["step"] for r in log if r.get("image") == "samples"] == [4, 8], "sample panels are logged at checkpoints"
    assert list((reference["workdir"] / "logs").glob("events.out.tfevents.*")), "TensorBoard event file"
    # continuing the finished run to 10 steps resumes from step 8; without panels none are logged
    workdir = setup["root"] / "continued"
    shutil.copytree(reference["workdir"], workdir)
    res = _run(setup, workdir, "--steps", "10")
    assert "resumed from step 8" in res.stdout
    assert _final_state(setup, workdir)[1] == 10
    log = [json.loads(l) for l in (workdir / "logs" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if r.get("image") == "samples"] == [4, 8]


def test_four_devices_match_one(setup, reference):
    workdir = setup["root"] / "four"
    res = _run(setup, workdir, devices=4)
    assert "4 device(s)" in res.stdout
    state, step = _final_state(setup, workdir)
    assert step == 8
    for a, b in zip(_weights(reference["state"]), _weights(state)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_batch_must_divide_devices(setup):
    res = _run(setup, setup["root"] / "three", "--batch-size", "6", devices=4, check=False)
    assert res.returncode != 0 and "does not divide over 4 devices" in (res.stderr + res.stdout)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_match_one(setup, reference):
    workdir = setup["root"] / "two-proc"
    addr = f"127.0.0.1:{_free_port()}"
    procs = [
        subprocess.Popen(
            _cmd(setup, workdir, "--coordinator-address", addr, "--num-processes", "2", "--process-id", str(i)),
            cwd=REPO, env=_env(setup, 1), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (so, se) in zip(procs, outs):
        assert p.returncode == 0, f"process failed:\n{so[-2000:]}\n{se[-3000:]}"
    assert "2 device(s) in 2 process(es)" in outs[0][0]
    assert "done:" not in outs[1][0], "only process 0 logs"
    state, step = _final_state(setup, workdir)
    assert step == 8
    for a, b in zip(_weights(reference["state"]), _weights(state)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def _steps_on_disk(workdir):
    d = Path(workdir) / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.exists() else []


def test_sigkill_at_random_points_then_resume_is_bit_identical(setup, reference):
    workdir = setup["root"] / "killed"
    rng = random.Random(1234)
    kills = 0
    for target in (2, 4):  # kill after these checkpoints exist (of 2, 4, 6, 8), plus a random delay
        proc = subprocess.Popen(_cmd(setup, workdir), cwd=REPO, env=_env(setup), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            if _steps_on_disk(workdir) and max(_steps_on_disk(workdir)) >= target:
                break
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.3))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait()
    assert kills >= 2, "the runs finished before they could be killed"
    res = _run(setup, workdir)
    assert "resumed from step" in res.stdout
    state, step = _final_state(setup, workdir)
    assert step == 8
    for a, b in zip(_weights(reference["state"]), _weights(state)):
        np.testing.assert_array_equal(a, b)


def test_sigterm_saves_a_checkpoint_before_exit(setup):
    workdir = setup["root"] / "term"
    proc = subprocess.Popen(_cmd(setup, workdir, "--checkpoint-every", "1000", "--steps", "2000"), cwd=REPO, env=_env(setup),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = workdir / "logs" / "metrics.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and not (log.exists() and len(log.read_text().splitlines()) >= 3):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    assert "checkpoint saved at step" in out
    steps = _steps_on_disk(workdir)
    assert steps and steps[-1] >= 3


def test_holdout_real_synthetic_mix_and_init_from(setup, reference, tmp_path):
    from lidarup_jax.model.checkpoint import restore_params

    ckpt = reference["workdir"] / "checkpoints"
    start = restore_params(ckpt)
    workdir = tmp_path / "mixed"
    # --init-from takes the checkpoint's own config when --config is left out
    cmd = [sys.executable, "-m", "experiments.train", "--init-from", str(ckpt), "--data-dir", str(setup["data"]),
           "--workdir", str(workdir), "--num-threads", "1", "--holdout", "1", "--repeat-real", "3",
           "--mix-synthetic", "4", "--steps", "3", "--eval-scans", "1", "--checkpoint-every", "3",
           "--precision", "bfloat16", "--no-sample-panels"]  # a float32 checkpoint fine-tuned with bf16 compute
    res = subprocess.run(cmd, cwd=REPO, env=_env(setup), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert "3 .bin scans under" in res.stdout and "1 held out: odometry00_000015.bin" in res.stdout
    assert "x3 + 4 built-in synthetic scans" in res.stdout and f"initialised from {ckpt}" in res.stdout
    assert "4x upsampling on 1 held-out scans" in res.stdout and "bfloat16 compute" in res.stdout
    tuned = restore_params(workdir / "checkpoints")
    a, b = jax.tree_util.tree_leaves(start.weights), jax.tree_util.tree_leaves(tuned.weights)
    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))
    # the fine-tuned model starts from the checkpoint, not from a fresh init: it stays close to it
    fresh = jax.tree_util.tree_leaves(init_train_state(setup["config"], jax.random.key(0)).weights)
    dist = lambda u, v: sum(float(np.abs(np.asarray(p) - np.asarray(q)).sum()) for p, q in zip(u, v))
    assert dist(a, b) < dist(fresh, b)


@pytest.mark.parametrize("extra, message", [
    (("--holdout", "4"), "--holdout 4: need 0 < K < 4"),
    (("--init-from", "/nonexistent/ckpt"), "--init-from"),
])
def test_bad_split_and_init_are_one_line_errors(setup, tmp_path, extra, message):
    from experiments.train import main  # in-process: the checks run before any training

    with pytest.raises(SystemExit, match=re.escape(message)) as exit_info:
        main(_cmd(setup, tmp_path / "bad", *extra)[3:])
    assert exit_info.value.code not in (0, None)


def test_a_bad_scan_file_names_the_skip_bad_flag(setup, tmp_path):
    """A truncated .bin in --data-dir stops the run with one message that names this command's
    --skip-bad flag, not the library's on_error keyword."""
    from experiments.train import main

    data = tmp_path / "scans"
    shutil.copytree(setup["data"], data)
    (data / "truncated.bin").write_bytes(b"\x00" * 10)
    args = _cmd(setup, tmp_path / "run")[3:]
    args[args.index("--data-dir") + 1] = str(data)
    with pytest.raises(SystemExit, match="--skip-bad") as exit_info:
        main(args)
    assert "on_error" not in str(exit_info.value)
