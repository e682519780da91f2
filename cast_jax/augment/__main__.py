"""``python -m cast_jax.augment --config=augment[:VARIANT] --config.src=ROOT --config.out=DIR
--config.atomic_policy=WORKDIR [--config.a.b=value ...] [--dry_run]``: unlabeled trajectories -> a CAST RLDS
dataset.

``--dry_run`` prints the VLM requests and estimated cost per stage (cast_jax.augment.estimate) and sends nothing.

Stages and resumption: cast_jax.augment.pipeline; for manipulation (--config=augment:manip, Bridge-layout
episodes with subtask labels), cast_jax.augment.manip. Prints one summary line per stage (with the rows this run
wrote and its seconds), the dataset's episodes and the VLM counters.
"""

from __future__ import annotations

import sys

from cast_jax import cli
from cast_jax.train.config_loading import config_from_args, split_config_args


def main(argv: list[str]) -> int:
    from cast_jax.augment import estimate, manip, pipeline, remote

    dry_run = "--dry_run" in argv
    spec, overrides, rest = split_config_args([a for a in argv if a != "--dry_run"])
    if rest:
        raise cli.UsageError(f"unknown arguments {rest}; expected --config=augment[:VARIANT], --config.a.b=value "
                             "and --dry_run")
    config = config_from_args(spec or "augment", overrides)
    manipulation = config.get("domain", "nav") == "manip"
    if dry_run and manipulation:
        raise cli.UsageError("--dry_run estimates the navigation stages; a manipulation run asks one "
                             "manip_counterfactual request per subtask boundary")
    remote_out = config.out
    with remote.staged(config) as (config, origin):  # a gs:// src / out: worked on in local staging folders
        if dry_run:
            print(estimate.describe(estimate.estimate(config)))
            return 0
        summary = (manip.run if manipulation else pipeline.run)(config, origin)
    seconds, written = summary["seconds"], summary["rows_written"]
    for stage, counts in summary["stages"].items():
        print(f"{stage}: " + ", ".join(f"{k} {v}" for k, v in counts.items())
              + f" [{written[stage]} rows written, {seconds[stage]:.2f} s]")
    print(f"write: {seconds['write']:.2f} s; report: {seconds['report']:.2f} s")
    print("episodes: " + ", ".join(f"{k} {v}" for k, v in summary["episodes"].items()))
    vlm = summary["vlm"]
    print(f"vlm: {vlm['requests_sent']} requests sent in {vlm['calls']} calls, {vlm['cache_hits']} answered "
          f"from the store; rows written: {sum(summary['rows_written'].values())}")
    usage = summary["vlm_usage"]
    if usage["cost_usd"] is not None:
        print(f"vlm usage (all stored answers): {usage['input_tokens']} input + {usage['output_tokens']} output "
              f"tokens, ${usage['cost_usd']:.4f}")
    print(f"dataset: {remote_out}/tfds/{config.name}; report: {remote_out}/report.md")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
