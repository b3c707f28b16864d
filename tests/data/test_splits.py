"""The packaged scene split (kitti_split.tsv), its rules, and gathering verified copies."""

import hashlib
from collections import Counter, defaultdict

import pytest

from experiments import gather_real
from lidarup_jax.data import splits

HEADER = "\t".join(splits.COLUMNS)


def _line(file, part, scene, frame, data: bytes, licence="CC BY-NC-SA 3.0", source="owner/repo@abc:x.bin"):
    sha = hashlib.sha256(data).hexdigest()
    return "\t".join([file, part, scene, str(frame), sha, str(len(data) // 16), licence, source])


def _fake_scans(root, specs):
    """specs: [(relative file, part, scene, n_points)] -> split text; writes the files under root."""
    lines = ["# test split", HEADER]
    for i, (file, part, scene, n) in enumerate(specs):
        data = bytes((i + j) % 251 for j in range(16 * n))
        (root / file).parent.mkdir(parents=True, exist_ok=True)
        (root / file).write_bytes(data)
        lines.append(_line(file, part, scene, i, data))
    return "\n".join(lines) + "\n"


SPECS = [("a/s0.bin", "train", "drive_a", 3), ("a/s1.bin", "train", "drive_a", 4), ("b/s2.bin", "val", "drive_b", 2),
         ("c/s3.bin", "test", "drive_c", 5)]  # fmt: skip


def test_packaged_split_obeys_the_issue_rules():
    entries = splits.read_split()
    parts = Counter(e.part for e in entries)
    assert set(parts) == set(splits.PARTS) and sum(parts.values()) == len(entries) >= 24
    scenes = defaultdict(set)
    for e in entries:
        scenes[e.scene].add(e.part)
        assert e.file.endswith(".bin") and "velodyne_reduced" not in e.file and "kitti_reduced" not in e.file
    assert all(len(p) == 1 for p in scenes.values())
    for part in ("val", "test"):
        chosen = [e for e in entries if e.part == part]
        assert len(chosen) >= 4 and len({e.scene for e in chosen}) >= 3
    by_file = {e.file.rsplit("/", 1)[-1]: e for e in entries}
    # the shipped model's training drive (odometry 00) is in train, with the scancontext frames of seq 00
    assert {by_file[f].part for f in ("odometry00_000000.bin", "scancontext_00_000094.bin", "scancontext_000095.bin")} == {"train"}
    # drive 0046 (planefinding + openpcdet 3) is one scene; the 5 horizon frames are one scene
    assert by_file["planefinding_0000000000.bin"].scene == by_file["openpcdet_train000003.bin"].scene
    assert len({by_file[f"horizon_000000000{i}.bin"].scene for i in range(5)}) == 1
    assert parts["train"] / len(entries) >= 0.5


def test_split_files_lists_a_part_in_file_order(tmp_path):
    entries = splits.parse_split(_fake_scans(tmp_path, SPECS))
    assert [p.name for p in splits.split_files("train", tmp_path, entries=entries)] == ["s0.bin", "s1.bin"]
    (tmp_path / "b" / "s2.bin").unlink()
    with pytest.raises(splits.SplitError, match="split_files: 1 val scan"):
        splits.split_files("val", tmp_path, entries=entries)
    with pytest.raises(splits.SplitError, match="unknown part 'dev'"):
        splits.split_files("dev", tmp_path, entries=entries)


def test_a_subset_spreads_over_the_scenes(tmp_path):
    specs = [("a/s0.bin", "train", "drive_a", 1), ("a/s1.bin", "train", "drive_a", 1), ("a/s2.bin", "train", "drive_a", 1),
             ("b/s3.bin", "train", "drive_b", 1), ("c/s4.bin", "train", "drive_c", 1), ("b/s5.bin", "train", "drive_b", 1)]  # fmt: skip
    entries = splits.parse_split(_fake_scans(tmp_path, specs))
    names = lambda n: [p.name for p in splits.split_files("train", tmp_path, entries=entries, count=n)]  # noqa: E731
    assert names(3) == ["s0.bin", "s3.bin", "s4.bin"]  # one per scene first, in file order
    assert names(5) == ["s0.bin", "s1.bin", "s3.bin", "s4.bin", "s5.bin"]
    assert names(6) == [f"s{i}.bin" for i in range(6)]
    packaged = [e for e in splits.read_split() if e.part == "train"]
    scenes = {e.scene for e in packaged}
    assert {e.scene for e in splits.spread_over_scenes(packaged, len(scenes))} == scenes  # one scan of each scene
    for bad in (0, 7):
        with pytest.raises(splits.SplitError, match="spread_over_scenes: count must be 1..6"):
            splits.split_files("train", tmp_path, entries=entries, count=bad)


def test_a_scene_in_two_parts_is_refused(tmp_path):
    text = _fake_scans(tmp_path, SPECS[:2] + [("b/s2.bin", "val", "drive_a", 2)])
    with pytest.raises(splits.SplitError, match="drive_a in train, val"):
        splits.parse_split(text)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace("\tframe\t", "\tframe_no\t"), "lacks column"),
        (lambda t: t.replace("\ttrain\t", "\tdev\t", 1), "unknown part 'dev'"),
        (lambda t: t + t.splitlines()[-1] + "\n", "listed more than once"),
        (lambda t: t.replace("a/s0.bin", "/abs/s0.bin"), "relative POSIX path"),
    ],
)
def test_bad_split_files_are_refused(tmp_path, edit, message):
    text = edit(_fake_scans(tmp_path, SPECS))
    path = tmp_path / "split.tsv"
    path.write_text(text)
    with pytest.raises(splits.SplitError, match=message):
        splits.read_split(path)


def test_gather_copies_verifies_and_writes_provenance(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    entries = splits.parse_split(_fake_scans(src, SPECS))
    out = splits.gather(src, dst, parts=("train", "val"), entries=entries)
    assert [p.relative_to(dst).as_posix() for p in out] == ["a/s0.bin", "a/s1.bin", "b/s2.bin"]
    assert (dst / "a/s1.bin").read_bytes() == (src / "a/s1.bin").read_bytes()
    assert not (dst / "c").exists()
    prov = (dst / "PROVENANCE.tsv").read_text()
    assert "CC BY-NC-SA 3.0" in prov and HEADER in prov and "owner/repo@abc:x.bin" in prov
    assert splits.parse_split(prov) == tuple(e for e in entries if e.part != "test")
    log = []
    splits.gather(src, dst, parts=("train",), entries=entries, log=log.append)
    assert log == ["kept a/s0.bin (train, drive_a)", "kept a/s1.bin (train, drive_a)"]


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: p.unlink(), "missing"),
        (lambda p: p.write_bytes(p.read_bytes()[:-16]), "truncated, 48 bytes, expected 64"),
        (lambda p: p.write_bytes(bytes(64)), "does not match"),
    ],
)
def test_gather_refuses_a_bad_source_and_copies_nothing(tmp_path, damage, message):
    src, dst = tmp_path / "src", tmp_path / "dst"
    entries = splits.parse_split(_fake_scans(src, SPECS))
    damage(src / "a/s1.bin")
    with pytest.raises(splits.SplitError, match=message):
        splits.gather(src, dst, entries=entries)
    assert not dst.exists()


def test_gather_real_cli(tmp_path, capsys):
    src, dst = tmp_path / "src", tmp_path / "dst"
    (tmp_path / "split.tsv").write_text(_fake_scans(src, SPECS))
    argv = ["--from", str(src), "--to", str(dst), "--split", str(tmp_path / "split.tsv"), "--quiet"]
    assert gather_real.main(argv) == 0
    assert "gathered 4 scans" in capsys.readouterr().out and (dst / "c/s3.bin").is_file()
    (src / "b/s2.bin").write_bytes(b"\0" * 16)
    assert gather_real.main(argv[:3] + [str(tmp_path / "other")] + argv[4:]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gather_real: 1 bad source file") and "b/s2.bin: truncated" in err
