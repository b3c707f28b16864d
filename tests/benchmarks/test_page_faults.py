"""benchmarks.page_faults: one row per training step, measured on its own."""

import pytest

from benchmarks import page_faults


def test_each_step_is_measured_and_the_state_moves_on(capsys):
    usage = page_faults.measure_train_steps("tiny", steps=3, batch=1, width=128)
    assert len(usage) == 3
    assert all(u.wall_s > 0 and u.kernel_s >= 0 and u.minor_faults >= 0 for u in usage)
    assert page_faults.main(["--config", "tiny", "--steps", "2", "--width", "128"]) == 0
    out = capsys.readouterr().out
    assert "| 0 |" in out and "| 1 |" in out and "median of steps 1-1: wall" in out


def test_too_few_steps_or_an_unknown_config_is_an_error():
    with pytest.raises(SystemExit, match="at least 2"):
        page_faults.main(["--steps", "1"])
    with pytest.raises(Exception, match="nosuch"):
        page_faults.main(["--config", "nosuch", "--steps", "2"])
