"""benchmarks.time_to_quality: the table logic (no timing here)."""

import math

import pytest

from benchmarks.time_to_quality import format_table, reaches, time_to_quality


def _rows():
    return [
        {"name": "teacher@8", "steps": 8, "seconds": 4.0, "compile_s": 3.0, "masked_m": 1.15, "seed_m": 2.15},
        {"name": "teacher@4", "steps": 4, "seconds": 2.0, "compile_s": 3.0, "masked_m": 1.14, "seed_m": 2.08},
        {"name": "teacher@2", "steps": 2, "seconds": 1.0, "compile_s": 3.0, "masked_m": 1.43, "seed_m": 2.18},
        {"name": "student2@2", "steps": 2, "seconds": 1.1, "compile_s": 3.0, "masked_m": 1.15, "seed_m": 2.10},
        {"name": "student1@1", "steps": 1, "seconds": 0.5, "compile_s": 3.0, "masked_m": 1.16, "seed_m": 2.00},
    ]


def test_reaches_needs_both_protocols():
    ref = {"masked_m": 1.0, "seed_m": 2.0}
    assert reaches({"masked_m": 1.0, "seed_m": 2.0}, ref)
    assert not reaches({"masked_m": 0.5, "seed_m": 2.01}, ref)
    assert not reaches({"masked_m": math.nan, "seed_m": 1.0}, ref)
    assert not reaches({"seed_m": 1.0}, ref)


def test_fastest_row_reaching_the_reference_per_family():
    s = time_to_quality(_rows())
    assert s["teacher"]["name"] == "teacher@4"  # faster than teacher@8 and as good
    assert s["student"]["name"] == "student2@2"  # student1@1 is faster but misses the masked error
    assert s["speedup"] == pytest.approx(2.0 / 1.1)
    rows = [r for r in _rows() if not r["name"].startswith("student")]
    assert time_to_quality(rows)["student"] is None and time_to_quality(rows)["speedup"] is None
    with pytest.raises(ValueError, match="teacher@8"):
        time_to_quality(rows[1:])


def test_table_text():
    text = format_table(_rows())
    assert "| student1@1 | 1 | 0.500 | 3.0 | 1.160 | 2.000 | no |" in text
    assert "| student2@2 | 2 | 1.100 | 3.0 | 1.150 | 2.100 | yes |" in text
    assert "teacher: 2.000 s (teacher@4)" in text and "student: 1.100 s (student2@2)" in text
    assert "1.82x" in text
