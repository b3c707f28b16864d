"""The start-up choice of glibc allocator tunables (huge pages, a retained heap), and the re-exec
that applies them."""

import os
import subprocess
import sys
import textwrap

import pytest

from lidarup_jax import huge_pages

LINUX_GLIBC = dict(system="Linux", libc_version=("glibc", "2.36"))
BOTH = ":".join(huge_pages.HUGE_PAGES + huge_pages.RETAINED_HEAP)
RETAINED = ":".join(huge_pages.RETAINED_HEAP)


@pytest.fixture
def thp_file(tmp_path):
    def make(text):
        path = tmp_path / "enabled"
        path.write_text(text)
        return str(path)

    return make


def test_madvise_mode_adds_both_groups_and_keeps_the_rest(thp_file):
    path = thp_file("always [madvise] never\n")
    env = huge_pages.huge_page_env({"PATH": "/bin"}, thp_mode_file=path, **LINUX_GLIBC)
    assert env == {"PATH": "/bin", "GLIBC_TUNABLES": BOTH}
    assert BOTH.split(":")[1:] == ["glibc.malloc.arena_max=1", "glibc.malloc.mmap_max=0",
                                   "glibc.malloc.trim_threshold=68719476736"]
    env = huge_pages.huge_page_env({"GLIBC_TUNABLES": "glibc.rtld.optional_static_tls=512"}, thp_mode_file=path,
                                   **LINUX_GLIBC)
    assert env["GLIBC_TUNABLES"] == f"glibc.rtld.optional_static_tls=512:{BOTH}"


@pytest.mark.parametrize("environ", [{"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"},
                                     {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=0"},
                                     {"GLIBC_TUNABLES": "glibc.malloc.mmap_max=4"}, {"MALLOC_ARENA_MAX": "4"},
                                     {"MALLOC_MMAP_MAX_": "1"}, {"MALLOC_TRIM_THRESHOLD_": "1"}])
def test_any_heap_setting_of_the_users_keeps_that_whole_group_out(thp_file, environ):
    env = huge_pages.huge_page_env(environ, thp_mode_file=thp_file("always [madvise] never\n"), **LINUX_GLIBC)
    before = environ.get("GLIBC_TUNABLES")
    assert env["GLIBC_TUNABLES"] == (f"{before}:" if before else "") + "glibc.malloc.hugetlb=1"


@pytest.mark.parametrize("hugetlb", ["glibc.malloc.hugetlb=0", "glibc.malloc.hugetlb=1"])
def test_a_huge_page_setting_of_the_users_is_kept(thp_file, hugetlb):
    env = huge_pages.huge_page_env({"GLIBC_TUNABLES": hugetlb}, thp_mode_file=thp_file("always [madvise] never\n"),
                                   **LINUX_GLIBC)
    assert env["GLIBC_TUNABLES"] == f"{hugetlb}:{RETAINED}"


@pytest.mark.parametrize("environ", [{"LIDARUP_HUGE_PAGES": "0"},
                                     {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0:glibc.malloc.arena_max=8"}])
def test_opt_out_or_both_groups_set_changes_nothing(thp_file, environ):
    path = thp_file("always [madvise] never\n")
    assert huge_pages.huge_page_env(environ, thp_mode_file=path, **LINUX_GLIBC) is None


@pytest.mark.parametrize("mode", ["[always] madvise never\n", "always madvise [never]\n", "garbled\n"])
def test_huge_pages_only_in_madvise_mode_the_retained_heap_always(thp_file, mode):
    assert huge_pages.huge_page_env({}, thp_mode_file=thp_file(mode), **LINUX_GLIBC) == {"GLIBC_TUNABLES": RETAINED}
    missing = os.path.join(os.path.dirname(thp_file(mode)), "absent")
    assert huge_pages.huge_page_env({}, thp_mode_file=missing, **LINUX_GLIBC) == {"GLIBC_TUNABLES": RETAINED}


@pytest.mark.parametrize("libc,wanted", [(("glibc", "2.35"), BOTH), (("glibc", "2.34"), RETAINED),
                                         (("glibc", "2.26"), RETAINED), (("glibc", "2.25"), None)])
def test_each_group_needs_the_glibc_that_has_its_tunables(thp_file, libc, wanted):
    env = huge_pages.huge_page_env({}, system="Linux", libc_version=libc, thp_mode_file=thp_file("always [madvise] never\n"))
    assert (env and env["GLIBC_TUNABLES"]) == wanted


@pytest.mark.parametrize("system,libc", [("Darwin", ("", "")), ("Linux", ("musl", "1.2")), ("Linux", ("glibc", "")),
                                         ("Linux", ("", "")), ("Windows", ("glibc", "2.36"))])
def test_other_systems_and_other_libcs_are_left_alone(thp_file, system, libc):
    path = thp_file("always [madvise] never\n")
    assert huge_pages.huge_page_env({}, system=system, libc_version=libc, thp_mode_file=path) is None


def test_reexec_restarts_the_same_command_once_where_it_helps(tmp_path):
    """The script runs twice (same arguments, the tunables set) where this machine qualifies, and
    once, untouched, where it does not."""
    script = tmp_path / "entry.py"
    script.write_text(textwrap.dedent("""
        import os, sys
        print("start", os.environ.get("GLIBC_TUNABLES", ""), sys.argv[1:], flush=True)
        from lidarup_jax.huge_pages import reexec_with_huge_pages
        reexec_with_huge_pages()
        print("main", os.environ.get("GLIBC_TUNABLES", ""), sys.argv[1:], flush=True)
    """))
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "LIDARUP_HUGE_PAGES")}
    out = subprocess.run([sys.executable, str(script), "--flag", "a b"], env=env, capture_output=True, text=True,
                         check=True, timeout=60).stdout.splitlines()
    wanted = huge_pages.huge_page_env(env)
    if wanted is None:
        assert out == ["start  ['--flag', 'a b']", "main  ['--flag', 'a b']"]
    else:
        tunable = wanted["GLIBC_TUNABLES"]
        assert out == ["start  ['--flag', 'a b']", f"start {tunable} ['--flag', 'a b']", f"main {tunable} ['--flag', 'a b']"]
    opted_out = subprocess.run([sys.executable, str(script)], env={**env, "LIDARUP_HUGE_PAGES": "0"},
                               capture_output=True, text=True, check=True, timeout=60).stdout.splitlines()
    assert opted_out == ["start  []", "main  []"]


FAULTS_PER_CALL = textwrap.dedent("""
    import resource, numpy as np
    faults = []
    for _ in range(6):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        block = np.empty(16 << 20, np.float32)  # 64 MiB: glibc would mmap it afresh
        block.fill(1.0)
        del block
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(*faults)
""")


@pytest.mark.skipif(not huge_pages.tunables_for({}), reason="these tunables do not apply on this platform")
def test_the_retained_heap_reuses_a_freed_block_without_faulting():
    """What the entry points gain: a 64 MiB block freed and allocated again is served from pages
    already mapped. Without the tunables every allocation maps and faults in fresh memory."""
    huge_page_faults = (64 << 20) // (2 << 20)  # the fewest a fresh block can cost (2 MiB pages)
    bare = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "LIDARUP_HUGE_PAGES")}

    def faults(env):
        out = subprocess.run([sys.executable, "-c", FAULTS_PER_CALL], env=env, capture_output=True, text=True,
                             check=True, timeout=60).stdout
        return [int(f) for f in out.split()]

    default = faults({**bare, "GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"})
    retained = faults({**bare, "GLIBC_TUNABLES": RETAINED})
    assert min(default[1:]) >= huge_page_faults, default  # every call faults its block in again
    assert max(retained[1:]) < huge_page_faults // 2, retained  # warm: (almost) no new page is touched
