#!/usr/bin/env python3
"""A stand-in for `gcloud compute tpus tpu-vm ...` that runs TPU VM workers as local processes.

Put on PATH as `gcloud` by tests/launch/fake_env.sh. Every call is appended to
$FAKE_GCLOUD_ROOT/calls.jsonl (its argv) before anything else, so tests can check what the launcher asked for.

A VM is a folder $FAKE_GCLOUD_ROOT/tpus/NAME/ with one home folder per worker (worker-<i>/home); the worker
count follows the accelerator type as on Cloud TPU (v4-8: 1 host, v4-16: 2, v4-32: 4; 4 chips per host).
`ssh --worker=all --command=CMD` runs CMD with bash on every worker at once, each with the environment a TPU
VM gives a job: HOME, TPU_WORKER_ID, TPU_WORKER_HOSTNAMES (every worker's address, here all loopback),
TPU_ACCELERATOR_TYPE, plus CAST_JAX_COORDINATOR_PORT (a free port per VM, so simultaneous fake VMs do not
collide on JAX's default coordinator port) and the caller's environment (the image's); FAKE_TPU_WORKER_ENV
(JSON, {"1": {"VAR": "value"}}) gives one worker more, to make it differ from the others. Output goes
through unprefixed, as gcloud prints it; the exit code is the largest of the workers'.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

CHIPS_PER_HOST = {"v4": 4, "v5litepod": 8, "v5p": 4, "v6e": 8, "v3": 8, "v2": 8}


def root() -> Path:
    return Path(os.environ["FAKE_GCLOUD_ROOT"])


def fail(message: str, code: int = 1) -> None:
    print(f"ERROR: (gcloud.compute.tpus.tpu-vm) {message}", file=sys.stderr)
    sys.exit(code)


def hosts(accelerator_type: str) -> int:
    family, _, cores = accelerator_type.partition("-")
    if family not in CHIPS_PER_HOST or not cores.isdigit():
        fail(f"INVALID_ARGUMENT: unknown accelerator type {accelerator_type!r}")
    chips = int(cores) // 2 if family in ("v2", "v3", "v4", "v5p") else int(cores)  # v4-16 = 16 cores = 8 chips
    return max(1, chips // CHIPS_PER_HOST[family])


def options(args: list[str]) -> tuple[list[str], dict[str, str]]:
    positional, flags = [], {}
    for a in args:
        if a.startswith("--"):
            key, _, value = a[2:].partition("=")
            flags[key] = value
        else:
            positional.append(a)
    return positional, flags


def vm(name: str) -> dict:
    meta = root() / "tpus" / name / "meta.json"
    if not meta.is_file():
        fail(f"NOT_FOUND: projects/fake/locations/zone/nodes/{name} was not found")
    return json.loads(meta.read_text())


def workers(name: str, which: str) -> list[int]:
    n = vm(name)["workers"]
    if which == "all":
        return list(range(n))
    if not which.isdigit() or int(which) >= n:
        fail(f"INVALID_ARGUMENT: --worker={which}: the VM has workers 0..{n - 1}")
    return [int(which)]


def home(name: str, worker: int) -> Path:
    return root() / "tpus" / name / f"worker-{worker}" / "home"


def remote(path: str, name: str, worker: int) -> Path:
    """A worker's path (`~/x`, `x` relative to the home, or absolute inside the home) on this machine."""
    rel = path[2:] if path.startswith("~/") else path.lstrip("/")
    return home(name, worker) / rel


def create(args: list[str]) -> None:
    (name,), flags = options(args)
    folder = root() / "tpus" / name
    if folder.exists():
        fail(f"ALREADY_EXISTS: node {name} already exists")
    n = hosts(flags.get("accelerator-type", "v2-8"))
    for i in range(n):
        home(name, i).mkdir(parents=True)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    meta = {"name": name, "workers": n, "type": flags.get("accelerator-type"), "version": flags.get("version"),
            "zone": flags.get("zone"), "spot": "spot" in flags, "port": port}
    (folder / "meta.json").write_text(json.dumps(meta))
    print(f"Created tpu [{name}].", file=sys.stderr)


def delete(args: list[str]) -> None:
    (name,), _ = options(args)
    vm(name)
    shutil.rmtree(root() / "tpus" / name)
    print(f"Deleted tpu [{name}].", file=sys.stderr)


def describe(args: list[str]) -> None:
    (name,), flags = options(args)
    meta = vm(name)
    if flags.get("format") == "value(networkEndpoints.len())":
        print(meta["workers"])
    else:
        print(json.dumps({"name": name, "acceleratorType": meta["type"], "state": "READY",
                          "networkEndpoints": [{"ipAddress": "127.0.0.1"}] * meta["workers"]}))


def scp(args: list[str]) -> None:
    (src, dst), flags = options(args)
    remote_src = ":" in src and not src.startswith("/")
    name = (src if remote_src else dst).partition(":")[0]
    for w in workers(name, flags.get("worker", "0")):
        if remote_src:
            pattern = src.partition(":")[2]
            base = remote(pattern.rstrip("*").rstrip("/") or ".", name, w)
            sources = sorted(base.iterdir()) if pattern.endswith("*") else [base]
            target = Path(dst)
        else:
            sources, target = [Path(src)], remote(dst.partition(":")[2], name, w)
        for s in sources:
            if not s.exists():
                fail(f"scp: {s}: No such file or directory")
            to = target / s.name if target.is_dir() else target
            if s.is_dir():
                if "recurse" not in flags:
                    fail(f"scp: {s}: not a regular file (use --recurse)")
                shutil.copytree(s, to, dirs_exist_ok=True)
            else:
                shutil.copy2(s, to)


def ssh(args: list[str]) -> int:
    (name,), flags = options(args)
    meta = vm(name)
    if "command" not in flags:
        fail("this fake gcloud runs commands only (--command=...), no interactive shell")
    chosen = workers(name, flags.get("worker", "0"))
    procs = []
    for w in chosen:
        env = dict(os.environ)
        env.update({"HOME": str(home(name, w)), "TPU_WORKER_ID": str(w),
                    "TPU_WORKER_HOSTNAMES": ",".join(["127.0.0.1"] * meta["workers"]),
                    "TPU_ACCELERATOR_TYPE": meta["type"] or "", "CAST_JAX_COORDINATOR_PORT": str(meta["port"])})
        env.update(json.loads(os.environ.get("FAKE_TPU_WORKER_ENV", "{}")).get(str(w), {}))
        env.pop("FAKE_GCLOUD_ROOT", None)  # a worker sees a VM, not the fake
        procs.append(subprocess.Popen(["bash", "-c", flags["command"]], cwd=home(name, w), env=env))
    return max(p.wait() for p in procs)


def main(argv: list[str]) -> int:
    folder = root()
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "calls.jsonl", "a") as f:
        f.write(json.dumps(argv) + "\n")
    if argv[:3] != ["compute", "tpus", "tpu-vm"] or len(argv) < 4:
        fail(f"this fake gcloud knows `compute tpus tpu-vm ...` only, not {argv}")
    verb, rest = argv[3], argv[4:]
    if verb == "ssh":
        return ssh(rest)
    commands = {"create": create, "delete": delete, "describe": describe, "scp": scp}
    if verb not in commands:
        fail(f"unknown command {verb}")
    commands[verb](rest)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
