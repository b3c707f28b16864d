"""The `lidarup` command, run in-process on the real KITTI / nuScenes scans with a micro model.

Every upsampling run uses --steps 2 and a sampler batch of 2 images (2 files with --batch-size 2,
or 1 file with --samples 2 --batch-size 1) at 64x64, so the sampler compiles once per session.
"""

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from helpers import micro_cli_params
from lidarup_jax.apps import cli
from lidarup_jax.model.config import ImageSpec, ModelConfig, load_config
from lidarup_jax.data.formats import read_fields, read_points, write_points
from lidarup_jax.geometry.projection import pixel_indices
from lidarup_jax.geometry.sensors import get_sensor

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lidar"
KITTI = sorted((FIXTURES / "kitti_hdl64e").glob("*.bin"))
NUSCENES = next((FIXTURES / "nuscenes_hdl32e").glob("*.pcd.bin"))
R2DM_PTH = Path(__file__).resolve().parents[1] / "fixtures" / "r2dm" / "r2dm_small.pth"
FAST = ["--steps", "2", "--batch-size", "2"]


@pytest.fixture(autouse=True)
def _no_compile_cache(monkeypatch):
    monkeypatch.setenv("LIDARUP_COMPILE_CACHE", "off")
    monkeypatch.delenv("LIDARUP_DEBUG", raising=False)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """A 64x64 micro model (64 rows: HDL-64E thinned, or HDL-32E x2), saved with save_checkpoint."""
    from lidarup_jax.model.checkpoint import save_checkpoint

    params = micro_cli_params()
    path = tmp_path_factory.mktemp("ckpt") / "micro"
    save_checkpoint(path, params, step=7, extra={"note": "random test weights"})
    return path


def run(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(err: str, *needles):
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]


def no_temp_files(folder: Path):
    return not [p for p in folder.rglob(".*") if p.is_file()]


# ------------------------------------------------------------------------------ geometry


# The geometry planning and per-scan numerics are tested in tests/test_cloud.py.


# ------------------------------------------------------------------------------ upsample


def test_sparse_hdl32e_keeps_every_point_and_adds_rows_between_beams(ckpt, tmp_path, capsys):
    inputs = tmp_path / "in"
    (inputs / "b").mkdir(parents=True)
    shutil.copy(NUSCENES, inputs / "a.pcd.bin")
    shutil.copy(NUSCENES, inputs / "b" / "c.pcd.bin")
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "upsample", inputs, "-o", out, "--checkpoint", ckpt, "--sensor", "hdl32e", *FAST)
    assert rc == 0, err
    assert "sparse mode, ratio 2: 32 -> 64 rows" in err
    # nuScenes .pcd.bin cannot hold generated points (no ring): written as KITTI .bin, sub-folders mirrored
    outputs = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.bin"))
    assert outputs == ["a.bin", "b/c.bin"]
    original = read_points(NUSCENES)
    result = read_points(out / "b" / "c.bin", columns=4)
    np.testing.assert_array_equal(result[: len(original)], original)
    generated = result[len(original):]
    assert len(generated) > 0
    # generated points sit on the dense grid's in-between rows, at elevations between two real beams
    wide = dataclasses.replace(get_sensor("hdl32e").image_spec, width=64, min_depth=1.0, max_depth=200.0)  # geometry only
    dense = cli.dense_sensor(dataclasses.replace(get_sensor("hdl32e"), image_spec=wide), 2)
    rows, _, keep = pixel_indices(generated, dense)
    assert keep.all() and np.all(rows % 2 == 1)
    lines = [l for l in stdout.splitlines() if "->" in l]
    assert len(lines) == 2 and f"{len(original):,} points in" in lines[0]
    assert no_temp_files(out)


def test_thin_kitti_report(ckpt, tmp_path, capsys):
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "upsample", *KITTI[:2], "-o", out, "--checkpoint", ckpt, "--mode", "thin",
                          "--ratio", "4", "--report", *FAST)
    assert rc == 0, err
    assert "depth MAE" in stdout and "bilinear" in stdout and "mean depth MAE" in stdout
    pts_in = read_points(KITTI[0])
    pts_out = read_points(out / KITTI[0].name)
    grid = dataclasses.replace(get_sensor("hdl64e"), image_spec=dataclasses.replace(get_sensor("hdl64e").image_spec, width=64))
    rows_in, _, keep_in = pixel_indices(pts_in, grid)
    kept = pts_in[keep_in & (rows_in % 4 == 0)]
    np.testing.assert_array_equal(pts_out[: len(kept)], kept)
    wide = dataclasses.replace(grid, image_spec=dataclasses.replace(grid.image_spec, min_depth=1.0, max_depth=200.0))
    rows, _, keep = pixel_indices(pts_out[len(kept):], wide)
    assert keep.all() and np.all(rows % 4 != 0)  # generated points re-project onto generated rows


def test_every_input_and_output_format_round_trips(ckpt, tmp_path, capsys):
    import plyfile

    base = read_points(KITTI[0])[::40]
    inputs = tmp_path / "scans"
    (inputs / "sub").mkdir(parents=True)
    write_points(inputs / "k.bin", base)
    write_points(inputs / "p.ply", base)
    write_points(inputs / "pa.ply", base, binary=False)
    write_points(inputs / "c.pcd", base)
    write_points(inputs / "sub" / "ca.pcd", base, binary=False)
    write_points(inputs / "n.npy", base)
    write_points(inputs / "z.npz", base)
    shutil.copy(NUSCENES, inputs / "sub" / "nu.pcd.bin")
    (inputs / "README.txt").write_text("not a scan")  # ignored in a folder
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "upsample", inputs, "-o", out, "--checkpoint", ckpt, "--sensor", "hdl32e", *FAST)
    assert rc == 0, err
    expected = {"k.bin": "bin", "p.ply": "ply", "pa.ply": "ply", "c.pcd": "pcd", "sub/ca.pcd": "pcd", "n.npy": "npy",
                "z.npz": "npz", "sub/nu.bin": "bin"}
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == sorted(expected)
    for name in expected:
        pts = read_points(out / name, columns=4 if name.endswith(".bin") else None)
        source = read_points(NUSCENES) if name.startswith("sub/nu") else base
        np.testing.assert_array_equal(pts[: len(source)], source, err_msg=name)
        assert len(pts) > len(source), name
        if name.endswith((".ply", ".pcd", ".npz")):
            fields = read_fields(out / name)
            flag = np.asarray(fields["generated"])
            assert flag[: len(source)].sum() == 0 and np.all(flag[len(source):] == 1)
    ply = plyfile.PlyData.read(str(out / "p.ply"))["vertex"]
    ours = read_points(out / "p.ply")
    np.testing.assert_array_equal(np.stack([ply["x"], ply["y"], ply["z"], ply["intensity"]], axis=1), ours)
    # an explicit --format overrides the input's
    rc, _, err = run(capsys, "upsample", inputs / "k.bin", inputs / "n.npy", "-o", tmp_path / "as_pcd",
                     "--checkpoint", ckpt, "--sensor", "hdl32e", "--format", "pcd", *FAST)
    assert rc == 0, err
    assert sorted(p.name for p in (tmp_path / "as_pcd").iterdir()) == ["k.pcd", "n.pcd"]


def test_samples_give_an_uncertainty_field(ckpt, tmp_path, capsys):
    import plyfile

    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "upsample", NUSCENES, "-o", out, "--checkpoint", ckpt, "--sensor", "hdl32e",
                          "--samples", "2", "--batch-size", "1", "--steps", "2", "--format", "ply")
    assert rc == 0, err
    assert "median uncertainty" in stdout
    path = next(out.glob("*.ply"))
    v = plyfile.PlyData.read(str(path))["vertex"]
    gen = np.asarray(v["generated"]) == 1
    unc = np.asarray(v["uncertainty"])
    assert gen.any() and (~gen).sum() == len(read_points(NUSCENES))
    assert np.all(unc[~gen] == 0)
    assert np.all(np.isfinite(unc)) and np.all(unc >= 0) and unc[gen].max() > 0


def test_same_seed_same_output(ckpt, tmp_path, capsys):
    files = KITTI[2:4]
    for name in ("a", "b"):
        rc, _, err = run(capsys, "upsample", *files, "-o", tmp_path / name, "--checkpoint", ckpt, "-q", *FAST)
        assert rc == 0, err
    for f in files:
        assert (tmp_path / "a" / f.name).read_bytes() == (tmp_path / "b" / f.name).read_bytes()


def test_bad_files_are_skipped_and_the_others_complete(ckpt, tmp_path, capsys):
    inputs = tmp_path / "in"
    inputs.mkdir()
    shutil.copy(KITTI[0], inputs / "good1.bin")
    shutil.copy(KITTI[1], inputs / "good2.bin")
    (inputs / "truncated.bin").write_bytes(KITTI[0].read_bytes()[:1001])
    (inputs / "nan.npy").write_bytes(b"")
    unknown = tmp_path / "scan.xyz"
    unknown.write_text("1 2 3\n")
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "upsample", inputs, unknown, tmp_path / "missing.bin", "-o", out,
                          "--checkpoint", ckpt, *FAST)
    assert rc == 1
    skipped = [l for l in err.splitlines() if "skipped" in l]
    assert len(skipped) == 4 and "Traceback" not in err
    for name in ("truncated.bin", "nan.npy", "scan.xyz", "missing.bin"):
        assert sum(name in l for l in skipped) == 1, (name, skipped)
    assert sorted(p.name for p in out.iterdir()) == ["good1.bin", "good2.bin"]
    assert "2 of 6 file(s) written" in stdout


def test_scans_with_no_returns_on_the_kept_rows_are_refused(ckpt, tmp_path, capsys):
    """A real KITTI scan whose points lie on rows 2, 6, 10, ... only, and a 10-point scan: each is
    refused with one stderr line naming it and counted as failed (exit 1); a whole scan beside
    them is still upsampled."""
    full = read_points(KITTI[0])
    grid = dataclasses.replace(get_sensor("hdl64e"),
                               image_spec=dataclasses.replace(get_sensor("hdl64e").image_spec, width=64))
    rows, _, keep = pixel_indices(full, grid)
    inputs = tmp_path / "in"
    inputs.mkdir()
    write_points(inputs / "off_rows.bin", full[keep & (rows % 4 == 2)])
    write_points(inputs / "ten.bin", full[:: full.shape[0] // 10][:10])
    thin = ["--checkpoint", ckpt, "--mode", "thin", "--ratio", "4", *FAST]
    rc, stdout, err = run(capsys, "upsample", inputs / "off_rows.bin", inputs / "ten.bin", "-o", tmp_path / "out", *thin)
    assert rc == 1  # every input failed
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 2 and "Traceback" not in err, err
    for line, name in zip(lines, ("off_rows.bin", "ten.bin")):
        assert line.startswith(f"lidarup: skipped {inputs / name}: only ") and "too few points to upsample" in line
    assert "on the kept rows 0, 4, 8, ..." in lines[0] and "only 0 of the 1,024 pixels" in lines[0]
    assert "0 of 2 file(s) written" in stdout
    assert not [p for p in (tmp_path / "out").rglob("*") if p.is_file()]
    shutil.copy(KITTI[0], inputs / "whole.bin")
    rc, stdout, err = run(capsys, "upsample", inputs, "-o", tmp_path / "out2", *thin)
    assert rc == 1 and err.count("skipped") == 2
    assert sorted(p.name for p in (tmp_path / "out2").iterdir()) == ["whole.bin"]
    assert "1 of 3 file(s) written" in stdout


def test_read_problems_name_the_cli_flags_that_fix_them(ckpt, tmp_path, capsys):
    """The library's hints ("pass drop_nonfinite=True", "fill_reflectance=0.0") reach the user as
    the flags of the command (--drop-nonfinite, --fill-reflectance), and those flags work."""
    pts = read_points(KITTI[0])
    inputs = tmp_path / "in"
    inputs.mkdir()
    bad = pts.copy()
    bad[5, 1] = np.nan
    np.save(inputs / "nan.npy", bad)
    np.savez(inputs / "noref.npz", xyz=pts[:, :3])
    common = ["--checkpoint", ckpt, "--mode", "thin", "--ratio", "4", *FAST]
    rc, _, err = run(capsys, "upsample", inputs, "-o", tmp_path / "out", *common)
    assert rc == 1
    skipped = [l for l in err.splitlines() if "skipped" in l]
    assert len(skipped) == 2 and "=True" not in err and "_nonfinite" not in err and "fill_reflectance" not in err, err
    assert "nan.npy" in skipped[0] and "pass --drop-nonfinite to drop them" in skipped[0]
    assert "noref.npz" in skipped[1] and "pass --fill-reflectance 0.0 to use a constant" in skipped[1]
    rc, _, err = run(capsys, "upsample", inputs, "-o", tmp_path / "out", *common, "--drop-nonfinite",
                     "--fill-reflectance", "0")
    assert rc == 0, err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["nan.npy", "noref.npz"]
    dense = read_points(tmp_path / "out" / "nan.npy")
    assert dense.shape[0] > 10_000 and np.isfinite(dense).all()  # the NaN point dropped, the rest upsampled
    rc, _, err = run(capsys, "show", inputs / "nan.npy", "-o", tmp_path / "pics")
    assert rc == 1 and "pass --drop-nonfinite" in err
    assert run(capsys, "show", inputs / "nan.npy", "-o", tmp_path / "pics", "--drop-nonfinite")[0] == 0


def test_cli_message_rewrites_every_read_keyword_hint():
    from lidarup_jax.apps.common import cli_message

    assert cli_message("x.bin: pass columns=4 or columns=5") == "x.bin: pass --columns 4 or --columns 5"
    assert cli_message("or pass columns=4 to read it as it is)") == "or pass --columns 4 to read it as it is)"
    assert cli_message("values in [0, 7e+04]; pass reflectance_scale=") == "values in [0, 7e+04]; pass --reflectance-scale VALUE"
    assert cli_message("1 of 2 points\nhave NaN; pass drop_nonfinite=True to drop them") == (
        "1 of 2 points have NaN; pass --drop-nonfinite to drop them")
    assert cli_message("sensor columns=64 wide") == "sensor --columns 64 wide"  # the rule is textual
    assert cli_message("nothing to rewrite") == "nothing to rewrite"


def test_regression_samples_error_names_the_flag_for_captures_too(tmp_path, capsys):
    for inp in (tmp_path / "scan.bin", tmp_path / "capture.pcap"):
        rc, _, err = run(capsys, "upsample", inp, "-o", tmp_path / "out", "--model", "regression", "--samples", "2")
        assert rc == 2 and "samples=1" not in err
        assert_one_line_error(err, "--samples", "leave --samples out")


@pytest.mark.parametrize(
    "extra, needles",
    [
        (["--sensor", "hdl99"], ["unknown sensor 'hdl99'", "hdl32e"]),
        (["--checkpoint", "{tmp}/nowhere"], ["does not exist"]),
        (["--checkpoint", "{tmp}/empty"], ["no checkpoint found"]),
        (["--sensor", "hdl32e", "--ratio", "4"], ["64x64", "128-row", "--ratio 2"]),
        (["--sensor", "hdl32e", "--mode", "thin"], ["--mode sparse --ratio 2"]),
        (["--format", "xyz"], ["invalid choice", "xyz"]),
        (["--mode", "sparse", "--report"], ["--report", "--mode thin"]),
        (["--samples", "2"], ["uncertainty", "--format ply, pcd or npz"]),
        (["--samples", "1", "--format", "ply"], ["--samples must be an integer >= 2"]),
        (["--steps", "0"], ["--steps must be a positive integer"]),
    ],
)
def test_errors_are_one_line_exit_2_and_write_nothing(ckpt, tmp_path, capsys, extra, needles):
    (tmp_path / "empty").mkdir()
    extra = [e.replace("{tmp}", str(tmp_path)) for e in extra]
    if "--checkpoint" not in extra:
        extra += ["--checkpoint", str(ckpt)]
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "upsample", KITTI[0], "-o", out, *FAST, *extra)
    assert rc == 2
    assert_one_line_error(err, *needles)
    assert not out.exists()


def test_missing_default_model_is_a_clear_error(tmp_path, capsys, monkeypatch):
    from lidarup_jax.model import checkpoint

    monkeypatch.setattr(checkpoint, "_assets_root", lambda: tmp_path)
    with pytest.raises(FileNotFoundError, match="--checkpoint"):
        cli.default_checkpoint_path()
    rc, _, err = run(capsys, "upsample", KITTI[0], "-o", tmp_path / "out")
    assert rc == 2
    assert_one_line_error(err, "no default model", "--checkpoint")
    rc, _, err = run(capsys, "info")
    assert rc == 2
    assert_one_line_error(err, "no default model")


def test_default_checkpoint_path_is_inside_the_package():
    import lidarup_jax

    path = cli.default_checkpoint_path(must_exist=False)
    assert path == Path(lidarup_jax.__file__).parent / "assets" / "default_model"


def test_output_clashes_are_refused(ckpt, tmp_path, capsys):
    inputs = tmp_path / "in"
    inputs.mkdir()
    shutil.copy(NUSCENES, inputs / "a.pcd.bin")
    write_points(inputs / "a.bin", read_points(KITTI[0])[::50])
    rc, _, err = run(capsys, "upsample", inputs, "-o", tmp_path / "out", "--checkpoint", ckpt, *FAST)
    assert rc == 2
    assert_one_line_error(err, "would both be written to")
    rc, _, err = run(capsys, "upsample", inputs / "a.bin", "-o", inputs, "--checkpoint", ckpt, *FAST)
    assert rc == 2
    assert_one_line_error(err, "would overwrite the input")


def test_an_incompatible_checkpoint_config_names_the_problem(tmp_path, capsys):
    from lidarup_jax.model.checkpoint import save_checkpoint
    from lidarup_jax.model.denoiser import init_params

    config = dataclasses.replace(load_config("c"), name="tiny48", image=ImageSpec(height=48, width=32),
                                 model=ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1,
                                                   attention_levels=(False, False), num_groups=4, num_heads=2))
    path = tmp_path / "ckpt48"
    save_checkpoint(path, init_params(config, jax.random.key(1)))
    rc, _, err = run(capsys, "upsample", NUSCENES, "-o", tmp_path / "out", "--checkpoint", path, "--sensor", "hdl32e")
    assert rc == 2
    assert_one_line_error(err, "48x32", "32 beams")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------ show / info / convert


def test_show_writes_pictures_and_a_comparison(ckpt, tmp_path, capsys):
    out = tmp_path / "dense"
    rc, _, err = run(capsys, "upsample", NUSCENES, "-o", out, "--checkpoint", ckpt, "--sensor", "hdl32e",
                     "--samples", "2", "--batch-size", "1", "--steps", "2", "--format", "npz", "-q")
    assert rc == 0, err
    result = next(out.glob("*.npz"))
    pics = tmp_path / "pics"
    rc, stdout, err = run(capsys, "show", result, "-o", pics, "--sensor", "hdl32e", "--ratio", "2", "--width", "64",
                          "--compare", NUSCENES, result)
    assert rc == 0, err
    stem = result.name[: -len(".npz")]
    names = sorted(p.name for p in pics.iterdir())
    assert names == sorted(f"{stem}_{k}.png" for k in ("range", "bev", "view", "compare"))
    for p in pics.iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc, _, err = run(capsys, "show", tmp_path / "nope.bin", "-o", pics)
    assert rc == 1 and "nope.bin" in err and "Traceback" not in err


def test_show_uses_the_generated_flag_to_rebuild_the_dense_image(tmp_path):
    """Real beams go to rows 0, r, ...; generated points to the rows between."""
    from lidarup_jax.geometry.projection import denormalize, scan_to_image

    s = get_sensor("hdl32e")
    s = dataclasses.replace(s, image_spec=dataclasses.replace(s.image_spec, width=64))
    pts = read_points(NUSCENES)
    g = cli.plan_geometry(dataclasses.replace(load_config("c"), image=ImageSpec(height=64, width=64),
                                              model=ModelConfig(base_channels=8, channel_multipliers=(1, 2),
                                                                num_res_blocks=1, attention_levels=(False, False),
                                                                num_groups=4)), s)
    depth = np.full((64, 64), 20.0, np.float32)
    gen, _ = cli.generated_points(depth, np.full_like(depth, 0.3), np.ones((64, 64), bool), np.zeros_like(depth), g)
    cloud = np.concatenate([pts, gen])
    flag = np.r_[np.zeros(len(pts)), np.ones(len(gen))]
    img = cli.compose_dense_image(cloud, flag, s, 2)
    np.testing.assert_array_equal(img[::2], scan_to_image(pts, s))
    d, _, valid = denormalize(img[1::2], s)
    assert valid.all()
    np.testing.assert_allclose(d, 20.0, rtol=1e-5)


def test_info_prints_config_and_parameter_count(ckpt, capsys):
    from lidarup_jax.model.checkpoint import restore_params
    from lidarup_jax.model.params import count_parameters

    n = count_parameters(restore_params(ckpt))
    rc, stdout, err = run(capsys, "info", ckpt)
    assert rc == 0, err
    assert "micro-cli" in stdout and f"{n:,}" in stdout and "64x64" in stdout and "random test weights" in stdout
    assert "prior none" in stdout and "eps-prediction, ancestral sampler" in stdout
    rc, stdout, _ = run(capsys, "info", ckpt, "--json")
    info = json.loads(stdout)
    assert info["parameters"] == n and info["step"] == 7 and info["config"]["image"]["height"] == 64


def test_convert_r2dm_delegates_and_reports_errors(tmp_path, capsys):
    from lidarup_jax.model.checkpoint import restore_params

    out = tmp_path / "converted"
    rc, stdout, err = run(capsys, "convert-r2dm", R2DM_PTH, out)
    assert rc == 0, err
    assert restore_params(out).config.image.height == 64
    rc, _, err = run(capsys, "convert-r2dm", R2DM_PTH, out)  # same step again
    assert rc == 2
    assert_one_line_error(err, "already holds")
    rc, _, err = run(capsys, "convert-r2dm", tmp_path / "none.pth", tmp_path / "x")
    assert rc == 2
    assert_one_line_error(err, "none.pth")
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a zip")
    rc, _, err = run(capsys, "convert-r2dm", bad, tmp_path / "y")
    assert rc == 2 and "bad.pth" in err and "Traceback" not in err
    assert not (tmp_path / "y").exists()


def test_help_documents_both_modes(capsys):
    rc, stdout, _ = run(capsys, "upsample", "--help")
    assert rc == 0
    for words in ("--mode sparse", "--mode thin", "interpolated", "uncertainty", "--samples"):
        assert words in stdout
    rc, _, err = run(capsys, "frobnicate")
    assert rc == 2 and len(err.strip().splitlines()) == 1


def test_compile_cache_dir_choice(tmp_path):
    assert cli.compile_cache_dir("off", {}) is None
    assert cli.compile_cache_dir(None, {"LIDARUP_COMPILE_CACHE": "0"}) is None
    assert cli.compile_cache_dir(None, {"LIDARUP_COMPILE_CACHE": str(tmp_path)}) == tmp_path
    assert cli.compile_cache_dir(None, {"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "lidarup-jax" / "xla"


def test_packaged_regression_model_upsamples_a_real_scan_in_one_pass(tmp_path, capsys):
    """`--model regression`: the packaged one-pass model; the kept rows' points come back bit for
    bit, generated points land on generated rows, and --mode thin --report beats nothing worse
    than the scan's own rows allow (its depth MAE is printed)."""
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "upsample", KITTI[0], "-o", out, "--model", "regression", "--mode", "thin", "--ratio", "4",
                          "--report")  # fmt: skip
    assert rc == 0, err
    assert "depth MAE" in stdout
    pts_in, pts_out = read_points(KITTI[0]), read_points(out / KITTI[0].name)
    rows_in, _, keep_in = pixel_indices(pts_in, get_sensor("hdl64e"))
    kept = pts_in[keep_in & (rows_in % 4 == 0)]
    np.testing.assert_array_equal(pts_out[: len(kept)], kept)
    assert len(pts_out) > 2 * len(kept)  # the generated rows are filled (less the predicted ray drop)
    rc, _, err = run(capsys, "upsample", KITTI[0], "-o", tmp_path / "o2", "--model", "regression", "--samples", "2")
    assert rc == 2
    assert_one_line_error(err, "--samples", "deterministic")


def test_retired_student_model_says_why_and_writes_nothing(tmp_path, capsys):
    """`--model student` (retired in issue 29) is a one-line usage error naming the reason and the
    model to use instead; other unknown names get argparse's invalid-choice message."""
    from lidarup_jax.model.checkpoint import SHIPPED_MODELS

    assert "student" not in SHIPPED_MODELS and set(cli.PACKAGED_MODELS) == set(SHIPPED_MODELS)
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, "upsample", KITTI[0], "-o", out, "--model", "student")
    assert rc == 2 and stdout == ""
    assert_one_line_error(err, "--model", "'student'", "retired", "1 step", "--model diffusion")
    assert not out.exists()
    rc, _, err = run(capsys, "upsample", KITTI[0], "-o", out, "--model", "teacher")
    assert rc == 2
    assert_one_line_error(err, "invalid choice", "teacher", "diffusion", "regression")
    assert not out.exists()


def test_dense_keeps_the_points_a_model_would_drop(tmp_path, capsys):
    """`--dense`: the regression model says "no return" nowhere on the generated rows, so the
    dense cloud holds every point of the default one and more."""
    outs = {}
    for name, extra in (("sensor", ()), ("dense", ("--dense",))):
        out = tmp_path / name
        rc, _, err = run(capsys, "upsample", KITTI[0], "-o", out, "--model", "regression", "--mode", "thin", "--ratio", "4", *extra)
        assert rc == 0, err
        outs[name] = read_points(out / KITTI[0].name)
    assert len(outs["dense"]) > len(outs["sensor"])
