"""`benchmarks.speed`: its entry point, the ``--compare-torch`` dispatch, and an import graph of
the benchmarks package without cycles (speed -> compare_torch -> common, never back)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import common, speed

ROOT = Path(__file__).resolve().parents[2]
BENCHMARKS = ROOT / "benchmarks"


def _imported_benchmark_modules(path: Path) -> set[str]:
    """Names X of every ``benchmarks.X`` module that `path` imports (function-level imports too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("benchmarks.")}
        elif isinstance(node, ast.ImportFrom) and node.module == "benchmarks":
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("benchmarks."):
            out.add(node.module.split(".")[1])
    return out


def test_the_benchmarks_import_graph_has_no_cycle():
    graph = {p.stem: _imported_benchmark_modules(p) for p in BENCHMARKS.glob("*.py")}
    assert "compare_torch" in graph["speed"] and "common" in graph["compare_torch"]
    assert "speed" not in graph["compare_torch"]

    def visit(name, stack):
        assert name not in stack, f"import cycle: {' -> '.join(stack + [name])}"
        for dep in graph.get(name, ()):
            visit(dep, stack + [name])

    for name in graph:
        visit(name, [])


def test_compare_torch_flag_dispatches_to_compare_torch(monkeypatch):
    seen = []
    monkeypatch.setattr(speed, "compare_torch", lambda args, report: seen.append((args, report)))
    monkeypatch.setattr(speed, "run", lambda args, report: pytest.fail("the plain benchmark ran"))
    assert speed.main(["--compare-torch", "--config", "tiny", "--repeats", "2"]) == 0
    (args, report), = seen
    assert args.compare_torch and args.repeats == 2 and isinstance(report, common.Report)


def test_bad_arguments_exit_2_with_one_line(capsys):
    assert speed.main(["--config", "nope"]) == 2
    assert "unknown config 'nope'" in capsys.readouterr().err
    assert speed.main(["--config", "tiny", "--steps", "0"]) == 2
    assert "must be >= 1" in capsys.readouterr().err


def test_python_m_benchmarks_speed_runs_from_the_checkout_root():
    proc = subprocess.run([sys.executable, "-m", "benchmarks.speed", "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "--compare-torch" in proc.stdout and "python -m benchmarks.speed" in proc.stdout


def test_write_json_is_atomic_and_report_keeps_its_lines(tmp_path, capsys):
    path = tmp_path / "r.json"
    common.write_json(str(path), [{"what": "forward", "median_s": 0.5}])
    assert path.read_text().startswith("[") and not (tmp_path / "r.json.tmp").exists()
    report = common.Report()
    report("a")
    report("b")
    report.write(str(tmp_path / "r.md"))
    assert (tmp_path / "r.md").read_text() == "a\nb\n"
    assert "a\nb\n" in capsys.readouterr().out
