"""experiments.distill end to end on a tiny image: one 4 -> 2 stage, exact resume, validate, export,
restore and upsample(..., steps=2)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import write_synthetic_split
from experiments import distill as run
from lidarup_jax.diffusion.sampling import upsample
from lidarup_jax.model.checkpoint import restore_params, save_checkpoint
from lidarup_jax.model.config import DiffusionConfig, ImageSpec, ModelConfig, load_config
from lidarup_jax.model.denoiser import init_params


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("distill")
    base = load_config("tiny")
    cfg = dataclasses.replace(
        base,
        image=ImageSpec(height=8, width=64, elevation_top_deg=3.0, elevation_bottom_deg=-25.0, out_of_fov="drop", out_of_range="drop"),
        model=ModelConfig(base_channels=4, channel_multipliers=(1,), num_res_blocks=1, attention_levels=(False,),
                          num_groups=2, prior="column_fill"),
        diffusion=DiffusionConfig(prediction="v", sampler="ddim"), sample_steps=4,
        train=dataclasses.replace(base.train, crop_width=None),
    )  # fmt: skip
    params = init_params(cfg, jax.random.key(0))
    params = params.replace(weights=jax.tree_util.tree_map(lambda w: w + 0.02 * jnp.cos(jnp.arange(w.size).reshape(w.shape)), params.weights))
    save_checkpoint(root / "teacher", params, step=1)
    write_synthetic_split(root)  # scans/s0, s1 (train), s2 (val); split.tsv
    common = ["--data-dir", str(root), "--split", str(root / "split.tsv"), "--teacher", str(root / "teacher"),
              "--final-steps", "2", "--stage-steps", "2", "--batch-size", "2", "--crop-width", "32",
              "--checkpoint-every", "1", "--log-every", "1", "--lr", "1e-3", "--warmup", "0"]  # fmt: skip
    return root, common


def _weights(workdir):
    return jax.tree_util.tree_leaves(restore_params(workdir / "student2" / "checkpoints").weights)


def test_distill_resume_validate_export(setup, capsys):
    root, common = setup
    a, b = root / "a", root / "b"
    assert run.main(common + ["--workdir", str(a)]) == 0
    rows = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    assert [(r["stage"], r["step"]) for r in rows] == [(2, 1), (2, 2)] and all(np.isfinite(r["val_seed_m"]) for r in rows)
    # an interrupted run resumes exactly
    assert run.main(common + ["--workdir", str(b), "--stop-at", "1", "--no-quick-val"]) == 0
    assert run.main(common + ["--workdir", str(b), "--no-quick-val"]) == 0
    assert "resumed from step 1" in capsys.readouterr().out
    for x, y in zip(_weights(a), _weights(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    teacher = restore_params(root / "teacher")
    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(_weights(a), jax.tree_util.tree_leaves(teacher.weights)))
    # other settings on resume are refused
    assert run.main(common + ["--workdir", str(b), "--lr", "2e-3", "--no-quick-val"]) == 2
    assert "trained with other settings" in capsys.readouterr().err
    # validate: teacher and student under both protocols
    assert run.main(common + ["--workdir", str(a), "--validate", "--no-point-metrics", "--entries", "student2@2"]) == 0
    out = json.loads((a / "validate_val.json").read_text())
    assert out["scans"] == ["s2.bin"] and set(out["results"]) == {"student2@2"}
    assert all(np.isfinite(out["results"]["student2@2"][p]["depth_mae_m"]) for p in ("masked", "seed"))
    # export, restore, and the unchanged sampler runs the student at its 2 steps
    assert run.main(["--workdir", str(a), "--export", str(root / "bundle")]) == 0
    student = restore_params(root / "bundle")
    assert student.config.sample_steps == 2 and student.config.model == teacher.config.model
    sparse = jnp.asarray(np.clip(np.random.default_rng(0).uniform(-1, 1, (1, 2, 64, 2)), -1, 1), jnp.float32)
    dense = upsample(student, sparse, steps=2)
    np.testing.assert_array_equal(np.asarray(dense[:, ::4]), np.asarray(sparse))
    assert run.main(common + ["--workdir", str(a), "--validate", "--entries", "bogus"]) == 2
    assert "teacher@S" in capsys.readouterr().err

