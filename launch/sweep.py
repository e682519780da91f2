"""Runs a sweep: one `python -m cast_jax.train` per entry of a sweep file, each in its own workdir.

    python launch/sweep.py --config=nav:tiny --sweep=configs/sweeps/lr_seed.py --root=runs/lr_seed \\
        [--tpu=NAME] [--dry_run] [--config.FIELD=VALUE ...]

Runs go one after another, locally or (--tpu=NAME) on every worker of a TPU VM / pod through
launch/tpu.sh. Each workdir is ROOT/<overrides>, so rerunning the sweep resumes unfinished runs and
skips nothing silently: finished runs resume at their last step and exit at once.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cast_jax import cli  # noqa: E402
from cast_jax.train.sweeps import load_sweep, run_name  # noqa: E402


def commands(config: str, runs: list[dict], root: str, extra: list[str]) -> list[list[str]]:
    out = []
    for run in runs:
        overrides = [f"--config.{k}={v}" for k, v in run.items()]
        out.append(["python", "-m", "cast_jax.train", f"--config={config}", *extra, *overrides,
                    f"--config.workdir={root.rstrip('/')}/{run_name(run)}"])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="NAME[:VARIANT] as for cast_jax.train")
    parser.add_argument("--sweep", required=True, help="a Python file defining get_sweep()")
    parser.add_argument("--root", required=True, help="parent folder (or gs:// URL) of the runs' workdirs")
    parser.add_argument("--tpu", default="", help="run on this TPU VM / pod via launch/tpu.sh")
    parser.add_argument("--dry_run", action="store_true", help="print the commands only")
    args, extra = parser.parse_known_args(argv)
    runs = load_sweep(args.sweep)
    cmds = commands(args.config, runs, args.root, extra)
    for i, cmd in enumerate(cmds):
        if args.tpu:
            cmd = [str(REPO / "launch" / "tpu.sh"), "run", args.tpu, "--wait", "--", *cmd, "--distributed"]
        else:
            cmd = [sys.executable, *cmd[1:]]
        print(f"[sweep {i + 1}/{len(cmds)}] {shlex.join(cmd)}", flush=True)
        if not args.dry_run:
            code = subprocess.call(cmd, cwd=REPO)
            if code != 0:
                print(f"[sweep] run {i + 1} failed with exit code {code}; stopping", file=sys.stderr)
                return code
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
