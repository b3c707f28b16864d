"""experiments.ratios: the table per row factor and its argument check (no model scoring here)."""

from experiments import model_table as mt
from experiments import ratios


def test_table_gives_each_entry_its_ratio_to_fill():
    fake = {e: {p: {"depth_mae_m": 2.0, "chamfer_mean_m": 0.5, "voxel_tulip_f1": 0.3} for p in ("masked", "seed")}
            for e in mt.ENTRIES}  # fmt: skip
    fake["fill"] = {p: {"depth_mae_m": 1.0, "chamfer_mean_m": 0.4, "voxel_tulip_f1": 0.3} for p in ("masked", "seed")}
    names = mt.labels({"diffusion": 1, "diffusion/dense": 1})
    lines = ratios.table(fake, 2, names)
    assert lines[0] == "## 2× (32 → 64 rows)"
    rows = [ln for ln in lines if ln.startswith("| ") and not ln.startswith("| model")]
    assert len(rows) == len(mt.ENTRIES)
    assert rows[0].endswith("| 2.00 | 2.00 |") and "| 1.00 | 1.00 |" in next(r for r in rows if "fill" in r)


def test_a_ratio_that_does_not_divide_the_rows_is_refused(capsys):
    assert ratios.main(["--ratios", "3"]) == 2
    assert "divide 64" in capsys.readouterr().err
