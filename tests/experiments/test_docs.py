"""`python -m experiments.docs`: one command runs every documentation generator in order."""

import importlib
import subprocess

from experiments import docs


def test_every_generator_names_a_module_with_a_main():
    for g in docs.GENERATORS:
        assert callable(importlib.import_module(g.module).main), g.module


def test_commands_fill_the_options_in_generator_order():
    todo = docs.commands(["ratios", "models"], data_dir="D", shared="S", python="py")
    assert todo == [("models", ["py", "-m", "experiments.model_table", "--data-dir", "D"]),
                    ("ratios", ["py", "-m", "experiments.ratios", "--data-dir", "D"])]  # fmt: skip
    other = dict(docs.commands(["other_sensors"], data_dir="D", shared="S", python="py"))
    assert other["other_sensors"][-4:] == ["--shared", "S", "--out", "docs/other_sensors"]


def test_unknown_generator_is_a_clear_error_and_runs_nothing(capsys):
    ran = []
    rc = docs.main(["--only", "models", "nope"], run=lambda argv: ran.append(argv))
    assert rc == 2 and ran == []
    assert "unknown generator(s) ['nope']" in capsys.readouterr().err


def test_list_runs_nothing(capsys):
    ran = []
    assert docs.main(["--list"], run=lambda argv: ran.append(argv)) == 0
    out = capsys.readouterr().out
    assert ran == [] and "docs/models.md" in out and "campaign report" in out


def test_stops_at_the_first_failure(capsys):
    ran = []

    def run(argv):
        ran.append(argv[2])
        return subprocess.CompletedProcess(argv, 3 if argv[2] == "experiments.ratios" else 0)

    assert docs.main(["--only", "models", "ratios", "campaign"], run=run) == 1
    assert ran == ["experiments.model_table", "experiments.ratios"]
    assert "ratios failed (exit status 3)" in capsys.readouterr().err


def test_runs_a_real_generator(tmp_path):
    """The campaign report needs no data: run it for real, writing into a temporary docs folder."""

    def run(argv):
        return subprocess.run([*argv, "--out", str(tmp_path / "campaign.md")], capture_output=True, text=True)

    assert docs.main(["--only", "campaign"], run=run) == 0
    assert (tmp_path / "campaign.md").read_text().startswith("#")
    assert (tmp_path / "figures" / "campaign_curves.png").stat().st_size > 0
