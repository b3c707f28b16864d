"""glibc allocator settings for XLA's per-call scratch memory (Linux with glibc), set at start-up.

XLA CPU allocates each call's temporary buffer afresh: 2.4 GB for config c's training step at
batch 1, 0.5 GB for an 8-step sample. By default glibc serves any block over 32 MB with its own
``mmap`` and unmaps it when it is freed, so every call faults in fresh pages, which costs kernel
time in each step. Two groups of glibc tunables fix that; they are read only when a process starts:

  * **huge pages**, ``glibc.malloc.hugetlb=1`` (glibc 2.35+, the kernel's THP mode at
    ``madvise``): the heap and mmapped blocks are marked for transparent huge pages. On a 2-core
    AMD EPYC KVM guest that cut a step's faults from 1.3 million to about 6,000, and the step from
    15.35 s to 12.95 s (`benchmarks/RESULTS.md`, 2026-12-22; 5.25 GB of scratch then).
  * **a retained heap**, ``glibc.malloc.arena_max=1``, ``glibc.malloc.mmap_max=0`` and
    ``glibc.malloc.trim_threshold`` at 64 GiB (glibc 2.26+): every block comes from the main
    (``brk``) heap and freed memory stays mapped, so the next call reuses pages that are already
    there: no faults once warm. ``arena_max=1`` is what makes it work: glibc's other arenas map
    their own heaps even with ``mmap_max=0``. With huge pages alone, the kernel still had to find
    and zero fresh huge pages for each step; beside a PyTorch twin in the same process that took
    1.5-3.1 s of kernel time per step.

Measured on that machine (2026-12-23): config c's step, timed alone, took 3.94-4.23 s with both
groups against 4.15-4.55 s with huge pages only; beside the twin, 4.3-4.7 s against 4.9-5.9 s.
Each group is needed: the retained heap alone made the tiny model's training step 16-17 %
slower than both (probably the 4 KiB pages under its heap), and huge pages alone keep the faults. The
costs: the process keeps its peak heap until it exits, all threads share one arena (XLA
allocates few, large blocks), and in 3 of 49 warm config c steps the heap grew by a whole scratch
block (3 s of kernel time once; 7.1 GiB resident after 30 steps, against 4.9 GiB with huge
pages only).

So the entry points that run long jitted loops (`experiments.train`, `benchmarks.speed`,
`benchmarks.time_to_quality`, `benchmarks.page_faults`) call `reexec_with_huge_pages` first thing.
It re-executes the same command line once, with the groups that apply added to
``GLIBC_TUNABLES``:

  * only on Linux with glibc;
  * a group is added only if the user set none of its tunables (in ``GLIBC_TUNABLES``, or as
    glibc's older ``MALLOC_ARENA_MAX`` / ``MALLOC_MMAP_MAX_`` / ``MALLOC_TRIM_THRESHOLD_``);
  * nothing happens when ``LIDARUP_HUGE_PAGES`` is ``0`` (the opt-out) or no group applies.

Results do not change: only where the memory comes from does. Library code never re-executes
anything; a program that embeds lidarup_jax can start Python with the same ``GLIBC_TUNABLES``
itself (`tunables_for`).
"""

from __future__ import annotations

import os
import platform
import sys

__all__ = ["HUGE_PAGES", "RETAINED_HEAP", "OPT_OUT", "tunables_for", "huge_page_env", "reexec_with_huge_pages"]

HUGE_PAGES = ("glibc.malloc.hugetlb=1",)
RETAINED_HEAP = ("glibc.malloc.arena_max=1", "glibc.malloc.mmap_max=0", f"glibc.malloc.trim_threshold={64 << 30}")
OPT_OUT = "LIDARUP_HUGE_PAGES"
THP_MODE_FILE = "/sys/kernel/mm/transparent_hugepage/enabled"
_OLD_STYLE = {"glibc.malloc.arena_max": "MALLOC_ARENA_MAX", "glibc.malloc.mmap_max": "MALLOC_MMAP_MAX_",
              "glibc.malloc.trim_threshold": "MALLOC_TRIM_THRESHOLD_"}  # fmt: skip


def _glibc_version(libc_version: tuple[str, str]) -> tuple[int, int] | None:
    name, version = libc_version
    if name != "glibc":
        return None
    try:
        major, minor = (int(p) for p in version.split(".")[:2])
    except ValueError:
        return None
    return major, minor


def _thp_mode(path: str) -> str | None:
    """The bracketed choice of the kernel's THP setting ('always', 'madvise', 'never'), or None."""
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1:end] if 0 <= start < end else None


def _user_set(environ: dict[str, str], tunable: str) -> bool:
    name = tunable.split("=")[0]
    set_names = {item.split("=")[0] for item in environ.get("GLIBC_TUNABLES", "").split(":")}
    return name in set_names or _OLD_STYLE.get(name, "") in environ


def tunables_for(environ: dict[str, str], *, system: str | None = None, libc_version: tuple[str, str] | None = None,
                 thp_mode_file: str = THP_MODE_FILE) -> tuple[str, ...]:
    """The ``name=value`` tunables this process should start with, in addition to what it has.

    Args:
      environ: the current environment (not modified).
      system, libc_version, thp_mode_file: the platform facts; by default this machine's
        (`platform.system`, `platform.libc_ver`, the kernel's THP mode file).
    Returns:
      `HUGE_PAGES` and/or `RETAINED_HEAP` where each applies (module docstring), else ``()``.
    """
    if environ.get(OPT_OUT, "") == "0" or (system or platform.system()) != "Linux":
        return ()
    version = _glibc_version(libc_version or platform.libc_ver())
    if version is None:
        return ()
    added: tuple[str, ...] = ()
    if version >= (2, 35) and _thp_mode(thp_mode_file) == "madvise" and not _user_set(environ, HUGE_PAGES[0]):
        added += HUGE_PAGES
    if version >= (2, 26) and not any(_user_set(environ, t) for t in RETAINED_HEAP):
        added += RETAINED_HEAP
    return added


def huge_page_env(environ: dict[str, str], **platform_facts) -> dict[str, str] | None:
    """The environment to re-execute with, or None where nothing is to be gained.

    Args:
      environ: the current environment (not modified).
      platform_facts: ``system``, ``libc_version``, ``thp_mode_file`` as for `tunables_for`.
    Returns:
      A copy of ``environ`` with `tunables_for` appended to ``GLIBC_TUNABLES``, or None when
      that adds nothing.
    """
    added = tunables_for(environ, **platform_facts)
    if not added:
        return None
    current = environ.get("GLIBC_TUNABLES", "")
    env = dict(environ)
    env["GLIBC_TUNABLES"] = ":".join(([current] if current else []) + list(added))
    return env


def reexec_with_huge_pages() -> None:
    """Replace this process by the same command line with the allocator settings on, where
    `huge_page_env` says so; otherwise return at once. Call it first in a ``__main__`` block,
    before any work: the process restarts from the beginning (same pid, same arguments)."""
    env = huge_page_env(dict(os.environ))
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
    except OSError as err:  # no usable interpreter path: carry on without them
        print(f"lidarup_jax: could not restart with GLIBC_TUNABLES={env['GLIBC_TUNABLES']} ({err}); continuing without",
              file=sys.stderr)
