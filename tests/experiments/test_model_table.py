"""experiments.model_table: the README's marked table is rewritten in place, and the tables' layout
(no model is scored here)."""

import pytest

from experiments import model_table as mt

FAKE_README = f"""# tool

intro

{mt.START_MARKER}
| old | table |
|--|--|
| 1 | 2 |
{mt.END_MARKER}

## After

kept
"""


def test_rewrite_replaces_only_what_lies_between_the_markers():
    out = mt.rewrite_between_markers(FAKE_README, "| new |\n|--|\n| 3 |\n")
    assert out.startswith("# tool\n\nintro\n\n" + mt.START_MARKER + "\n| new |\n|--|\n| 3 |\n" + mt.END_MARKER)
    assert out.endswith("\n\n## After\n\nkept\n")
    assert "old" not in out
    # idempotent: rewriting again with the same block changes nothing
    assert mt.rewrite_between_markers(out, "| new |\n|--|\n| 3 |") == out


@pytest.mark.parametrize(
    "text",
    ["no markers at all\n", f"{mt.START_MARKER}\nonly the start\n", f"{mt.END_MARKER}\n{mt.START_MARKER}\n",
     f"{mt.START_MARKER}\n{mt.END_MARKER}\n{mt.START_MARKER}\n{mt.END_MARKER}\n"],
)  # fmt: skip
def test_missing_misordered_or_doubled_markers_are_an_error(text):
    with pytest.raises(mt.MarkerError):
        mt.rewrite_between_markers(text, "x")


def _fake_results():
    metrics = {k: 1.0 for _, k, _, _ in mt.FULL_COLUMNS}
    return {e: {"masked": dict(metrics), "seed": dict(metrics)} for e in mt.ENTRIES}


def test_tables_have_one_row_per_entry_and_name_their_command():
    times = {"diffusion": 0.95, "diffusion/dense": 0.95, "diffusion/dense-mean": 2.5, "regression": 0.15, "regression/dense": 0.15, "fill": 0.003,
             "bilinear": 0.0014}
    steps = {"diffusion": 8, "diffusion/dense": 8, "diffusion/dense-mean": 8}
    block = mt.readme_table(_fake_results(), times, "Some CPU, 2 CPUs", 5, steps, 1.5)
    rows = [ln for ln in block.splitlines() if ln.startswith("| ") and not ln.startswith("| model")]
    assert len(rows) == len(mt.ENTRIES)
    assert mt.COMMAND in block and "Some CPU, 2 CPUs (load average 1.5)" in block
    by_entry = dict(zip(mt.ENTRIES, rows))
    assert "| 0.95 s |" in by_entry["diffusion"] and "8 steps" in by_entry["diffusion"] and "--dense" in by_entry["diffusion/dense"]
    assert "| 3.0 ms |" in by_entry["fill"] and not any("student" in r for r in rows)
    assert "`--dense --samples 4`, 8 steps" in by_entry["diffusion/dense-mean"] and "| 2.50 s |" in by_entry["diffusion/dense-mean"]
    one = mt.readme_table(_fake_results(), times, "Some CPU, 2 CPUs", 5, dict.fromkeys(steps, 1), 1.5)
    assert "diffusion (default), 1 step |" in one
    full = mt.models_markdown(_fake_results(), times, "Some CPU, 2 CPUs", ["a.bin"], (0.1, 0.2, 0.3), 60.0, 5, steps)
    assert full.count("\n| ") == len(mt.ENTRIES) + 1 and "`a.bin`" in full and mt.COMMAND in full


def test_main_refuses_a_readme_without_markers_before_scoring(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# no table here\n")
    with pytest.raises(mt.MarkerError):
        mt.main(["--data-dir", str(tmp_path / "missing"), "--readme", str(readme), "--out", str(tmp_path / "m.md")])
    assert not (tmp_path / "m.md").exists()


def test_models_markdown_names_the_part_it_scored():
    times = dict.fromkeys(mt.ENTRIES, 0.5)
    steps = dict.fromkeys(("diffusion", "diffusion/dense", "diffusion/dense-mean"), 1)
    val = mt.models_markdown(_fake_results(), times, "CPU", ["v.bin"], (0.1, 0.2, 0.3), 9.0, 5, steps, part="val")
    assert "`val` part" in val and "--part val" in val and "README" not in val
    eight = mt.models_markdown(_fake_results(), times, "CPU", ["v.bin"], (0.1, 0.2, 0.3), 9.0, 5, steps, part="val",
                               dense_samples=8)  # fmt: skip
    assert "--dense-samples 8" in eight and "`--dense --samples 8`" in eight
    test = mt.models_markdown(_fake_results(), times, "CPU", ["t.bin"], (0.1, 0.2, 0.3), 9.0, 5, steps)
    assert "`test` part" in test and "README" in test


def test_a_val_table_needs_its_own_out_and_never_touches_the_readme(tmp_path, capsys):
    assert mt.main(["--part", "val", "--data-dir", str(tmp_path)]) == 2
    assert "need --out" in capsys.readouterr().err
    assert mt.main(["--dense-samples", "8", "--data-dir", str(tmp_path)]) == 2  # another K never writes models.md
    assert mt.main(["--dense-samples", "1", "--data-dir", str(tmp_path), "--out", str(tmp_path / "x.md")]) == 2
    assert not (tmp_path / "x.md").exists()
