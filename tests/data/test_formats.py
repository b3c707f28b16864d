"""Point-cloud file formats: round trips, real files, detection rules and every error path."""

import os
from pathlib import Path

import numpy as np
import pytest

from lidarup_jax.data import formats as F
from lidarup_jax.data.formats import PointCloudFormatError

LIDAR = Path(__file__).parent.parent / "fixtures" / "lidar"
KITTI = LIDAR / "kitti_hdl64e" / "odometry00_000000.bin"
NUSCENES = next((LIDAR / "nuscenes_hdl32e").glob("*.pcd.bin"))
OUSTER = next((LIDAR / "ouster").glob("*.npz"))


def cloud(n=50, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(0, 20, (n, 3))
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 1))], axis=1).astype(np.float32)


def leftovers(folder: Path) -> list:
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]


# ---------------------------------------------------------------------------- real files


def test_read_real_kitti():
    pts = F.read_points(KITTI)
    np.testing.assert_array_equal(pts, np.fromfile(KITTI, dtype=np.float32).reshape(-1, 4))
    np.testing.assert_array_equal(F.read_kitti_bin(KITTI), pts)
    assert pts.dtype == np.float32


def test_read_real_nuscenes():
    raw = np.fromfile(NUSCENES, dtype=np.float32).reshape(-1, 5)
    pts = F.read_points(NUSCENES)
    assert pts.shape == (34688, 4) and pts.dtype == np.float32
    np.testing.assert_array_equal(pts[:, :3], raw[:, :3])
    np.testing.assert_allclose(pts[:, 3], raw[:, 3] / 255.0, rtol=1e-6)
    fields = F.read_fields(NUSCENES)
    np.testing.assert_array_equal(fields["ring"], raw[:, 4])
    np.testing.assert_array_equal(F.read_nuscenes_bin(NUSCENES), pts)


def test_nuscenes_detected_without_pcd_name(tmp_path):
    plain = tmp_path / "sweep.bin"  # 34688 points: 693760 bytes is a multiple of 16 and 20
    plain.write_bytes(NUSCENES.read_bytes())
    assert F.read_points(plain).shape == (34688, 4)
    np.testing.assert_array_equal(F.read_points(plain), F.read_points(NUSCENES))
    # and columns=4 forces the KITTI reading (which then fails the reflectance check)
    with pytest.raises(PointCloudFormatError, match="sweep.bin.*outside \\[0, 1\\]"):
        F.read_points(plain, columns=4)


def test_kitti_with_size_divisible_by_20_stays_kitti(tmp_path):
    pts = cloud(100)  # 1600 bytes: a multiple of both 16 and 20
    path = tmp_path / "scan.bin"
    F.write_points(path, pts)
    np.testing.assert_array_equal(F.read_points(path), pts)


def test_ambiguous_bin_asks_for_columns(tmp_path):
    rec = np.full((20, 4), 7.5, np.float32)  # reflectance 7.5, and as 5 columns no rings
    rec[:, 0] = np.linspace(-3, 3, 20)
    path = tmp_path / "odd.bin"
    rec.tofile(path)
    with pytest.raises(PointCloudFormatError, match="odd.bin.*columns=4 or columns=5"):
        F.read_points(path)


def test_a_packed_non_float_bin_is_refused_not_read_as_garbage(tmp_path):
    # NCLT-like records (uint16 x, y, z + uint8 intensity, label), 8 bytes each: 34 of them = 272 bytes,
    # a multiple of 16 but not of 20, so only the content tells it is not KITTI float32
    rng = np.random.default_rng(0)
    packed = np.zeros(34, dtype=[("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
    for f in ("x", "y", "z"):
        packed[f] = rng.integers(20000, 45000, 34)
    packed["i"], packed["l"] = rng.integers(0, 255, 34), rng.integers(0, 40, 34)
    path = tmp_path / "nclt.bin"
    packed.tofile(path)
    with pytest.raises(PointCloudFormatError, match=r"nclt.bin.*not a KITTI float32 .* lie 0.1–1000 m"):
        F.read_points(path)
    ok = cloud(34)  # the same size as a real KITTI scan reads as before
    ok.astype("<f4").tofile(path)
    np.testing.assert_array_equal(F.read_points(path), ok)


def test_read_real_ouster_npz():
    with np.load(OUSTER) as z:
        valid = z["range_mm"] > 0
        xyz, refl = z["xyz"][valid], z["reflectivity"][valid]
    pts = F.read_points(OUSTER)
    assert pts.shape == (int(valid.sum()), 4)
    np.testing.assert_array_equal(pts[:, :3], xyz)
    np.testing.assert_allclose(pts[:, 3], refl / 255.0, rtol=1e-6)
    assert "range_mm" in F.read_fields(OUSTER)


# ---------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", ["a.bin", "a.pcd", "a.ply", "a.npy", "a.npz"])
def test_round_trip_each_format(tmp_path, name):
    pts = cloud()
    path = tmp_path / name
    F.write_points(path, pts)
    back = F.read_points(path)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, pts)
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("name", ["a.pcd", "a.ply"])
def test_ascii_round_trip(tmp_path, name):
    pts = cloud()
    path = tmp_path / name
    F.write_points(path, pts, binary=False)
    assert b"ascii" in path.read_bytes()[:300]
    np.testing.assert_array_equal(F.read_points(path), pts)


@pytest.mark.parametrize("name, binary", [("a.pcd", True), ("a.pcd", False), ("a.ply", True), ("a.ply", False), ("a.npz", True)])
def test_extra_fields_round_trip(tmp_path, name, binary):
    pts = cloud(30)
    extras = {
        "uncertainty": np.linspace(0, 2, 30).astype(np.float32),
        "label": np.arange(30, dtype=np.uint16),
        "score": np.linspace(-1, 1, 30),
        "count": np.arange(30, dtype=np.int64) - 5,
    }
    path = tmp_path / name
    F.write_points(path, pts, extra_fields=extras, binary=binary)
    fields = F.read_fields(path)
    for key, value in extras.items():
        np.testing.assert_array_equal(fields[key], value)
    np.testing.assert_array_equal(F.read_points(path), pts)


def test_nuscenes_write_round_trip(tmp_path):
    pts = cloud(40)
    pts[:, 3] = np.round(pts[:, 3] * 255) / 255
    ring = np.arange(40) % 32
    path = tmp_path / "x.pcd.bin"
    F.write_points(path, pts, extra_fields={"ring": ring})
    assert path.stat().st_size == 40 * 20
    np.testing.assert_allclose(F.read_points(path), pts, atol=1e-6)
    np.testing.assert_array_equal(F.read_fields(path)["ring"], ring)
    with pytest.raises(PointCloudFormatError, match="'ring'"):
        F.write_points(tmp_path / "y.pcd.bin", pts)


def test_empty_clouds_in_formats_with_headers(tmp_path):
    for name in ("e.pcd", "e.ply", "e.npz", "e.npy"):
        F.write_points(tmp_path / name, np.zeros((0, 4), np.float32))
        assert F.read_points(tmp_path / name).shape == (0, 4)
    with pytest.raises(PointCloudFormatError, match="empty KITTI"):
        F.write_points(tmp_path / "e.bin", np.zeros((0, 4), np.float32))


def test_plyfile_reads_our_ply_and_we_read_its(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    pts = cloud(25)
    unc = np.linspace(0, 1, 25).astype(np.float32)
    for binary in (True, False):
        path = tmp_path / f"ours_{binary}.ply"
        F.write_points(path, pts, extra_fields={"uncertainty": unc}, binary=binary)
        vertex = plyfile.PlyData.read(str(path))["vertex"]
        got = np.stack([vertex["x"], vertex["y"], vertex["z"], vertex["intensity"]], axis=1)
        np.testing.assert_array_equal(got, pts)
        np.testing.assert_array_equal(vertex["uncertainty"], unc)
    # plyfile writes big-endian binary with a face element after the vertices
    table = np.empty(25, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("reflectance", "f8")])
    for k, name in enumerate(("x", "y", "z", "reflectance")):
        table[name] = pts[:, k]
    faces = np.array([([0, 1, 2],), ([2, 3, 4],)], dtype=[("vertex_indices", "i4", (3,))])
    data = plyfile.PlyData([plyfile.PlyElement.describe(table, "vertex"), plyfile.PlyElement.describe(faces, "face")],
                           byte_order=">")
    theirs = tmp_path / "theirs.ply"
    data.write(str(theirs))
    np.testing.assert_array_equal(F.read_points(theirs), pts)


def test_handwritten_ascii_pcd_with_extra_and_multi_count_fields(tmp_path):
    path = tmp_path / "hand.pcd"
    path.write_text(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb i normal _\nSIZE 4 4 4 4 1 4 4\n"
        "TYPE F F F U U F F\nCOUNT 1 1 1 1 1 2 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        "POINTS 2\nDATA ascii\n1.5 2 3 255 51 0.1 0.2 9\n-4 5 6e1 0 255 0.3 0.4 9\n"
    )
    pts = F.read_points(path)
    np.testing.assert_allclose(pts, [[1.5, 2, 3, 0.2], [-4, 5, 60, 1.0]], rtol=1e-6)
    fields = F.read_fields(path)
    assert fields["i"].dtype == np.uint8 and set(fields) == {"x", "y", "z", "rgb", "i", "normal_0", "normal_1"}
    np.testing.assert_allclose(fields["normal_1"], [0.2, 0.4], rtol=1e-6)


def test_binary_pcd_with_uint16_intensity_and_nans(tmp_path):
    table = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<u2")])
    table["x"] = [1, np.nan, 3]
    table["intensity"] = [0, 65535, 32768]
    header = ("VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 2\nTYPE F F F U\nCOUNT 1 1 1 1\n"
              "WIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary\n").encode()
    path = tmp_path / "organised.pcd"
    path.write_bytes(header + table.tobytes())
    with pytest.raises(PointCloudFormatError, match="organised.pcd: 1 of 3 points have NaN/inf.*drop_nonfinite"):
        F.read_points(path)
    pts = F.read_points(path, drop_nonfinite=True)
    np.testing.assert_allclose(pts[:, 0], [1, 3])
    np.testing.assert_allclose(pts[:, 3], [0, 32768 / 65535], rtol=1e-6)


def test_reflectance_scaling_rules(tmp_path):
    pts = cloud(10)
    path = tmp_path / "r.npz"
    np.savez(path, xyz=pts[:, :3], intensity=(pts[:, 3] * 255).astype(np.float32))
    np.testing.assert_allclose(F.read_points(path)[:, 3], pts[:, 3], rtol=1e-5)
    np.testing.assert_allclose(F.read_points(path, reflectance_scale=1 / 510)[:, 3], pts[:, 3] / 2, rtol=1e-5)
    np.savez(path, xyz=pts[:, :3], intensity=np.full(10, 1e6, np.float32))
    with pytest.raises(PointCloudFormatError, match="r.npz.*reflectance_scale"):
        F.read_points(path)
    np.savez(path, xyz=pts[:, :3])
    with pytest.raises(PointCloudFormatError, match="no reflectance field.*fill_reflectance"):
        F.read_points(path)
    assert np.all(F.read_points(path, fill_reflectance=0.0)[:, 3] == 0)
    np.save(tmp_path / "three.npy", pts[:, :3])
    with pytest.raises(PointCloudFormatError, match="no reflectance"):
        F.read_points(tmp_path / "three.npy")


# ---------------------------------------------------------------------------- errors


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


PCD_HEAD = "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 4\nHEIGHT 1\nPOINTS 4\n"


@pytest.mark.parametrize(
    "name, data, match",
    [
        ("trunc.bin", np.zeros(9, np.float32).tobytes(), "multiple of neither 16"),
        ("trunc.pcd.bin", np.zeros(8, np.float32).tobytes(), "not a multiple of the 20-byte"),
        ("odd.bin", b"\x00" * 18, "whole number of float32"),
        ("empty.bin", b"", "empty file"),
        ("empty.pcd", b"", "empty file"),
        ("empty.npy", b"", "empty file"),
        ("nofields.pcd", b"VERSION 0.7\nSIZE 4\nTYPE F\nPOINTS 1\nDATA ascii\n1\n", "no FIELDS"),
        ("mismatch.pcd", b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "FIELDS/SIZE/TYPE/COUNT"),
        ("badtype.pcd", b"FIELDS x y z\nSIZE 4 4 2\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "unsupported TYPE F SIZE 2"),
        ("noend.pcd", b"FIELDS x y z\nSIZE 4 4 4", "ended before"),
        ("lzf.pcd", (PCD_HEAD + "DATA binary_compressed\n").encode() + b"\x00" * 8, "binary_compressed"),
        ("short.pcd", (PCD_HEAD + "DATA binary\n").encode() + b"\x00" * 60, "truncated binary PCD: 4 points need 64"),
        ("shortascii.pcd", (PCD_HEAD + "DATA ascii\n1 2 3 0\n").encode(), "truncated ASCII PCD"),
        ("nan_word.pcd", (PCD_HEAD.replace("WIDTH 4", "WIDTH 1").replace("POINTS 4", "POINTS 1") + "DATA ascii\n1 2 three 0\n").encode(), "not a number"),
        ("bad.ply", b"plx\nformat ascii 1.0\nend_header\n", "not a PLY file"),
        ("fmt.ply", b"ply\nformat binary_middle_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n", "bad format line"),
        ("novert.ply", b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n", "no 'vertex'"),
        ("short.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                      b"property float z\nproperty float intensity\nend_header\n" + b"\x00" * 40, "truncated binary PLY"),
        ("listvert.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar float x\nend_header\n1 2\n", "list properties"),
        ("junk.npy", b"this is not numpy", "not a readable numpy file"),
        ("cols.npy", None, "shape \\(N, >=4\\)"),
        ("nopoints.npz", None, "needs an array 'points'"),
        ("scan.xyz", b"1 2 3\n", "unknown point-cloud extension"),
    ],
)
def test_read_errors_name_the_file_and_problem(tmp_path, name, data, match):
    path = tmp_path / name
    if name == "cols.npy":
        np.save(path, np.zeros((5, 2), np.float32))
    elif name == "nopoints.npz":
        np.savez(path, something=np.zeros(3))
    else:
        _write(path, data)
    with pytest.raises(PointCloudFormatError, match=match) as err:
        F.read_points(path)
    assert str(err.value).startswith(str(path))
    assert isinstance(err.value, ValueError) and err.value.path == str(path)


def test_missing_file_error(tmp_path):
    with pytest.raises(PointCloudFormatError, match="no such file"):
        F.read_points(tmp_path / "missing.pcd")


@pytest.mark.parametrize(
    "points, extra, fmt, match",
    [
        (np.zeros((3, 5), np.float32), None, None, "shape \\(N, 4\\)"),
        (np.zeros((3, 3), np.float32), None, None, "shape \\(N, 4\\)"),
        (np.array([[0, 0, np.nan, 0.5]], np.float32), None, None, "NaN/inf"),
        (np.array([[0, 0, 1, 3.0]], np.float32), None, None, "reflectance .* \\[0, 1\\]"),
        (np.zeros((3, 4), np.float32), {"u": np.zeros(4)}, None, "shape \\(3,\\)"),
        (np.zeros((3, 4), np.float32), {"intensity": np.zeros(3)}, None, "bad extra field name"),
        (np.zeros((3, 4), np.float32), {"bad name": np.zeros(3)}, None, "bad extra field name"),
        (np.zeros((3, 4), np.float32), {"u": np.array([0, np.inf, 0])}, None, "NaN/inf"),
        (np.zeros((3, 4), np.float32), {"u": np.zeros(3)}, "kitti", "extra fields"),
        (np.zeros((3, 4), np.float32), {"u": np.zeros(3)}, "npy", "extra fields"),
        (np.zeros((3, 4), np.float32), None, "las", "unknown format 'las'"),
    ],
)
def test_write_errors(tmp_path, points, extra, fmt, match):
    path = tmp_path / "out.pcd"
    with pytest.raises(PointCloudFormatError, match=match) as err:
        F.write_points(path, points, fmt=fmt, extra_fields=extra)
    assert str(path) in str(err.value)
    assert not path.exists() and leftovers(tmp_path) == []


def test_write_unknown_extension(tmp_path):
    with pytest.raises(PointCloudFormatError, match="unknown point-cloud extension"):
        F.write_points(tmp_path / "out.las", cloud())


def test_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "scan.npz"
    F.write_points(path, cloud(seed=1))
    before = path.read_bytes()

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(OSError, match="disk full"):
        F.write_points(path, cloud(seed=2))
    assert path.read_bytes() == before  # the old file is untouched
    assert leftovers(tmp_path) == []
    mask = os.umask(0)
    os.umask(mask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~mask  # permissions of a normally created file


def test_detect_format():
    assert F.detect_format("a/b/X.PCD.BIN") == "nuscenes"
    assert F.detect_format("x.bin") == "bin"
    assert F.detect_format("x.ply") == "ply"
    with pytest.raises(PointCloudFormatError, match="x.las"):
        F.detect_format("x.las")
