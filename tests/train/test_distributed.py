"""The same run on a (data=2, fsdp=4) mesh of 8 devices, and over 2 processes talking through loopback."""

from __future__ import annotations

import shutil
import socket

import numpy as np
import pytest

from .conftest import REFERENCE_STEPS, cli_args, losses, run_train, start_train, subprocess_env

pytestmark = pytest.mark.slow
STEPS = REFERENCE_STEPS  # the same num_steps, hence the same learning-rate schedule


def _assert_close(curve: dict[int, float], reference: dict[int, float], steps) -> None:
    np.testing.assert_allclose([curve[s] for s in steps], [reference[s] for s in steps], rtol=2e-5)


def test_8_devices_match_1_and_resume_onto_another_mesh(reference_run, session_dirs, tmp_path):
    workdir, log = tmp_path / "run", tmp_path / "log.txt"
    args = cli_args(workdir, session_dirs["cache"], **{"mesh.data": 2, "mesh.fsdp": 4})
    assert run_train(args, subprocess_env(devices=8), log) == 0, log.read_text()[-3000:]
    assert "mesh {'data': 2, 'fsdp': 4} over 8 devices" in log.read_text()
    reference = losses(reference_run)
    _assert_close(losses(workdir), reference, range(1, STEPS + 1))
    # The 8-device checkpoint of step 20, restored onto one device (resharded), continues the same run.
    for later in (25, 30):
        shutil.rmtree(workdir / "checkpoints" / str(later))
    args = cli_args(workdir, session_dirs["cache"])
    assert run_train(args, subprocess_env(devices=1), log) == 0, log.read_text()[-3000:]
    assert f"resumed {workdir} from step 20" in log.read_text()
    _assert_close(losses(workdir), reference, range(1, STEPS + 1))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_2_processes_match_1(reference_run, session_dirs, tmp_path):
    workdir = tmp_path / "run"
    args = cli_args(workdir, session_dirs["cache"], **{"mesh.data": 2, "mesh.fsdp": 2})
    address = f"127.0.0.1:{_free_port()}"
    procs = [start_train([*args, f"--coordinator_address={address}", "--num_processes=2", f"--process_id={i}"],
                         subprocess_env(devices=2), tmp_path / f"log{i}.txt") for i in range(2)]
    try:
        codes = [p.wait(timeout=400) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert codes == [0, 0], [(tmp_path / f"log{i}.txt").read_text()[-3000:] for i in range(2)]
    assert "over 4 devices (2 processes)" in (tmp_path / "log0.txt").read_text()
    _assert_close(losses(workdir), losses(reference_run), range(1, STEPS + 1))
    # Only process 0 writes metrics: one line per step.
    lines = [r for r in (workdir / "metrics.jsonl").read_text().splitlines() if '"loss"' in r]
    assert len(lines) == STEPS
