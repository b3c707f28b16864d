"""`lidarup_jax.fitting.fit.fit` called directly: summary, resume, held-out score, init_from, provenance.

Every run uses the same (one-level) micro config, so the train step compiles once for the module.
"""

import dataclasses
import hashlib
import json
import os
import shutil
import signal

import jax
import numpy as np
import pytest

from helpers import FIXTURES, micro_config
from lidarup_jax.model.checkpoint import restore_params
from lidarup_jax.model.config import ImageSpec, ModelConfig
from lidarup_jax.data import sources
from lidarup_jax.evaluation import to_jsonable
from lidarup_jax.fitting.fit import FitOptions, fit, training_files
from lidarup_jax.diffusion.training import init_train_state

CONFIG = dataclasses.replace(
    micro_config("c", batch_size=2, total_steps=4, warmup_steps=1, ema_start=1, checkpoint_every=2, log_every=1, keep_checkpoints=10),
    # one level, no attention: compiles in about half the time of micro_config's two levels
    model=ModelConfig(base_channels=8, channel_multipliers=(1,), num_res_blocks=1, attention_levels=(False,), num_groups=4),
)
QUIET = FitOptions(num_threads=1, eval_scans=0, sample_panels=False, progress=False)


def _synthetic(n, seed):
    return sources.CachedSource(sources.SyntheticSource(n, seed=seed, image_spec=CONFIG.image))


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("fit") / "first"
    logs = []
    options = dataclasses.replace(QUIET, eval_scans=1, eval_steps=1, sample_panels=True)
    summary = fit(CONFIG, _synthetic(8, 1), workdir, seed=3, held_out=_synthetic(2, 1000), options=options, log=logs.append)
    return {"workdir": workdir, "summary": summary, "logs": logs}


def test_fit_trains_scores_and_writes_the_summary(first):
    s, workdir = first["summary"], first["workdir"]
    assert s["final_step"] == 4 and s["config"] == CONFIG.name and s["checkpoint"] == str(workdir / "checkpoints")
    assert np.isfinite(s["loss_first"]) and np.isfinite(s["loss_last"]) and s["median_step_s"] > 0
    score = s["score"]
    assert score["scans"] == 1 and score["steps"] == 1 and score["protocol"] == "masked"
    for method in ("ours", "bilinear"):
        assert score[method]["num_scans"] == 1 and 0 < score[method]["depth_mae_m"] < 100
    assert "training_files" not in s  # generated scans: no files to record
    assert json.loads((workdir / "summary.json").read_text()) == to_jsonable(s)
    log = [json.loads(line) for line in (workdir / "logs" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3, 4]
    assert [r["step"] for r in log if r.get("image") == "samples"] == [2, 4]  # a panel at each checkpoint
    text = "\n".join(first["logs"])
    assert "done: 4 steps" in text and "4x upsampling on 1 held-out scans" in text and "augment none" in text


def test_fit_resumes_from_the_work_directory(first, tmp_path):
    workdir = tmp_path / "resumed"
    shutil.copytree(first["workdir"], workdir)
    shutil.rmtree(workdir / "checkpoints" / "4")  # as if killed between step 2 and step 4
    (workdir / "summary.json").unlink()
    logs = []
    s = fit(CONFIG, _synthetic(8, 1), workdir, seed=3, options=QUIET, log=logs.append)
    assert any(line.startswith("resumed from step 2") for line in logs)
    assert s["final_step"] == 4 and (workdir / "summary.json").exists()
    for a, b in zip(_leaves(restore_params(first["workdir"]).weights), _leaves(restore_params(workdir).weights)):
        np.testing.assert_array_equal(a, b)  # the same as the uninterrupted run
    # a finished run resumes at its last step and trains no further
    again = fit(CONFIG, _synthetic(8, 1), workdir, seed=3, options=QUIET, log=lambda m: None)
    assert again["final_step"] == 4 and "loss_first" not in again


def test_fit_from_weights_records_the_training_files(first, tmp_path):
    scans = sources.BinDirectorySource(FIXTURES / "lidar" / "kitti_hdl64e", CONFIG.image)
    pool = sources.MixedSource([(sources.CachedSource(scans), 2), (_synthetic(2, 5), 1)])
    assert training_files(pool) == [str(f) for f in scans.files]
    start_path = first["workdir"] / "checkpoints"
    logs = []
    s = fit(CONFIG, pool, tmp_path / "tuned", seed=3, init_from=start_path, options=QUIET, log=logs.append)
    assert f"initialised from {start_path}" in logs
    records = json.loads((tmp_path / "tuned" / "summary.json").read_text())["training_files"]
    assert records == s["training_files"]
    assert records == [{"path": str(f), "sha256": hashlib.sha256(f.read_bytes()).hexdigest()} for f in scans.files]
    # trained from the checkpoint's weights: they moved, and stay closer to them than a fresh start
    start = _leaves(restore_params(start_path).weights)
    tuned = _leaves(restore_params(tmp_path / "tuned").weights)
    fresh = _leaves(init_train_state(CONFIG, jax.random.key(3)).weights)
    dist = lambda u, v: sum(float(np.abs(p - q).sum()) for p, q in zip(u, v))
    assert 0 < dist(start, tuned) < dist(fresh, tuned)


def test_fit_rejects_bad_input_with_clear_errors(first, tmp_path):
    params = restore_params(first["workdir"])
    other = params.replace(config=dataclasses.replace(params.config, image=ImageSpec(height=32, width=64)))
    with pytest.raises(ValueError, match="network / image geometry"):
        fit(CONFIG, _synthetic(4, 1), tmp_path / "a", init_from=other, options=QUIET)
    with pytest.raises(ValueError, match="fit: steps must be a positive integer"):
        fit(CONFIG, _synthetic(4, 1), tmp_path / "b", steps=0, options=QUIET)
    with pytest.raises(ValueError, match="eval_scans"):
        FitOptions(eval_scans=-1)


class _NaNScans:
    """Range images full of NaN: the loss cannot stay finite."""

    def __len__(self):
        return 4

    def __getitem__(self, i):
        return {"image": np.full((CONFIG.image.height, CONFIG.image.width, 2), np.nan, np.float32), "index": np.int64(i)}


def test_fit_stops_on_a_non_finite_loss(first, tmp_path):
    with pytest.raises(FloatingPointError, match="loss became nan at step 1"):
        fit(CONFIG, _NaNScans(), tmp_path / "nan", options=QUIET, log=lambda m: None)


class _TermAfter:
    """Wraps a source; sends this process SIGTERM at the `n`-th read."""

    def __init__(self, source, n):
        self.source, self.n, self.reads = source, n, 0

    def __len__(self):
        return len(self.source)

    def __getitem__(self, i):
        self.reads += 1
        if self.reads == self.n:
            os.kill(os.getpid(), signal.SIGTERM)
        return self.source[i]


def test_sigterm_checkpoints_and_returns_early(first, tmp_path):
    early = []  # a SIGTERM outside fit's handler lands here instead of ending pytest
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: early.append(signum))
    try:
        s = fit(CONFIG, _TermAfter(_synthetic(8, 1), 3), tmp_path / "term", steps=None, options=QUIET, log=lambda m: None)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert not early, "the signal came before the training loop"
    assert s["stopped_by_signal"] == signal.SIGTERM and 1 <= s["final_step"] < 4
    assert (tmp_path / "term" / "checkpoints" / str(s["final_step"])).is_dir()
    assert not (tmp_path / "term" / "summary.json").exists()
