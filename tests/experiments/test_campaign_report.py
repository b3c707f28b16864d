"""experiments.campaign_report: a second phase is drawn where its starting weights' CPU hours end."""

import json

from experiments import campaign_report
from lidarup_jax.fitting.campaign import CampaignPlan


def _write_curve(root, name, rows):
    (root / name).mkdir()
    (root / name / "curve.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_second_phase_starts_at_its_origins_cpu_hours(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # plans built in code keep their work directories here
    first, second = CampaignPlan(name="a"), CampaignPlan(name="b", init_from="campaigns/a/best")
    _write_curve(tmp_path, "a", [{"step": 0, "cpu_hours": 0.0, "scores": {}}, {"step": 500, "cpu_hours": 1.5, "scores": {}},
                                 {"step": 1000, "cpu_hours": 3.0, "scores": {}}])  # fmt: skip
    _write_curve(tmp_path, "b", [{"step": 0, "cpu_hours": 0.0, "init_from": "campaigns/a/best", "init_step": 500, "scores": {}}])
    plans = [first, second]
    curve_b = campaign_report.read_curve(second)
    assert campaign_report.start_hours(curve_b, plans) == 1.5
    assert campaign_report.start_hours(campaign_report.read_curve(first), plans) == 0.0
    assert campaign_report.start_hours(curve_b, [second]) == 0.0  # its origin is not listed
