"""``python -m cast_jax.train --config=NAME[:VARIANT] [--config.a.b=value ...] [options]``

Options:
  --dry_run                 print the sharding plan and per-device memory, allocate nothing, exit
  --devices=N               with --dry_run: plan for N devices instead of the local ones
  --coordinator_address=H:P --num_processes=N --process_id=I
                            multi-process run on machines that JAX cannot detect by itself
  --distributed             call jax.distributed.initialize() with auto-detection (TPU pods, SLURM)
  --debug                   show the traceback of a bad-input error too (or set CAST_JAX_DEBUG=1)

On a TPU pod, run the same command on every worker (launch/tpu.sh does); each host reads its own shard.
Rerunning the same command with the same workdir resumes from the latest complete checkpoint.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from cast_jax import cli
from cast_jax.errors import ConfigError
from cast_jax.train.config_loading import config_from_args, split_config_args


def parse_args(argv: Sequence[str]) -> tuple[argparse.Namespace, str, list[tuple[str, str]]]:
    spec, overrides, rest = split_config_args(argv)
    parser = argparse.ArgumentParser(prog="python -m cast_jax.train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dry_run", action="store_true")
    parser.add_argument("--devices", type=int, default=0)
    parser.add_argument("--coordinator_address", default="")
    parser.add_argument("--num_processes", type=int, default=0)
    parser.add_argument("--process_id", type=int, default=-1)
    parser.add_argument("--distributed", action="store_true")
    args = parser.parse_args(rest)
    if spec is None:
        parser.error("--config=NAME[:VARIANT] is required (e.g. --config=nav:tiny)")
    return args, spec, overrides


# JAX's default coordinator port; CAST_JAX_COORDINATOR_PORT moves it (several jobs sharing one set of hosts).
DEFAULT_COORDINATOR_PORT = 8476


def _tpu_workers() -> list[str]:
    """Every worker's address where the environment names them (TPU VMs on GKE, the launcher's tests)."""
    return [h for h in os.environ.get("TPU_WORKER_HOSTNAMES", "").split(",") if h]


def _on_tpu_pod() -> bool:
    """Several TPU VM workers (set by the TPU runtime on every worker of a pod slice)."""
    return len(_tpu_workers()) > 1


def _cpu_only() -> bool:
    return os.environ.get("JAX_PLATFORMS", "").strip().lower() == "cpu"


def initialize_distributed(args: argparse.Namespace) -> None:
    import jax

    def explicit(address: str, num_processes: int, process_id: int) -> None:
        # CPU processes need a collectives implementation to talk over the network (only the CPU backend
        # reads this setting; accelerators use their own interconnect).
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=address, num_processes=num_processes, process_id=process_id)

    if args.coordinator_address or args.num_processes:
        if not (args.coordinator_address and args.num_processes > 0 and args.process_id >= 0):
            raise ConfigError("--coordinator_address, --num_processes and --process_id go together")
        explicit(args.coordinator_address, args.num_processes, args.process_id)
    elif args.distributed or _on_tpu_pod():
        workers = _tpu_workers()
        if "TPU_WORKER_ID" in os.environ and len(workers) == 1:
            return  # a single-host TPU VM: one process, nothing to form
        if _cpu_only() and len(workers) > 1 and "TPU_WORKER_ID" in os.environ:
            # CPU processes standing in for a pod's workers: JAX detects pods from the TPU runtime only, so
            # the coordinator (worker 0) and this process's place come from the same variables it reads.
            port = int(os.environ.get("CAST_JAX_COORDINATOR_PORT", DEFAULT_COORDINATOR_PORT))
            explicit(f"{workers[0]}:{port}", len(workers), int(os.environ["TPU_WORKER_ID"]))
        else:
            jax.distributed.initialize()


def main(argv: Sequence[str] | None = None) -> int:
    args, spec, overrides = parse_args(sys.argv[1:] if argv is None else argv)
    config = config_from_args(spec, overrides)
    if args.dry_run:
        from cast_jax.train import plan

        print(plan.describe(config, args.devices or None))
        return 0
    initialize_distributed(args)
    from cast_jax.train import loop

    summary = loop.train(config)
    return 0 if summary["step"] >= config.num_steps or summary["preempted"] else 1


if __name__ == "__main__":
    sys.exit(cli.run(main))
