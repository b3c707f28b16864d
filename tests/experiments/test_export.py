"""`python -m experiments.export`: the exported checkpoint records what the run trained on."""

import hashlib
import json
import shutil

import jax
import numpy as np

from experiments import export
from helpers import FIXTURES, micro_config
from lidarup_jax.model.checkpoint import TrainCheckpointer, read_meta, restore_params
from lidarup_jax.diffusion.training import init_train_state


def test_export_records_training_files_by_content(tmp_path):
    state = init_train_state(micro_config("c"), jax.random.key(0))
    with TrainCheckpointer(tmp_path / "run" / "checkpoints") as ck:
        ck.save(state)
    scans = []
    for f in sorted((FIXTURES / "lidar" / "kitti_hdl64e").glob("odometry00_00000[01].bin")):
        scans.append(tmp_path / f.name)
        shutil.copy(f, scans[-1])
    out = tmp_path / "model"
    assert export.main(["--workdir", str(tmp_path / "run"), "--out", str(out), "--train-files", *map(str, scans)]) == 0
    files = read_meta(out)["extra"]["training_files"]
    assert [f["path"] for f in files] == [str(p) for p in scans]
    assert [f["sha256"] for f in files] == [hashlib.sha256(p.read_bytes()).hexdigest() for p in scans]
    np.testing.assert_array_equal(np.asarray(jax.tree_util.tree_leaves(restore_params(out).weights)[0]),
                                  np.asarray(jax.tree_util.tree_leaves(state.ema_weights)[0]))
    # a run whose summary.json lists its training files gets them recorded without the flag
    (tmp_path / "run" / "summary.json").write_text(json.dumps({"training_files": [str(scans[0])]}))
    assert export.main(["--workdir", str(tmp_path / "run"), "--out", str(out)]) == 0
    assert [f["path"] for f in read_meta(out)["extra"]["training_files"]] == [str(scans[0])]
    assert export.main(["--workdir", str(tmp_path / "run"), "--out", str(out), "--train-files", str(tmp_path / "missing.bin")]) == 2
