"""Preemption of a 2-process run: SIGTERM to one worker only (as a TPU maintenance event or a spot reclaim
notifies one host) makes every process save the same step and exit cleanly; the same command resumes exactly."""

from __future__ import annotations

import re
import signal
import socket
import time
from pathlib import Path

import pytest

from .conftest import REFERENCE_STEPS, cli_args, losses, start_train, subprocess_env

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_pair(args: list[str], session_dirs, tmp_path: Path, tag: str):
    address = f"127.0.0.1:{_free_port()}"
    return [start_train([*args, f"--coordinator_address={address}", "--num_processes=2", f"--process_id={i}"],
                        subprocess_env(devices=2), tmp_path / f"{tag}{i}.txt") for i in range(2)]


def _wait_all(procs, timeout: float = 400) -> list[int]:
    try:
        return [p.wait(timeout=timeout) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()


def _wait_for_step(workdir: Path, step: int, procs, timeout: float = 400) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if any(p.poll() is not None for p in procs):
            raise AssertionError(f"a process exited early: {[p.poll() for p in procs]}")
        if (workdir / "metrics.jsonl").exists() and max(losses(workdir), default=0) >= step:
            return
        time.sleep(0.2)
    raise AssertionError(f"step {step} not reached in {timeout} s")


@pytest.mark.parametrize("signalled", [1])
def test_sigterm_to_one_worker_saves_the_same_step_everywhere(signalled, reference_run, session_dirs, tmp_path):
    workdir = tmp_path / "run"
    # save_interval past the run: the only checkpoint before the end is the preemption's.
    args = cli_args(workdir, session_dirs["cache"], **{"mesh.data": 2, "mesh.fsdp": 2, "save_interval": 100})
    procs = _start_pair(args, session_dirs, tmp_path, "first")
    _wait_for_step(workdir, 7, procs)
    procs[signalled].send_signal(signal.SIGTERM)
    codes = _wait_all(procs, timeout=200)
    logs = [(tmp_path / f"first{i}.txt").read_text() for i in range(2)]
    assert codes == [0, 0], [t[-3000:] for t in logs]
    saved = [re.findall(r"process \d+: preemption notice: saved step (\d+)", t) for t in logs]
    assert len(saved[0]) == len(saved[1]) == 1 and saved[0] == saved[1], saved
    step = int(saved[0][0])
    assert 7 <= step < REFERENCE_STEPS
    assert sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit()) == [step]
    # The same command resumes both processes from that step; every loss equals the uninterrupted run's.
    procs = _start_pair(args, session_dirs, tmp_path, "second")
    codes = _wait_all(procs)
    assert codes == [0, 0], [(tmp_path / f"second{i}.txt").read_text()[-3000:] for i in range(2)]
    assert f"resumed {workdir} from step {step}" in (tmp_path / "second0.txt").read_text()
    reference = losses(reference_run)
    import numpy as np

    np.testing.assert_allclose([losses(workdir)[s] for s in range(1, REFERENCE_STEPS + 1)],
                               [reference[s] for s in range(1, REFERENCE_STEPS + 1)], rtol=2e-5)
