"""kill -9 in the middle of every stage of `python -m cast_jax.augment`, then the same command again: the output
folder is an uninterrupted run's byte for byte, no stage makes a finished row again and no VLM question is
asked twice.

Where the process stops before its kill: tests/augment/interrupt.py. The reference run is made in this
process and a killed run in another, so a case whose killed run wrote the dataset ("report") also proves
that its bytes do not depend on the process.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cast_jax import cli
from cast_jax.augment.__main__ import main
from cast_jax.augment.stages import STAGES

from .conftest import REPO, augment_args, digest, rows, subprocess_env

POINTS = (*STAGES, "write", "report")
# Two requests per batch: several batches in every VLM stage. A resumable field: the output is the same.
BATCH = "--config.vlm.batch_size=2"


def _finished_lines(path: Path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


def _answers(out: Path) -> int:
    """Answers in the folder's answer store (a torn last line is not one)."""
    return sum(_finished_lines(p) for p in (out / "vlm_answers").glob("*.jsonl"))


def _wait_until_stopped(process: subprocess.Popen, log: Path, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pid, status = os.waitpid(process.pid, os.WUNTRACED | os.WNOHANG)
        if pid and os.WIFSTOPPED(status):
            return
        if pid:
            process.returncode = os.waitstatus_to_exitcode(status)
            pytest.fail(f"the run ended ({process.returncode}) before its stop point:\n{log.read_text()[-3000:]}")
        time.sleep(0.05)
    process.kill()
    pytest.fail(f"the run did not reach its stop point in {timeout} s:\n{log.read_text()[-3000:]}")


@pytest.mark.slow
@pytest.mark.parametrize("point", POINTS)
def test_killed_during_a_stage_resumes_to_the_same_bytes(point: str, src: Path, atomic_run: str, augmented: Path,
                                                         tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    out, log = tmp_path / "out", tmp_path / "killed.log"
    args = augment_args(src, out, atomic_run, BATCH)
    with log.open("wb") as f:
        process = subprocess.Popen([sys.executable, "-m", "tests.augment.interrupt", point, *args], cwd=REPO,
                                   env=subprocess_env(), stdout=f, stderr=subprocess.STDOUT)
    _wait_until_stopped(process, log)
    done = {stage: _finished_lines(out / "rows" / f"{stage}.jsonl") for stage in STAGES}
    answered = _answers(out)
    total = {stage: len(rows(augmented, stage)) for stage in STAGES}
    if point in STAGES:
        torn = (out / "rows" / f"{point}.jsonl").read_bytes()
        assert not torn.endswith(b"\n"), "the stop point tears the stage's second batch"
        assert 1 <= done[point] < total[point]
    else:  # every row finished; the dataset is being written, or written and not yet reported
        assert done == total
        assert (out / ".tfds.partial").exists() == (point == "write")
        assert (out / "tfds").exists() == (point == "report")
        assert not (out / "report.json").exists()
    os.kill(process.pid, signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL

    code = cli.run(main, args)
    stdout, err = capsys.readouterr()
    assert code == 0, err
    written = {stage: int(re.search(rf"^{stage}: .* \[(\d+) rows written", stdout, re.M).group(1))
               for stage in STAGES}
    assert written == {stage: total[stage] - done[stage] for stage in STAGES}  # no finished row made again
    sent = int(re.search(r"^vlm: (\d+) requests sent", stdout, re.M).group(1))
    assert sent == _answers(augmented) - answered  # a stored answer is not asked for again
    assert digest(out) == digest(augmented)
