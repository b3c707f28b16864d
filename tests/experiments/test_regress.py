"""experiments.regress end to end on a tiny image: train, exact resume, validate, export."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from helpers import write_synthetic_split
from experiments import regress
from lidarup_jax.model.checkpoint import restore_params
from lidarup_jax.model.config import ImageSpec, ModelConfig, config_to_dict, load_config
from lidarup_jax.regression import is_regression_model


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("regress")
    base = load_config("tiny")
    cfg = dataclasses.replace(
        base,
        image=ImageSpec(height=8, width=64, elevation_top_deg=3.0, elevation_bottom_deg=-25.0, out_of_fov="drop", out_of_range="drop"),
        model=ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1, attention_levels=(False, False),
                          num_groups=4, num_heads=2, prior="column_fill"),
        train=dataclasses.replace(base.train, crop_width=None),
    )  # fmt: skip
    (root / "tiny.json").write_text(json.dumps(config_to_dict(cfg)))
    write_synthetic_split(root)  # scans/s0, s1 (train), s2 (val); split.tsv
    common = ["--data-dir", str(root), "--split", str(root / "split.tsv"), "--config", str(root / "tiny.json"),
              "--batch-size", "2", "--crop-width", "32", "--checkpoint-every", "1", "--log-every", "1", "--steps", "2"]  # fmt: skip
    return root, common


def _weights(workdir):
    return jax.tree_util.tree_leaves(restore_params(workdir / "checkpoints").weights)


def test_train_resume_validate_export(setup, capsys):
    root, common = setup
    a, b = root / "a", root / "b"
    assert regress.main(common + ["--workdir", str(a)]) == 0
    rows = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["val_seed_m"]) for r in rows)
    # an interrupted run resumes exactly: 1 step, stop, then the rest
    assert regress.main(common + ["--workdir", str(b), "--stop-at", "1"]) == 0
    assert len((b / "metrics.jsonl").read_text().splitlines()) == 1
    assert regress.main(common + ["--workdir", str(b)]) == 0
    assert "resumed from step 1" in capsys.readouterr().out
    for x, y in zip(_weights(a), _weights(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # other settings on resume are refused
    assert regress.main(common[:-1] + ["3", "--workdir", str(b)]) == 2
    assert "trained with other settings" in capsys.readouterr().err
    # validate on the val part, two row offsets
    argv = common + ["--workdir", str(a), "--validate", "--offsets", "0", "1", "--entries", "fill", "regress", "regress/keep"]
    assert regress.main(argv) == 0
    out = json.loads((a / "validate_val_2.json").read_text())
    assert out["scans"] == ["s2.bin"] and out["offsets"] == [0, 1]
    res = out["results"]
    assert set(res) == {"fill", "regress", "regress/keep"} and set(res["fill"]["per_offset"]) == {"0", "1"}
    mean = np.mean([res["fill"]["per_offset"][r]["masked"]["depth_mae_m"] for r in ("0", "1")])
    assert res["fill"]["masked"]["depth_mae_m"] == pytest.approx(mean)
    assert "| regress/keep |" in (a / "validate_val_2.md").read_text()
    # export a small inference bundle
    assert regress.main(["--workdir", str(a), "--export", str(root / "bundle")]) == 0
    params = restore_params(root / "bundle")
    assert is_regression_model(params) and params.config.image.height == 8


def test_missing_scans_are_a_clear_error(setup, tmp_path, capsys):
    _, common = setup
    argv = common + ["--workdir", str(tmp_path / "w")]
    argv[1] = str(tmp_path)  # --data-dir without the scans
    assert regress.main(argv) == 2
    assert "gather them with python -m experiments.gather_real" in capsys.readouterr().err
