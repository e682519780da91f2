"""Sweep expansion and the sweep launcher's commands."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cast_jax.train.sweeps import load_sweep, product, run_name, sweep, zip_runs

from .conftest import REPO


def test_product_and_zip():
    runs = product(sweep("optimizer.lr", [1, 2]), zip_runs(sweep("seed", [0, 1]), sweep("batch_size", [8, 16])))
    assert runs == [{"optimizer.lr": 1, "seed": 0, "batch_size": 8}, {"optimizer.lr": 1, "seed": 1, "batch_size": 16},
                    {"optimizer.lr": 2, "seed": 0, "batch_size": 8}, {"optimizer.lr": 2, "seed": 1, "batch_size": 16}]
    with pytest.raises(ValueError, match="one length"):
        zip_runs(sweep("a", [1, 2]), sweep("b", [1]))
    with pytest.raises(ValueError, match=r"sets \['a'\] twice"):
        product(sweep("a", [1]), sweep("a", [2]))


def test_run_names_are_distinct_folder_names():
    runs = load_sweep(REPO / "configs/sweeps/lr_seed.py")
    names = {run_name(r) for r in runs}
    assert len(runs) == len(names) == 6
    assert "optimizer.lr=0.003,seed=1" in names
    assert run_name({"workdir_tag": "a/b c"}) == "workdir_tag=a_b_c"


def test_launcher_dry_run_prints_one_command_per_run(tmp_path):
    out = subprocess.run([sys.executable, "launch/sweep.py", "--config=nav:tiny", "--sweep=configs/sweeps/lr_seed.py",
                          f"--root={tmp_path}", "--dry_run", "--config.num_steps=3"], cwd=REPO, capture_output=True,
                         text=True, check=True).stdout
    lines = [line for line in out.splitlines() if line.startswith("[sweep")]
    assert len(lines) == 6
    assert f"--config.workdir={tmp_path}/optimizer.lr=0.001,seed=0" in lines[0]
    assert "--config.num_steps=3" in lines[0] and "--config.optimizer.lr=0.001" in lines[0]
