"""The scene split of the real KITTI HDL-64E scans: train / val / test, kept as package data.

``kitti_split.tsv`` (beside this module) lists every full 360° KITTI HDL-64E scan this project
uses, one line per file, with the part it belongs to and the scene (drive) it was recorded in::

    entries = read_split()                                  # tuple of SplitEntry
    train = split_files("train", "/path/to/lidar")          # [Path, ...] in the file's order
    gather("/path/to/lidar", "data/real")                   # copy + verify + PROVENANCE.tsv

Rules the file obeys (checked by `validate_split`, so a hand edit that breaks them fails on
read): whole scenes go to one part (no scene in two parts); every file is listed once; the parts
are ``train`` (fitting), ``val`` (every choice of recipe, checkpoint, sampler and step count)
and ``test`` (scored once at the end; nothing is chosen on it, and the generator's calibration
does not use it). The shipped model's training drive (KITTI odometry sequence 00) is in train.

Columns: ``file`` (path relative to the folder the scans live in, POSIX separators), ``part``,
``scene``, ``frame`` (frame number within the scene), ``sha256`` (of the file's bytes),
``points`` (KITTI ``.bin``: file size / 16), ``licence``, ``source`` (``repo@commit:path`` it
was taken from). Lines starting with ``#`` are comments.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import os
import shutil
import tempfile
from collections import Counter, defaultdict
from importlib import resources
from pathlib import Path, PurePosixPath
from typing import Iterable, Optional, Sequence

__all__ = [
    "PARTS",
    "COLUMNS",
    "SplitEntry",
    "SplitError",
    "default_split_path",
    "read_split",
    "parse_split",
    "validate_split",
    "split_files",
    "verify_file",
    "gather",
    "provenance_text",
]

PARTS = ("train", "val", "test")
COLUMNS = ("file", "part", "scene", "frame", "sha256", "points", "licence", "source")
BYTES_PER_POINT = 16  # KITTI .bin: float32 x, y, z, reflectance
_CHUNK = 1 << 20


class SplitError(ValueError):
    """A split file that breaks its rules, or a scan that does not match its line."""


@dataclasses.dataclass(frozen=True)
class SplitEntry:
    """One scan of the split (one line of ``kitti_split.tsv``).

    Attributes:
      file: path relative to the scans' folder (POSIX), e.g. ``kitti_hdl64e/odometry00_000000.bin``.
      part: one of `PARTS`.
      scene: drive / place id; frames of one scene are never split across parts.
      frame: frame number within the scene.
      sha256: hex digest of the file's bytes.
      points: number of points (file size / 16 bytes).
      licence: data licence line; source: ``repo@commit:path`` of the public copy.
    """

    file: str
    part: str
    scene: str
    frame: int
    sha256: str
    points: int
    licence: str
    source: str

    @property
    def size_bytes(self) -> int:
        """Expected file size in bytes (KITTI ``.bin``)."""
        return self.points * BYTES_PER_POINT


def default_split_path() -> Path:
    """The packaged ``kitti_split.tsv``."""
    return Path(str(resources.files("lidarup_jax.data").joinpath("kitti_split.tsv")))


def _entry(row: dict, line: int, where: str) -> SplitEntry:
    try:
        frame, points = int(row["frame"]), int(row["points"])
    except (TypeError, ValueError) as exc:
        raise SplitError(f"read_split: {where} line {line}: frame and points must be integers ({exc})") from None
    digest = (row["sha256"] or "").strip().lower()
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        raise SplitError(f"read_split: {where} line {line}: sha256 must be 64 hex digits, got {row['sha256']!r}")
    file = (row["file"] or "").strip()
    posix = PurePosixPath(file)
    if not file or posix.is_absolute() or ".." in posix.parts or "\\" in file:
        raise SplitError(f"read_split: {where} line {line}: file must be a relative POSIX path, got {file!r}")
    if points < 1:
        raise SplitError(f"read_split: {where} line {line}: points must be >= 1, got {points}")
    return SplitEntry(
        file=file, part=row["part"].strip(), scene=row["scene"].strip(), frame=frame, sha256=digest,
        points=points, licence=row["licence"].strip(), source=row["source"].strip(),
    )  # fmt: skip


def parse_split(text: str, where: str = "split") -> tuple[SplitEntry, ...]:
    """Entries of a split given as TSV text (header line required; ``#`` lines ignored)."""
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise SplitError(f"read_split: {where} has no header line")
    reader = csv.DictReader(io.StringIO("\n".join(lines)), delimiter="\t", quoting=csv.QUOTE_NONE)
    missing = [c for c in COLUMNS if c not in (reader.fieldnames or ())]
    if missing:
        raise SplitError(f"read_split: {where} lacks column(s) {missing}; need {list(COLUMNS)}")
    entries = []
    for i, row in enumerate(reader, start=2):
        if None in row or any(row[c] is None for c in COLUMNS):
            raise SplitError(f"read_split: {where} line {i}: expected {len(reader.fieldnames)} tab-separated fields")
        entries.append(_entry(row, i, where))
    return validate_split(entries)


def read_split(path: Optional[os.PathLike | str] = None) -> tuple[SplitEntry, ...]:
    """Read and validate a split file (default: the packaged ``kitti_split.tsv``).

    Returns:
      tuple of `SplitEntry` in file order.
    Raises:
      SplitError (a ValueError): unreadable file, missing column, bad value, unknown part, a
        file listed twice, or a scene in two parts.
    """
    path = default_split_path() if path is None else Path(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise SplitError(f"read_split: cannot read {path}: {exc.strerror or exc}") from None
    return parse_split(text, where=Path(path).name)


def validate_split(entries: Iterable[SplitEntry]) -> tuple[SplitEntry, ...]:
    """Check the split's rules; returns the entries as a tuple.

    Raises:
      SplitError: an unknown part, an empty scene name, a file listed twice, or a scene whose
        scans sit in more than one part (the message names the scene and its parts).
    """
    entries = tuple(entries)
    for e in entries:
        if e.part not in PARTS:
            raise SplitError(f"validate_split: {e.file}: unknown part {e.part!r}; known: {', '.join(PARTS)}")
        if not e.scene:
            raise SplitError(f"validate_split: {e.file}: empty scene")
    twice = [f for f, n in Counter(e.file for e in entries).items() if n > 1]
    if twice:
        raise SplitError(f"validate_split: file(s) listed more than once: {twice}")
    parts = defaultdict(set)
    for e in entries:
        parts[e.scene].add(e.part)
    leaks = {s: sorted(p) for s, p in parts.items() if len(p) > 1}
    if leaks:
        detail = "; ".join(f"{s} in {', '.join(p)}" for s, p in sorted(leaks.items()))
        raise SplitError(f"validate_split: scene(s) in more than one part: {detail}")
    return entries


def _select(part: str, entries: Optional[Sequence[SplitEntry]]) -> list[SplitEntry]:
    if part not in PARTS:
        raise SplitError(f"split_files: unknown part {part!r}; known: {', '.join(PARTS)}")
    entries = read_split() if entries is None else validate_split(entries)
    return [e for e in entries if e.part == part]


def spread_over_scenes(entries: Sequence[SplitEntry], count: int) -> tuple[SplitEntry, ...]:
    """The first ``count`` scans taken round-robin over the scenes of ``entries``.

    Scenes are visited in order of first appearance and each scene's scans in frame order, so a
    smaller subset holds as many scenes as it can (for curves of error against the amount of
    real data). The result keeps the order of ``entries``.

    Raises:
      SplitError: ``count`` < 1 or more than there are entries.
    """
    entries = tuple(entries)
    if not 1 <= count <= len(entries):
        raise SplitError(f"spread_over_scenes: count must be 1..{len(entries)}, got {count}")
    by_scene: dict[str, list[SplitEntry]] = {}
    for e in entries:
        by_scene.setdefault(e.scene, []).append(e)
    queues = [sorted(group, key=lambda e: e.frame) for group in by_scene.values()]
    chosen: set[str] = set()
    while len(chosen) < count:
        for queue in queues:
            if queue and len(chosen) < count:
                chosen.add(queue.pop(0).file)
    return tuple(e for e in entries if e.file in chosen)


def split_files(part: str, root, *, entries: Optional[Sequence[SplitEntry]] = None, must_exist: bool = True,
                count: Optional[int] = None) -> list[Path]:
    """Paths of one part's scans under ``root``, in the split file's order.

    Args:
      part: ``train``, ``val`` or ``test``.
      root: the folder holding the scans (the shared lidar folder, or `gather`'s destination).
      entries: a split (default `read_split()`).
      must_exist: raise if a file is missing (no hash check: see `verify_file`).
      count: only this many of the part's scans, spread over its scenes (`spread_over_scenes`).
    """
    root = Path(root)
    selected = _select(part, entries)
    if count is not None:
        selected = spread_over_scenes(selected, count)
    paths = [root / e.file for e in selected]
    missing = [str(p) for p in paths if must_exist and not p.is_file()]
    if missing:
        raise SplitError(f"split_files: {len(missing)} {part} scan(s) missing under {root}: {missing[:5]}")
    return paths


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_file(path, entry: SplitEntry) -> None:
    """Raise SplitError unless ``path`` exists, has the entry's size and its sha256."""
    path = Path(path)
    if not path.is_file():
        raise SplitError(f"verify_file: {entry.file}: missing ({path})")
    size = path.stat().st_size
    if size != entry.size_bytes:
        kind = "truncated" if size < entry.size_bytes else "too long"
        raise SplitError(f"verify_file: {entry.file}: {kind}, {size} bytes, expected {entry.size_bytes} ({entry.points} points)")
    digest = _sha256(path)
    if digest != entry.sha256:
        raise SplitError(f"verify_file: {entry.file}: sha256 {digest[:12]}... does not match the split's {entry.sha256[:12]}...")


def provenance_text(entries: Sequence[SplitEntry]) -> str:
    """The PROVENANCE.tsv `gather` writes: a licence note, then the split's columns."""
    licences = sorted({e.licence for e in entries})
    out = io.StringIO()
    out.write("# Real scans gathered by `python -m experiments.gather_real` from the lidarup-jax scene split.\n")
    out.write("# Each file keeps its original data licence (non-commercial use only for KITTI / SemanticKITTI):\n")
    for lic in licences:
        out.write(f"#   {lic}\n")
    out.write("# They are not covered by the project's Apache-2.0 licence.\n")
    out.write("\t".join(COLUMNS) + "\n")
    for e in entries:
        out.write("\t".join(str(getattr(e, c)) for c in COLUMNS) + "\n")
    return out.getvalue()


def _copy_atomic(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as out, open(src, "rb") as f:
            shutil.copyfileobj(f, out, _CHUNK)
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def gather(source, dest, *, parts: Sequence[str] = PARTS, entries: Optional[Sequence[SplitEntry]] = None, log=None) -> list[Path]:
    """Copy the split's scans from ``source`` to ``dest`` (same relative paths), verified.

    Every source file is checked (size, sha256) before anything is copied, so a bad source
    copies nothing; files already in ``dest`` with the right hash are kept. Each copy is
    written to a temporary file and renamed. ``dest/PROVENANCE.tsv`` lists the gathered files
    with their licence and source lines.

    Args:
      source: folder holding the scans (e.g. the shared lidar folder).
      dest: destination folder (created).
      parts: which parts to gather (default all).
      entries: a split (default `read_split()`); log: optional callable for progress lines.
    Returns:
      the destination paths, in split order.
    Raises:
      SplitError: unknown part, or a source file missing / truncated / with another hash
        (all bad files are listed).
    """
    source, dest = Path(source), Path(dest)
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        raise SplitError(f"gather: unknown part(s) {unknown}; known: {', '.join(PARTS)}")
    entries = read_split() if entries is None else validate_split(entries)
    chosen = [e for e in entries if e.part in parts]
    if not source.is_dir():
        raise SplitError(f"gather: source folder {source} does not exist")
    problems = []
    for e in chosen:
        try:
            verify_file(source / e.file, e)
        except SplitError as exc:
            problems.append(str(exc).split(": ", 1)[-1])
    if problems:
        more = [f"... and {len(problems) - 10} more"] if len(problems) > 10 else []
        raise SplitError(f"gather: {len(problems)} bad source file(s) under {source}:\n  " + "\n  ".join(problems[:10] + more))
    out = []
    for e in chosen:
        dst = dest / e.file
        try:
            verify_file(dst, e)
            state = "kept"
        except SplitError:
            _copy_atomic(source / e.file, dst)
            verify_file(dst, e)
            state = "copied"
        if log is not None:
            log(f"{state} {e.file} ({e.part}, {e.scene})")
        out.append(dst)
    dest.mkdir(parents=True, exist_ok=True)
    tmp = dest / ".PROVENANCE.tsv.part"
    tmp.write_text(provenance_text(chosen), encoding="utf-8")
    os.replace(tmp, dest / "PROVENANCE.tsv")
    return out
