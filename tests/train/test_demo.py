"""The README's first command, shrunk: explore, atomic policy, augmentation, VLA training, the benchmark table."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cast_jax import demo

from .conftest import REPO, subprocess_env

pytestmark = pytest.mark.slow


def test_demo_runs_end_to_end(tmp_path):
    args = [sys.executable, "-m", "cast_jax.demo", f"--workdir={tmp_path / 'run'}", "--trials=1",
            f"--config.cache_dir={tmp_path / 'cache'}", "--config.demo.num_trajectories=4",
            "--config.demo.atomic_steps=2", "--config.num_steps=10",
            "--config.optimizer.warmup_steps=2", "--config.eval_interval=0", "--config.save_interval=10",
            "--config.data.shuffle_buffer=64"]
    out = subprocess.run(args, cwd=REPO, env=subprocess_env(), capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "augmented with the oracle" in out.stdout and "] done; results in" in out.stdout
    data = tmp_path / "cache" / "demo" / f"v{demo.DATA_VERSION}_n4_s0_px64_a2_demo"
    assert (data / "augmented" / "report.md").is_file()  # the counterfactuals came from the pipeline
    assert (data / "atomic" / "checkpoints").is_dir()  # ... drawn by the atomic policy trained here
    table = out.stdout[out.stdout.index("task "):]
    assert "overall" in table and "/27" in table  # 27 tasks x 1 trial
    assert (tmp_path / "run" / "eval" / "run0" / "results.json").is_file()
