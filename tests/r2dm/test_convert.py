"""The ``lidarup_jax.r2dm`` package: `convert_to_directory`, the compatibility module, layering."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import lidarup_jax.r2dm as r2dm
from lidarup_jax import r2dm as r2dm_import

FIX = Path(__file__).parents[1] / "fixtures" / "r2dm"
PKG = Path(r2dm.__file__).parent
# Each module may import only modules listed before it.
LAYERS = ["styles", "archive", "torch_writer", "keys", "cfg", "export", "convert"]


def test_convert_to_directory_saves_and_reports(tmp_path):
    from lidarup_jax.model.checkpoint import read_meta, restore_params

    out = tmp_path / "conv"
    summary = r2dm.convert_to_directory(str(FIX / "r2dm_small.pth"), str(out))
    assert "(R2DM, unconditional, ema_weights, step 12345)" in summary
    assert "492,066 parameters" in summary and summary.endswith(f"-> {out}")
    assert "\n" not in summary
    assert read_meta(out)["step"] == 12345
    assert restore_params(out).config.masks.unconditional
    with pytest.raises(ValueError, match="already holds"):  # the same step again
        r2dm.convert_to_directory(str(FIX / "r2dm_small.pth"), str(out))
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.pth: not a zip archive"):
        r2dm.convert_to_directory(str(bad), str(tmp_path / "never"))
    assert not (tmp_path / "never").exists()


def test_compat_module_reexports_the_package():
    names = set(r2dm_import.__all__) | {"LazyTensor", "jax_flatten", "convert_to_directory"}
    for name in names:
        assert getattr(r2dm_import, name) is getattr(r2dm, name), name
    assert set(r2dm_import.__all__) <= set(r2dm.__all__)


def test_python_m_r2dm_import_still_runs():
    proc = subprocess.run([sys.executable, "-m", "lidarup_jax.r2dm", "--help"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "python -m lidarup_jax.r2dm" in proc.stdout and "--conditional" in proc.stdout


def test_modules_import_only_earlier_layers():
    assert sorted(LAYERS) == sorted(p.stem for p in PKG.glob("*.py") if p.stem not in ("__init__", "__main__"))
    for i, name in enumerate(LAYERS):
        tree = ast.parse((PKG / f"{name}.py").read_text())
        for node in ast.walk(tree):  # function-level imports count too
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for mod in mods:
                assert mod != "lidarup_jax.r2dm" and mod != "lidarup_jax.r2dm", (name, mod)
                if mod.startswith("lidarup_jax.r2dm."):
                    assert mod.split(".")[2] in LAYERS[:i], f"{name} imports {mod}"
