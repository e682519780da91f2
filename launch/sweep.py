"""Runs a sweep: one `python -m cast_jax.train` per entry of a sweep file, each in its own workdir.

    python launch/sweep.py --config=nav:tiny --sweep=configs/sweeps/lr_seed.py --root=runs/lr_seed \\
        [--tpu=NAME[,NAME...]] [--dry_run] [--config.FIELD=VALUE ...]

Locally, or with one TPU VM / pod (--tpu=NAME, through launch/tpu.sh: every worker of it), entries run one
after another. With several (--tpu=vm-a,vm-b), they run in parallel, one run per VM at a time: each VM takes
the next entry as soon as its run ends. Each workdir is ROOT/<overrides> (a local path or gs:// URL), so
rerunning the sweep resumes: entries whose workdir holds the checkpoint of their last step are skipped,
the others (never started, failed, preempted) run again and resume from their latest checkpoint.
Exits 0 when every entry has finished, 1 otherwise (naming the entries that did not).
"""

from __future__ import annotations

import argparse
import dataclasses
import queue
import shlex
import subprocess
import sys
import threading
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cast_jax import cli, fs  # noqa: E402
from cast_jax.train.config_loading import config_from_args  # noqa: E402
from cast_jax.train.sweeps import load_sweep, run_name  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Entry:
    """One run of the sweep: its overrides, its workdir and the step it ends at."""

    index: int
    name: str
    overrides: dict
    workdir: str
    num_steps: int

    def command(self, config: str, extra: list[str]) -> list[str]:
        """`python -m cast_jax.train ...` (as the workers spell it; locally sys.executable replaces python)."""
        return ["python", "-m", "cast_jax.train", f"--config={config}", *extra,
                *(f"--config.{k}={v}" for k, v in self.overrides.items()), f"--config.workdir={self.workdir}"]


def entries(config: str, runs: list[dict], root: str, extra: list[str]) -> list[Entry]:
    """The sweep's runs, each with its workdir and num_steps (the config with every override applied)."""
    pairs = [tuple(a[len("--config."):].split("=", 1)) for a in extra if a.startswith("--config.") and "=" in a]
    out = []
    for i, run in enumerate(runs):
        workdir = f"{root.rstrip('/')}/{run_name(run)}"
        c = config_from_args(config, [*pairs, *((k, str(v)) for k, v in run.items()), ("workdir", workdir)])
        out.append(Entry(i, run_name(run), run, workdir, int(c.num_steps)))
    return out


def finished(entry: Entry) -> bool:
    """The workdir holds the complete checkpoint of the last step (Orbax renames a local checkpoint into
    place when complete; on gs:// it writes commit_success.txt last)."""
    step_dir = fs.join(entry.workdir, "checkpoints", str(entry.num_steps))
    if not fs.isdir(step_dir):
        return False
    return not fs.is_remote(step_dir) or fs.exists(fs.join(step_dir, "commit_success.txt"))


def launch_command(entry: Entry, config: str, extra: list[str], tpu: str) -> list[str]:
    cmd = entry.command(config, extra)
    if tpu:
        return [str(REPO / "launch" / "tpu.sh"), "run", tpu, "--wait", "--", *cmd, "--distributed"]
    return [sys.executable, *cmd[1:]]


def run_all(todo: list[Entry], config: str, extra: list[str], tpus: list[str], total: int) -> dict[int, int]:
    """Runs `todo` (one worker thread per TPU VM, or one local one); entry index -> exit code."""
    pending: queue.Queue[Entry] = queue.Queue()
    for e in todo:
        pending.put(e)
    codes: dict[int, int] = {}
    lock = threading.Lock()

    def worker(tpu: str) -> None:
        while True:
            try:
                entry = pending.get_nowait()
            except queue.Empty:
                return
            cmd = launch_command(entry, config, extra, tpu)
            where = f" on {tpu}" if tpu else ""
            with lock:
                print(f"[sweep {entry.index + 1}/{total}{where}] {shlex.join(cmd)}", flush=True)
            code = subprocess.call(cmd, cwd=REPO)
            with lock:
                codes[entry.index] = code
                print(f"[sweep {entry.index + 1}/{total}{where}] {entry.name}: exit code {code}", flush=True)
            if code != 0 and len(tpus) <= 1:
                return  # one after another: stop at the first failure, as a person watching would

    threads = [threading.Thread(target=worker, args=(t,), name=f"sweep-{t or 'local'}") for t in (tpus or [""])]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return codes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="NAME[:VARIANT] as for cast_jax.train")
    parser.add_argument("--sweep", required=True, help="a Python file defining get_sweep()")
    parser.add_argument("--root", required=True, help="parent folder (or gs:// URL) of the runs' workdirs")
    parser.add_argument("--tpu", default="", help="TPU VM / pod names, comma-separated: one run per VM at a time")
    parser.add_argument("--dry_run", action="store_true", help="print the commands only")
    args, extra = parser.parse_known_args(argv)
    tpus = [t for t in args.tpu.split(",") if t]
    all_entries = entries(args.config, load_sweep(args.sweep), args.root, extra)
    todo = []
    for e in all_entries:
        if finished(e):
            print(f"[sweep {e.index + 1}/{len(all_entries)}] {e.name}: finished (step {e.num_steps}), skipped")
        else:
            todo.append(e)
    if args.dry_run:
        for e in todo:
            print(f"[sweep {e.index + 1}/{len(all_entries)}] "
                  f"{shlex.join(launch_command(e, args.config, extra, tpus[0] if tpus else ''))}")
        return 0
    run_all(todo, args.config, extra, tpus, len(all_entries))
    # A run can exit 0 without finishing (preempted: it saved and stopped), so what counts is the checkpoint.
    unfinished = [e for e in todo if not finished(e)]
    for e in unfinished:
        print(f"[sweep] {e.name} did not finish ({e.workdir}); rerun the sweep to resume it", file=sys.stderr)
    print(f"[sweep] {len(all_entries) - len(unfinished)}/{len(all_entries)} runs finished", flush=True)
    return 1 if unfinished else 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
