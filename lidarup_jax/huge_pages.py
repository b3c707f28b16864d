"""Transparent huge pages for XLA's per-call scratch memory (Linux with glibc), set at start-up.

XLA CPU allocates each call's temporary buffer afresh: 5.25 GB for config c's training step at
batch 1. glibc serves any block over 32 MB with its own ``mmap`` and unmaps it when it is freed,
so every step touches 1.3 million new 4 KiB pages. On a 2-core AMD EPYC KVM guest the kernel
spent 3.3-5.9 s of CPU time per step faulting them in. glibc's ``glibc.malloc.hugetlb=1``
tunable marks those blocks for transparent huge pages (``madvise``), which cut the faults to about
6,000 and the kernel time to 1.5-2.9 s. The step, timed alone in alternating runs, went from a
median of 15.35 s to 12.95 s (`benchmarks/RESULTS.md`). A tunable is read only when a process
starts. So the entry points that run long jitted loops (`experiments.train`,
`benchmarks.speed`, `benchmarks.time_to_quality`) call `reexec_with_huge_pages` first thing. It re-executes the same
command line with the tunable added, once, and only where it can help:

  * Linux with glibc 2.35 or newer (older glibc has no such tunable);
  * the kernel's THP mode is ``madvise`` (with ``always`` every mapping already gets huge pages;
    with ``never`` none can);
  * ``GLIBC_TUNABLES`` does not already set ``glibc.malloc.hugetlb``;
  * ``LIDARUP_HUGE_PAGES`` is not ``0`` (the opt-out).

Results do not change: only how the kernel backs the memory does. Library code never re-executes
anything; a program that embeds lidarup_jax can start Python with
``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` itself.
"""

from __future__ import annotations

import os
import platform
import sys

__all__ = ["TUNABLE", "OPT_OUT", "huge_page_env", "reexec_with_huge_pages"]

TUNABLE = "glibc.malloc.hugetlb=1"
OPT_OUT = "LIDARUP_HUGE_PAGES"
THP_MODE_FILE = "/sys/kernel/mm/transparent_hugepage/enabled"


def _glibc_has_hugetlb(libc_version: tuple[str, str]) -> bool:
    name, version = libc_version
    if name != "glibc":
        return False
    try:
        major, minor = (int(p) for p in version.split(".")[:2])
    except ValueError:
        return False
    return (major, minor) >= (2, 35)


def _thp_mode(path: str) -> str | None:
    """The bracketed choice of the kernel's THP setting ('always', 'madvise', 'never'), or None."""
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1:end] if 0 <= start < end else None


def huge_page_env(environ: dict[str, str], *, system: str | None = None,
                  libc_version: tuple[str, str] | None = None, thp_mode_file: str = THP_MODE_FILE) -> dict[str, str] | None:
    """The environment to re-execute with, or None where nothing is to be gained.

    Args:
      environ: the current environment (not modified).
      system, libc_version, thp_mode_file: the platform facts; by default this machine's
        (`platform.system`, `platform.libc_ver`, the kernel's THP mode file).
    Returns:
      A copy of ``environ`` with `TUNABLE` appended to ``GLIBC_TUNABLES``, or None (see the
      module docstring for when).
    """
    if environ.get(OPT_OUT, "") == "0":
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb" in tunables:
        return None
    if (system or platform.system()) != "Linux":
        return None
    if not _glibc_has_hugetlb(libc_version or platform.libc_ver()):
        return None
    if _thp_mode(thp_mode_file) != "madvise":
        return None
    env = dict(environ)
    env["GLIBC_TUNABLES"] = f"{tunables}:{TUNABLE}" if tunables else TUNABLE
    return env


def reexec_with_huge_pages() -> None:
    """Replace this process by the same command line with huge pages on, where `huge_page_env`
    says so; otherwise return at once. Call it first in a ``__main__`` block, before any work:
    the process restarts from the beginning (same pid, same arguments)."""
    env = huge_page_env(dict(os.environ))
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
    except OSError as err:  # no usable interpreter path: carry on without huge pages
        print(f"lidarup_jax: could not restart with {TUNABLE} ({err}); continuing without", file=sys.stderr)
