"""``python -m tests.augment.interrupt POINT ARGS...``: ``python -m cast_jax.augment ARGS`` that stops itself
(SIGSTOP) at POINT, where a test finds it, reads its output folder and kills it with SIGKILL.

The stages are too fast on tiny data to catch by polling their row logs, so the process parks itself at
a chosen moment instead; the kill itself is an ordinary kill -9 from outside. POINT is one of

  <stage> of cast_jax.augment.stages.STAGES: in the middle of writing the stage's second batch of rows
      (half a line is on disk; the VLM answers of that batch, if any, are already in the answer store);
  write: in the middle of writing the dataset (a few episodes into the scratch folder);
  report: the dataset renamed into place, before the report is written.

Only this test harness patches the product; the product has no hook for it.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

SECOND_APPEND = 2  # the first batch finished, the second torn: some but not all rows
EPISODES_BEFORE_STOP = 5  # of the dataset's first split


def stop_on_call(owner: Any, name: str, n: int, matches: Callable[..., bool],
                 before_stop: Callable[..., None] | None = None) -> None:
    """Makes `owner.name` stop the process on its n-th call whose arguments `matches`, after `before_stop`."""
    function, calls = getattr(owner, name), 0

    def wrapped(*args: Any, **kwargs: Any) -> Any:
        nonlocal calls
        if matches(*args, **kwargs):
            calls += 1
            if calls == n:
                if before_stop is not None:
                    before_stop(*args, **kwargs)
                os.kill(os.getpid(), signal.SIGSTOP)
        return function(*args, **kwargs)

    setattr(owner, name, wrapped)


def stop_in_stage(stage: str) -> None:
    from cast_jax.augment.rows import RowLog

    def fresh(log: RowLog, rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
        return [r for r in rows if r["key"] not in log]

    def tear(log: RowLog, rows: Sequence[dict[str, Any]]) -> None:
        line = json.dumps(fresh(log, rows)[0]).encode()
        with log.path.open("ab") as f:  # what a kill inside RowLog.append's write leaves
            f.write(line[: len(line) // 2])
            f.flush()
            os.fsync(f.fileno())

    stop_on_call(RowLog, "append", SECOND_APPEND, lambda log, rows: log.path.stem == stage and bool(fresh(log, rows)),
                 tear)


def main(argv: list[str]) -> int:
    from cast_jax import cli
    from cast_jax.augment import __main__ as augment
    from cast_jax.augment.stages import STAGES

    point, *args = argv
    if point in STAGES:
        stop_in_stage(point)
    elif point == "write":
        from cast_jax.data import schema

        stop_on_call(schema.Episode, "to_example", EPISODES_BEFORE_STOP, lambda episode: True)
    elif point == "report":
        from cast_jax.augment import report

        stop_on_call(report, "write", 1, lambda ctx, counts: True)
    else:
        raise SystemExit(f"unknown point {point!r}: expected one of {STAGES}, write, report")
    return cli.run(augment.main, args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
