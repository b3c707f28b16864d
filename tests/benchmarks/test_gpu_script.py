"""benchmarks/gpu.sh refuses to time a CPU-only jax under a GPU heading (fast: no timing runs)."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "gpu.sh"


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="checks the CPU-only path")
def test_cpu_only_jax_is_reported_not_timed(tmp_path):
    env = dict(os.environ, PYTHON=sys.executable)
    env.pop("OUT", None)
    res = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out")], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 3, res.stdout + res.stderr
    report = (tmp_path / "out" / "gpu.md").read_text()
    assert "jax has no GPU backend here" in report and "backend: cpu" in report
    assert not list((tmp_path / "out").glob("sampling_*.log"))  # nothing was timed


def test_unknown_option_is_an_error(tmp_path):
    res = subprocess.run(["bash", str(SCRIPT), "--fast"], capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and "unknown option --fast" in res.stderr
