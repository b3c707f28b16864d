"""Orbax save/restore of model bundles and training state; damaged checkpoints."""


import jax
import numpy as np
import pytest

from lidarup_jax.model import checkpoint
from lidarup_jax.diffusion import training
from lidarup_jax.model.checkpoint import CheckpointError, TrainCheckpointer, restore_params, save_checkpoint
from lidarup_jax.model.denoiser import denoise

from helpers import micro_config


def _leaves(tree):
    def arr(x):
        if jax.numpy.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [arr(x) for x in jax.tree_util.tree_leaves(tree)]


def test_save_restore_round_trip(tmp_path, micro_params):
    path = save_checkpoint(tmp_path / "model", micro_params, step=7, extra={"note": "test"})
    restored = restore_params(path)
    assert restored.config == micro_params.config
    for a, b in zip(_leaves(micro_params.weights), _leaves(restored.weights)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(restored.coords), np.asarray(micro_params.coords))
    x = jax.random.normal(jax.random.key(0), (1, 16, 64, 2))
    np.testing.assert_array_equal(np.asarray(denoise(restored, x, 0.0)), np.asarray(denoise(micro_params, x, 0.0)))
    assert checkpoint.read_meta(path)["extra"] == {"note": "test"}
    assert checkpoint.read_meta(path)["step"] == 7


def test_missing_and_corrupt_checkpoints(tmp_path, micro_params):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        restore_params(tmp_path / "nothing")
    path = save_checkpoint(tmp_path / "model", micro_params, step=1)
    for f in (path / "1" / "params").rglob("*"):
        if f.is_file() and f.stat().st_size > 100:
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    with pytest.raises(CheckpointError, match="step 1"):
        restore_params(path)


def test_train_checkpointer_resume_and_fallback(tmp_path):
    cfg = micro_config("c")
    state = training.init_train_state(cfg, jax.random.key(0))
    step = training.jit_train_step()
    images = jax.numpy.zeros((4, 16, 64, 2))
    with TrainCheckpointer(tmp_path / "ckpt", keep=5) as ck:
        state, _ = step(state, images)
        ck.save(state, data_state={"pos": 1})
        state, _ = step(state, images)
        ck.save(state, data_state={"pos": 2})
        saved_leaves = _leaves(state)
        assert ck.steps() == [1, 2]
    template = training.init_train_state(cfg, jax.random.key(1))
    with TrainCheckpointer(tmp_path / "ckpt") as ck:
        restored, data, at = ck.restore_latest(template)
    assert at == 2 and data == {"pos": 2}
    for a, b in zip(saved_leaves, _leaves(restored)):
        np.testing.assert_array_equal(a, b)
    # the inference view of a training checkpoint is its EMA weights
    params = restore_params(tmp_path / "ckpt")
    for a, b in zip(_leaves(restored.ema_weights), _leaves(params.weights)):
        np.testing.assert_array_equal(a, b)
    # damage the latest: the previous one is used, with a message, and nothing is deleted
    for f in (tmp_path / "ckpt" / "2" / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    messages = []
    with TrainCheckpointer(tmp_path / "ckpt") as ck:
        _, data, at = ck.restore_latest(template, log=messages.append)
        assert ck.steps() == [1, 2]
    assert at == 1 and data == {"pos": 1}
    assert any("step 2" in m and "unreadable" in m for m in messages)


def test_resume_rejects_other_config(tmp_path):
    cfg = micro_config("c")
    state = training.init_train_state(cfg, jax.random.key(0))
    with TrainCheckpointer(tmp_path / "ckpt") as ck:
        ck.save(state)
    other = training.init_train_state(micro_config("d"), jax.random.key(0))
    with TrainCheckpointer(tmp_path / "ckpt") as ck, pytest.raises(CheckpointError, match="different masks settings"):
        ck.restore_latest(other)


def test_restore_params_reads_a_training_work_directory(tmp_path):
    """README: `restore_params` reads a training work directory (runs/NAME), not only its checkpoints/."""
    from lidarup_jax.model.checkpoint import TRAIN_SUBDIR, locate_checkpoint, read_meta

    cfg = micro_config("c")
    state = training.init_train_state(cfg, jax.random.key(0))
    workdir = tmp_path / "runs" / "micro"
    with TrainCheckpointer(workdir / TRAIN_SUBDIR, keep=2) as ck:
        ck.save(state)
    assert locate_checkpoint(workdir) == workdir / TRAIN_SUBDIR
    from_workdir = restore_params(workdir)
    from_checkpoints = restore_params(workdir / TRAIN_SUBDIR)
    for a, b in zip(_leaves(from_workdir.weights), _leaves(from_checkpoints.weights)):
        np.testing.assert_array_equal(a, b)
    assert read_meta(workdir)["step"] == 0
    with pytest.raises(CheckpointError, match="no checkpoint"):
        restore_params(tmp_path / "runs")  # neither a checkpoint nor a work directory


def test_a_restore_logs_no_read_only_warning(tmp_path, micro_params, caplog, capfd):
    import logging

    path = save_checkpoint(tmp_path / "model", micro_params, step=3)
    capfd.readouterr()
    caplog.set_level(logging.DEBUG, logger="absl")  # every record orbax logs reaches caplog
    restore_params(path)
    checkpoint.read_meta(path)
    assert checkpoint.list_steps(path) == [3]
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert warnings == []
    assert any("CheckpointManager created" in r.getMessage() for r in caplog.records)  # orbax did log (INFO)
    assert "WARNING" not in capfd.readouterr().err
    assert logging.getLogger("absl").filters == []  # the filter is scoped to opening the manager
    logging.getLogger("absl").warning("Given directory is read only=%s", "elsewhere")
    assert "Given directory is read only=elsewhere" in caplog.text  # the same note from elsewhere still shows


def test_restoring_in_a_fresh_process_prints_no_absl_warning(tmp_path, micro_params):
    import subprocess
    import sys

    path = save_checkpoint(tmp_path / "model", micro_params, step=3)
    code = ("import sys; from lidarup_jax.model.checkpoint import restore_params; "
            "print(restore_params(sys.argv[1]).config.name)")
    proc = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == micro_params.config.name
    assert "WARNING:absl" not in proc.stderr and "read only" not in proc.stderr, proc.stderr
