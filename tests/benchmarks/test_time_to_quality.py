"""benchmarks.time_to_quality: the table logic and which models it times (no timing here)."""

import dataclasses
import math

import pytest

from benchmarks.time_to_quality import _parser, format_table, reaches, select_models, time_to_quality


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


def test_table_without_students_has_no_student_line():
    text = format_table([r for r in _rows() if r["name"].startswith("teacher")])
    assert "teacher: 2.000 s (teacher@4)" in text and "student" not in text


def test_without_workdir_or_student_only_the_teacher_is_timed():
    """No student is packaged any more (retired in issue 29): the default run times the teacher alone."""
    teacher = object()  # select_models only pairs it with step counts
    models, errors = select_models(_parser().parse_args([]), teacher)
    assert list(models) == ["teacher@1", "teacher@2", "teacher@4", "teacher@8"] and errors == {}
    assert all(p is teacher for p, _ in models.values())


def test_one_student_checkpoint_is_timed_at_its_own_steps(tmp_path):
    import jax

    from helpers import micro_config
    from lidarup_jax.model.checkpoint import save_checkpoint
    from lidarup_jax.model.denoiser import init_params

    params = init_params(dataclasses.replace(micro_config(), sample_steps=2), jax.random.key(0))
    val = {"student2@2": {"masked": {"depth_mae_m": 1.1}, "seed": {"depth_mae_m": 2.1}}}
    save_checkpoint(tmp_path / "student", params, step=1, extra={"val": val})
    models, errors = select_models(_parser().parse_args(["--student", str(tmp_path / "student"), "--teacher-steps", "8"]), None)
    assert list(models) == ["teacher@8", "student2@2"] and models["student2@2"][1] == 2
    assert errors == {"student2@2": {"masked_m": 1.1, "seed_m": 2.1}}
