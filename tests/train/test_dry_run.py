"""`python -m cast_jax.train --config=nav --dry_run --devices=N`: the full-size model's plan for 8 devices (a
v4-16's chips), 16 (a v4-32) and 256 (a v4-512), from shapes alone."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from .conftest import REPO

PARAMETERS = "2,923,859,696"  # PaliGemma-3B (224 px) with nav's action tokens


def _dry_run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cast_jax.train", "--config=nav", "--dry_run", *args], cwd=REPO,
                          capture_output=True, text=True, env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"},
                          timeout=300)


def _mib(text: str, row: str) -> float:
    return float(re.search(rf"^  {row}\s+([\d.]+)", text, re.M).group(1))


BATCH_512 = ["--config.batch_size=512", "--config.eval.batch_size=512"]  # nav's 384 does not split over 256


@pytest.mark.parametrize(("devices", "data", "extra"), [(8, 1, []), (16, 2, []), (256, 32, BATCH_512)])
def test_plan(devices, data, extra):
    out = _dry_run(f"--devices={devices}", *extra)
    assert out.returncode == 0, out.stderr[-3000:]
    text = out.stdout
    assert f"{devices} devices, mesh data={data} x fsdp=8" in text
    assert f"parameters: {PARAMETERS} ({PARAMETERS} trained)" in text
    # fsdp=8 whatever the device count: each device holds an eighth of the large arrays (and all of the small
    # ones), so the state is the same per device on every slice size.
    unsharded, total = _mib(text, "unsharded total"), _mib(text, "total")
    assert _mib(text, "parameters") == pytest.approx(1399.0, abs=0.1)
    assert _mib(text, "optimizer state") == pytest.approx(2 * 1399.0, abs=0.2)
    assert unsharded / 8 <= total < unsharded / 7.5
    largest = text.split("largest arrays (5 of 32):\n")[1].splitlines()
    expected = [("llm/layers/mlp/gating_einsum", "(None, None, None, 'fsdp')", "576.0"),
                ("llm/layers/mlp/linear", "(None, 'fsdp', None)", "288.0"),
                ("llm/embedder/input_embedding", "('fsdp', None)", "251.4")]
    for line, (name, spec, per_device) in zip(largest, expected, strict=False):
        assert line.split()[0] == name and spec in line and f"{per_device} MiB/device" in line, line


def test_a_batch_that_does_not_divide_is_named():
    out = _dry_run("--devices=256")
    assert out.returncode == 2
    assert "error: config.batch_size=384 does not divide over 256 devices" in out.stderr
