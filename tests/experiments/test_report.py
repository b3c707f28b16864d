"""experiments.report: the real-scan report's arithmetic and its error on missing scans."""

import math

import pytest

from experiments import report


def _entry(values):
    return {p: {key: list(values) for _, key, _ in report.COLUMNS} for p in report.PROTOCOLS}


def test_tables_average_over_scans_per_seed_then_give_the_spread_over_seeds():
    per_scan = {
        "a.bin": {row: _entry([1.0]) for row in report.rows(8)},
        "b.bin": {row: _entry([3.0]) for row in report.rows(8)},
    }
    per_scan["a.bin"]["ours@8"] = _entry([1.0, 2.0, 3.0])  # three seeds
    per_scan["b.bin"]["ours@8"] = _entry([3.0, 4.0, 5.0])
    text = report.render(per_scan, "test", [0, 1, 2], 4, ["x/a.bin", "x/b.bin"])
    fill_row = next(l for l in text.splitlines() if l.startswith("| `fill`"))
    assert "| 2.000 |" in fill_row  # mean over the two scans
    ours_row = next(l for l in text.splitlines() if l.startswith("| diffusion model, 8 steps (drops)"))
    # per seed, mean over scans: 2, 3, 4 -> mean 3, sample std 1
    assert "3.000 ± 1.000" in ours_row
    assert text.count("## Protocol") == 2 and "| a.bin |" in text and "| b.bin |" in text
    assert math.isclose(report.statistics.stdev([2.0, 3.0, 4.0]), 1.0)
    assert "| diffusion model, 8 steps (never drops) | 2.000 |" in text
    one = report.render({n: {r.replace("@8", "@1"): v for r, v in e.items()} for n, e in per_scan.items()}, "test", [0], 4,
                        ["a.bin", "b.bin"], steps=1)  # fmt: skip
    assert "| diffusion model, 1 step (drops) |" in one


def test_missing_scans_are_a_clear_error(tmp_path, capsys):
    assert report.main(["--data-dir", str(tmp_path), "--out", str(tmp_path / "r.md")]) == 2
    err = capsys.readouterr().err
    assert "missing" in err and "gather_real" in err
    assert not (tmp_path / "r.md").exists()
