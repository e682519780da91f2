"""launch/sweep.py over TPU VMs with the fake gcloud: entries in parallel over two VMs (one run per VM at a
time), then, after one entry lost its last checkpoint, a rerun on one VM that skips the finished entries and
resumes that one."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys

import pytest

from .test_tpu_sh import REPO, calls, fake_shell

SWEEP = """from cast_jax.train.sweeps import sweep


def get_sweep():
    return sweep("seed", [0, 1, 2])
"""
FLAGS = "--config.num_steps=6 --config.save_interval=3 --config.log_interval=3"


@pytest.mark.slow
def test_parallel_over_vms_then_resume(tmp_path):
    root = tmp_path / "pod"
    (tmp_path / "seeds.py").write_text(SWEEP)
    sweep = (f"{sys.executable} launch/sweep.py --config=nav:tiny --sweep={tmp_path / 'seeds.py'} "
             f"--root=$RUNS/seeds {FLAGS}")
    setup = " && ".join(f"launch/tpu.sh create {vm} --type=v4-8 && launch/tpu.sh prepare {vm}"
                        for vm in ("vm-a", "vm-b"))
    out = fake_shell(f"{setup} && {sweep} --tpu=vm-a,vm-b", root, timeout=900)
    assert out.returncode == 0, (out.stdout[-3000:], out.stderr[-3000:])
    assert "[sweep] 3/3 runs finished" in out.stdout
    used = re.findall(r"\[sweep \d/3 on (vm-[ab])\] seed=\d: exit code 0", out.stdout)
    assert sorted(used).count("vm-a") >= 1 and sorted(used).count("vm-b") >= 1 and len(used) == 3, used
    trains = [c for c in calls(root) if c[0] == "ssh" and "cast_jax.train" in c[-1] and c[3] == "--worker=all"]
    assert {c[1] for c in trains} == {"vm-a", "vm-b"} and len(trains) == 3
    runs = root / "gcloud" / "bucket" / "runs" / "seeds"
    assert sorted(p.name for p in runs.iterdir()) == ["seed=0", "seed=1", "seed=2"]

    shutil.rmtree(runs / "seed=1" / "checkpoints" / "6")  # as if preempted after step 3's checkpoint
    before = len(calls(root))
    out = fake_shell(f"{sweep} --tpu=vm-a", root, timeout=900)
    assert out.returncode == 0, (out.stdout[-3000:], out.stderr[-3000:])
    assert "[sweep 1/3] seed=0: finished (step 6), skipped" in out.stdout
    assert "[sweep 3/3] seed=2: finished (step 6), skipped" in out.stdout
    assert f"resumed {runs / 'seed=1'} from step 3" in out.stdout
    rerun = [c for c in calls(root)[before:] if c[0] == "ssh" and c[3] == "--worker=all"]
    assert len(rerun) == 1 and rerun[0][1] == "vm-a" and "--config.seed=1" in rerun[0][-1]
    assert "[sweep] 3/3 runs finished" in out.stdout


def test_dry_run_skips_finished_entries_and_names_each_vm_command(tmp_path):
    (tmp_path / "seeds.py").write_text(SWEEP)
    (tmp_path / "runs" / "seed=0" / "checkpoints" / "6").mkdir(parents=True)
    out = subprocess.run([sys.executable, "launch/sweep.py", "--config=nav:tiny", f"--sweep={tmp_path / 'seeds.py'}",
                          f"--root={tmp_path / 'runs'}", "--tpu=vm-a,vm-b", "--dry_run", *FLAGS.split()], cwd=REPO,
                         capture_output=True, text=True, check=True).stdout
    assert "[sweep 1/3] seed=0: finished (step 6), skipped" in out
    lines = [line for line in out.splitlines() if "tpu.sh run" in line]
    assert len(lines) == 2 and all(line.endswith("--distributed") for line in lines)
    assert f"--config.workdir={tmp_path}/runs/seed=2" in lines[1]
