"""The process restart that gives large allocations huge pages (cast_jax/hugepages.py)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from cast_jax import hugepages


def test_tunable_is_appended_to_the_users_own_and_added_once():
    assert hugepages.environment_with_tunable({})[hugepages.TUNABLES_ENV] == hugepages.TUNABLE
    mine = {hugepages.TUNABLES_ENV: "glibc.malloc.arena_max=2", "HOME": "/h"}
    env = hugepages.environment_with_tunable(mine)
    assert env == {"HOME": "/h", hugepages.TUNABLES_ENV: "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"}
    assert hugepages.environment_with_tunable(env) is None
    assert hugepages.environment_with_tunable({hugepages.TUNABLES_ENV: "glibc.malloc.hugetlb=0"}) is None
    assert hugepages.environment_with_tunable({hugepages.OPT_OUT_ENV: "0"}) is None


def test_thp_mode_file(tmp_path):
    mode = tmp_path / "enabled"
    mode.write_text("always [madvise] never\n")
    assert hugepages.thp_available(mode)
    mode.write_text("always madvise [never]\n")
    assert not hugepages.thp_available(mode)
    assert not hugepages.thp_available(tmp_path / "missing")


@pytest.mark.skipif(not sys.platform.startswith("linux") or (hugepages.glibc_version() or (0, 0)) < (2, 35)
                    or not hugepages.thp_available(), reason="needs glibc >= 2.35 and transparent huge pages")
def test_an_entry_point_restarts_once_with_the_tunable_and_keeps_its_arguments(tmp_path):
    script = tmp_path / "entry.py"
    script.write_text(textwrap.dedent("""
        import os, sys
        from cast_jax import cli
        def main(argv):
            print(os.getpid(), os.environ.get("GLIBC_TUNABLES"), argv, flush=True)
        if __name__ == "__main__":
            print("start", flush=True)
            sys.exit(cli.run(main))
    """))
    env = {k: v for k, v in os.environ.items() if k not in (hugepages.TUNABLES_ENV, hugepages.OPT_OUT_ENV)}
    proc = subprocess.Popen([sys.executable, str(script), "--x=1", "b"], env=env, stdout=subprocess.PIPE, text=True)
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0
    lines = stdout.splitlines()
    assert lines[:2] == ["start", "start"]  # the module ran twice: before and after the restart
    pid, tunables, argv = lines[2].split(" ", 2)
    assert int(pid) == proc.pid  # the same process, restarted in place
    assert tunables == hugepages.TUNABLE and argv == "['--x=1', 'b']"
    opted_out = subprocess.run([sys.executable, str(script)], env={**env, hugepages.OPT_OUT_ENV: "0"},
                               capture_output=True, text=True, check=True)
    assert opted_out.stdout.splitlines()[0] == "start" and opted_out.stdout.splitlines()[1].endswith("None []")
