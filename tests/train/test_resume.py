"""Preemption: kill -9 at an arbitrary step and SIGTERM, then the same command again."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from cast_jax.train import checkpoints

from .conftest import REFERENCE_STEPS, cli_args, losses, run_train, start_train, subprocess_env, tiny_config

pytestmark = pytest.mark.slow


def _wait_for_step(workdir: Path, step: int, proc, timeout: float = 400) -> None:
    """Until the run has logged `step` (it is then inside its loop, past at least one checkpoint)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the run exited early with code {proc.returncode}")
        if (workdir / "metrics.jsonl").exists() and max(losses(workdir), default=0) >= step:
            return
        time.sleep(0.2)
    raise AssertionError(f"step {step} not reached in {timeout} s")


def _latest_step(workdir: Path, session_dirs) -> int | None:
    manager = checkpoints.make_manager(str(workdir), tiny_config(workdir, session_dirs["cache"]).checkpoint)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def test_kill_9_then_rerun_continues_exactly(reference_run, session_dirs, tmp_path):
    workdir, env, log = tmp_path / "run", subprocess_env(), tmp_path / "log.txt"
    args = cli_args(workdir, session_dirs["cache"])
    proc = start_train(args, env, log)
    _wait_for_step(workdir, 13, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = max(losses(workdir))
    latest = _latest_step(workdir, session_dirs)
    assert latest is not None and latest < killed_at <= REFERENCE_STEPS - 1, (latest, killed_at)
    assert run_train(args, env, log) == 0, log.read_text()[-3000:]
    assert f"resumed {workdir} from step {latest}" in log.read_text()
    # Every step's loss, including those re-run after the checkpoint, equals the uninterrupted run's.
    assert losses(workdir) == losses(reference_run)


def test_sigterm_saves_a_complete_checkpoint_and_exits(reference_run, session_dirs, tmp_path):
    workdir, env, log = tmp_path / "run", subprocess_env(), tmp_path / "log.txt"
    args = cli_args(workdir, session_dirs["cache"])
    proc = start_train(args, env, log)
    _wait_for_step(workdir, 7, proc)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 0, log.read_text()[-3000:]
    text = log.read_text()
    assert "preemption notice: saved step" in text
    saved = int(text.split("preemption notice: saved step ")[1].split(";")[0])
    assert saved < REFERENCE_STEPS and _latest_step(workdir, session_dirs) == saved == max(losses(workdir))
    assert run_train(args, env, log) == 0
    assert losses(workdir) == losses(reference_run)


def test_a_finished_run_does_nothing(reference_run, session_dirs, tmp_path, monkeypatch):
    """Rerunning a run that reached num_steps returns at once: no data stream is built or restored (a stream
    saved by another version of the input pipeline could not be), and nothing is written."""
    import shutil

    from cast_jax.tasks import vla
    from cast_jax.train import loop

    workdir = tmp_path / "run"
    shutil.copytree(reference_run, workdir)
    before = {p: p.stat().st_mtime_ns for p in workdir.rglob("*") if p.is_file()}

    def refuse(*args, **kwargs):
        raise AssertionError("a finished run built its training stream")

    monkeypatch.setattr(vla.VLATask, "train_stream", refuse)
    summary = loop.train(tiny_config(workdir, session_dirs["cache"]))
    assert summary == {"step": REFERENCE_STEPS, "preempted": False, "metrics": {}}
    assert {p: p.stat().st_mtime_ns for p in workdir.rglob("*") if p.is_file()} == before
