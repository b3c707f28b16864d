"""The start-up choice of transparent huge pages, and the re-exec that applies it."""

import os
import subprocess
import sys
import textwrap

import pytest

from lidarup_jax import huge_pages

LINUX_GLIBC = dict(system="Linux", libc_version=("glibc", "2.36"))


@pytest.fixture
def thp_file(tmp_path):
    def make(text):
        path = tmp_path / "enabled"
        path.write_text(text)
        return str(path)

    return make


def test_madvise_mode_adds_the_tunable_and_keeps_the_rest(thp_file):
    path = thp_file("always [madvise] never\n")
    env = huge_pages.huge_page_env({"PATH": "/bin"}, thp_mode_file=path, **LINUX_GLIBC)
    assert env == {"PATH": "/bin", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    env = huge_pages.huge_page_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, thp_mode_file=path, **LINUX_GLIBC)
    assert env["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"


@pytest.mark.parametrize("environ", [{"LIDARUP_HUGE_PAGES": "0"}, {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"},
                                     {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}])
def test_opt_out_or_a_tunable_already_set_changes_nothing(thp_file, environ):
    path = thp_file("always [madvise] never\n")
    assert huge_pages.huge_page_env(environ, thp_mode_file=path, **LINUX_GLIBC) is None


@pytest.mark.parametrize("mode", ["[always] madvise never\n", "always madvise [never]\n", "garbled\n"])
def test_no_gain_unless_the_kernel_is_in_madvise_mode(thp_file, mode):
    assert huge_pages.huge_page_env({}, thp_mode_file=thp_file(mode), **LINUX_GLIBC) is None
    missing = os.path.join(os.path.dirname(thp_file(mode)), "absent")
    assert huge_pages.huge_page_env({}, thp_mode_file=missing, **LINUX_GLIBC) is None


@pytest.mark.parametrize("system,libc", [("Darwin", ("", "")), ("Linux", ("glibc", "2.31")), ("Linux", ("musl", "1.2")),
                                         ("Linux", ("glibc", "")), ("Linux", ("", ""))])
def test_other_systems_and_old_or_other_libcs_are_left_alone(thp_file, system, libc):
    path = thp_file("always [madvise] never\n")
    assert huge_pages.huge_page_env({}, system=system, libc_version=libc, thp_mode_file=path) is None


def test_reexec_restarts_the_same_command_once_where_it_helps(tmp_path):
    """The script runs twice (same arguments, the tunable set) where this machine qualifies, and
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
