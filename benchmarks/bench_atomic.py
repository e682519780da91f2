"""Atomic-policy figures: command following on held-out frames, sampling latency, training throughput.

    python benchmarks/bench_atomic.py follow --workdir=W [--per_command=100] [--method=ddpm]
        Confusion matrix of a trained run (python -m cast_jax.train --config=atomic:tiny --config.workdir=W) on
        its validation split: rows = the command given, columns = the band the sampled chunk falls in (the
        decomposition's bands). "own" gives each held-out frame the command it executed; "all" gives every
        frame every command (how counterfactual generation uses the policy).
    python benchmarks/bench_atomic.py speed [--config=atomic:demo] [--data_dir=TFDS --data_name=NAME]
                                            [--pipeline_batches=20] [--train_steps=10] [--batch=64] [--train_batch=N]
        Where a training step's time goes: the input pipeline alone (ms per batch), the trainer's jitted step
        (optimizer, EMA) on one fixed, already materialized batch (compile time, ms per step, examples/s), and
        both together as the trainer runs them; then sampling chunks/s of a batch for DDPM (every training
        step) and DDIM, and of AtomicPolicy.sample one chunk per call (how the augmentation's counterfactual
        actions stage calls it). The data is the config's (the synthetic worlds, built into the cache on
        first use) or an RLDS dataset, e.g. the demo's explorer trajectories:
        --data_dir=~/.cache/cast_jax/demo/<data key>/generated/tfds --data_name=sim_explored.
        --pipeline_batches=0 skips the data (fake batches). Timings on a shared machine are noisy: compare
        runs made back to back.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.augment.decompose import chunk_band
from cast_jax.models import atomic as model_lib
from cast_jax.models import diffusion
from cast_jax.policies import AtomicPolicy, open_run
from cast_jax.tasks.atomic import AtomicTask

COLUMNS = [*ATOMIC_COMMANDS, "none"]


def confusion(policy: AtomicPolicy, images: np.ndarray, masks: np.ndarray, commands: list[str], seed: int,
              batch: int) -> np.ndarray:
    """[6, 7] counts: given command x band of the sampled chunk (last column: no band)."""
    out = np.zeros((len(ATOMIC_COMMANDS), len(COLUMNS)), int)
    for start in range(0, len(commands), batch):
        part = slice(start, start + batch)
        chunk = policy.sample(images[part], commands[part], seed=seed + start, image_mask=masks[part])
        bands = np.asarray(chunk_band(chunk))
        for c, b in zip(commands[part], bands, strict=True):
            out[ATOMIC_COMMANDS.index(c), b if b >= 0 else -1] += 1
    return out


def held_out(task: AtomicTask, per_command: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to `per_command` held-out samples of each command from the validation split's ordered pass:
    (images uint8 [N, C, h, w, 3], image_mask [N, C], command indices [N])."""
    from cast_jax.tasks.atomic import AtomicBatch

    pipeline = task.pipeline(task.config.data.eval_split, 60, seed=0, train=False)
    images, masks, commands = [], [], []
    counts = np.zeros(len(ATOMIC_COMMANDS), int)
    for raw in pipeline:
        batch = AtomicBatch.from_pipeline(raw, task.model_config)
        for i, c in enumerate(batch.command_index):
            if counts[c] < per_command:
                counts[c] += 1
                images.append(batch.image[i])
                masks.append(batch.image_mask[i])
                commands.append(c)
        if (counts >= per_command).all():
            break
    return np.stack(images), np.stack(masks), np.asarray(commands)


def print_matrix(title: str, counts: np.ndarray) -> None:
    print(f"\n{title} (rows: command given; columns: band of the sampled chunk; % of the row)")
    print(f"{'':>14}" + "".join(f"{c:>14}" for c in COLUMNS))
    for i, name in enumerate(ATOMIC_COMMANDS):
        row = counts[i] / max(counts[i].sum(), 1) * 100
        print(f"{name:>14}" + "".join(f"{v:>13.1f}%" for v in row) + f"   (n={counts[i].sum()})")


def follow(args: argparse.Namespace) -> None:
    run = open_run(args.workdir)
    task = AtomicTask(ml_collections.ConfigDict(run.config), run.metadata)
    images, masks, commands = held_out(task, args.per_command)
    policy = AtomicPolicy.load(args.workdir, method=args.method, ddim_steps=args.ddim_steps)
    counts = confusion(policy, images, masks, [ATOMIC_COMMANDS[c] for c in commands], seed=1, batch=args.batch)
    print(f"run {args.workdir} step {run.step} (use_command={task.model_config.use_command}), sampler "
          f"{args.method}; held-out samples per command: {np.bincount(commands, minlength=6).tolist()}")
    print_matrix("own: each held-out frame with the command it executed", counts)
    rng = np.random.default_rng(0)
    frames_all = rng.permutation(len(commands))[: args.per_command]
    k = len(ATOMIC_COMMANDS)
    counts_all = confusion(policy, np.repeat(images[frames_all], k, axis=0), np.repeat(masks[frames_all], k, axis=0),
                           list(ATOMIC_COMMANDS) * len(frames_all), seed=2, batch=args.batch)
    print_matrix(f"all: {len(frames_all)} held-out frames, each with every command", counts_all)
    share = lambda m: {c: round(float(m[i, i] / max(m[i].sum(), 1)), 3) for i, c in enumerate(ATOMIC_COMMANDS)}
    print("\n" + json.dumps({"own": share(counts), "all": share(counts_all)}))


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def speed(args: argparse.Namespace) -> None:
    """Where a training step's time goes (input pipeline alone, the trainer's jitted step on a fixed batch, both
    together as the trainer runs them) and sampling throughput (a batch, and one chunk per call as the
    augmentation's counterfactual-actions stage calls it)."""
    import dataclasses
    import tempfile

    from cast_jax.data.normalization import ActionNormalization
    from cast_jax.tasks.atomic import AtomicBatch
    from cast_jax.train import loop
    from cast_jax.train import mesh as mesh_lib
    from cast_jax.train import state as state_lib
    from cast_jax.train.step import make_train_step
    from configs import atomic as atomic_config

    config = atomic_config.get_config(args.config.partition(":")[2] or None)
    if args.data_dir:  # e.g. the demo's explorer trajectories: DEMO_CACHE/generated/tfds, --data_name=sim_explored
        config.data.source, config.data.data_dir, config.data.name = "rlds", args.data_dir, args.data_name
    if args.train_batch:
        config.batch_size = args.train_batch
    config.workdir = tempfile.mkdtemp(prefix="bench_atomic_")
    batch_size = config.batch_size
    task = AtomicTask(config)
    cfg = task.model_config
    print(f"{args.config}: {jax.devices()[0].device_kind} x {jax.device_count()}, training batch {batch_size}, "
          f"frames {cfg.context} x {tuple(cfg.input_size)}, {cfg.diffusion_steps} diffusion steps")

    # 1. The input pipeline alone.
    fixed = None
    pipeline_ms = float("nan")
    if args.pipeline_batches:
        t0 = time.perf_counter()
        stream = iter(task.train_stream(0, 1))
        fixed = next(stream)
        first = time.perf_counter() - t0
        pipeline_ms = _median_ms(lambda: next(stream), args.pipeline_batches)
        print(f"pipeline: first batch after {first:.1f} s (statistics, shuffle buffer); then {pipeline_ms:.1f} ms "
              f"per batch, {batch_size / pipeline_ms * 1e3:.0f} examples/s (median of {args.pipeline_batches})")
    else:
        task._normalizations = {"fake": ActionNormalization.identity(cfg.action_dim)}  # no data read
    if fixed is None:
        fixed = AtomicBatch.fake(cfg, batch_size)

    # 2. The trainer's jitted step (optimizer, schedule, EMA) on one fixed, already materialized batch.
    run = loop.build(config, task)
    state = state_lib.init_sharded(task.init_params, run.tx, jax.random.PRNGKey(0), config.optimizer.ema_decay > 0,
                                   run.shardings)
    if state.ema is not None:
        state = dataclasses.replace(state, ema=jax.tree.map(jnp.copy, state.params))
    n_params = sum(x.size for x in jax.tree.leaves(state.params))
    sharding = mesh_lib.batch_sharding(run.mesh)
    train_step = jax.jit(
        make_train_step(task.loss, run.tx, run.schedule, run.frozen, jax.random.PRNGKey(1), run.mesh,
                        config.optimizer.grad_accum_steps, config.optimizer.ema_decay),
        in_shardings=(run.shardings, sharding), out_shardings=(run.shardings, mesh_lib.replicated(run.mesh)),
        donate_argnums=0)
    batch = loop.global_batch(fixed, sharding)
    t0 = time.perf_counter()
    state, metrics = train_step(state, batch)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    state, metrics = train_step(state, batch)
    jax.block_until_ready(metrics)
    holder = {"state": state}

    def one_step():
        holder["state"], m = train_step(holder["state"], batch)
        jax.block_until_ready(m)

    step_ms = _median_ms(one_step, args.train_steps)
    print(f"train step ({n_params / 1e6:.2f}M parameters): compile + first step {compile_s:.1f} s; then "
          f"{step_ms:.1f} ms per step on a fixed batch, {batch_size / step_ms * 1e3:.0f} examples/s "
          f"(median of {args.train_steps})")

    # 3. Both, as the trainer runs them (asynchronous dispatch, loop.STEPS_IN_FLIGHT steps in flight).
    if args.pipeline_batches:
        in_flight = []
        t0 = time.perf_counter()
        for _ in range(args.train_steps):
            holder["state"], m = train_step(holder["state"], loop.global_batch(next(stream), sharding))
            in_flight.append(m)
            if len(in_flight) > loop.STEPS_IN_FLIGHT:
                jax.block_until_ready(in_flight.pop(0))
        jax.block_until_ready(in_flight)
        both_ms = (time.perf_counter() - t0) / args.train_steps * 1e3
        print(f"train with the pipeline: {both_ms:.1f} ms per step, {1e3 / both_ms:.2f} steps/s, "
              f"{batch_size / both_ms * 1e3:.0f} examples/s (the pipeline alone: {pipeline_ms:.1f} ms, the step "
              f"alone: {step_ms:.1f} ms)")

    # 4. Sampling: one jitted batch per sampler, and AtomicPolicy.sample one chunk per call (stage 6's use).
    params = holder["state"].params
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (args.batch, cfg.context, *cfg.input_size, 3), np.uint8)
    command = model_lib.encode_commands([ATOMIC_COMMANDS[i % 6] for i in range(args.batch)], cfg)
    keys = jax.random.split(jax.random.key(0), args.batch)
    schedule = diffusion.squared_cosine_schedule(cfg.diffusion_steps)
    for name, (timesteps, eta) in (("ddpm", diffusion.ddpm_timesteps(schedule)),
                                   ("ddim", diffusion.ddim_timesteps(schedule, args.ddim_steps))):
        sample = jax.jit(lambda p, i, c, k, t=timesteps, e=eta: model_lib.sample_chunks(cfg, p, i, c, k, t, e))
        sample(params, images, command, keys).block_until_ready()
        ms = _median_ms(lambda s=sample: s(params, images, command, keys).block_until_ready(), args.repeats)
        print(f"sample {name} {len(timesteps):>2} steps: {ms:8.1f} ms per batch of {args.batch}, "
              f"{args.batch / ms * 1e3:.0f} chunks/s (median of {args.repeats})")
    policy = AtomicPolicy(cfg, params, task.normalization())
    policy.sample(images[:1], [ATOMIC_COMMANDS[0]], seed=0)
    calls = max(args.repeats * 4, 10)
    t0 = time.perf_counter()
    for i in range(calls):
        policy.sample(images[i % args.batch][None], [ATOMIC_COMMANDS[i % 6]], seed=i)
    rate = calls / (time.perf_counter() - t0)
    print(f"AtomicPolicy.sample ddpm, one chunk per call (the counterfactual-actions stage): {1e3 / rate:.1f} ms per "
          f"call, {rate:.1f} chunks/s ({calls} calls)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("follow")
    f.add_argument("--workdir", required=True)
    f.add_argument("--per_command", type=int, default=100)
    f.add_argument("--batch", type=int, default=120)
    f.add_argument("--method", default="ddpm", choices=["ddpm", "ddim"])
    f.add_argument("--ddim_steps", type=int, default=5)
    s = sub.add_parser("speed")
    s.add_argument("--config", default="atomic:demo")
    s.add_argument("--data_dir", default="", help="an RLDS dataset's TFDS folder instead of the config's data")
    s.add_argument("--data_name", default="sim_explored")
    s.add_argument("--pipeline_batches", type=int, default=20, help="batches timed from the input pipeline alone "
                   "(0: no data, fake batches)")
    s.add_argument("--batch", type=int, default=64)
    s.add_argument("--ddim_steps", type=int, default=5)
    s.add_argument("--repeats", type=int, default=5)
    s.add_argument("--train_steps", type=int, default=10)
    s.add_argument("--train_batch", type=int, default=0, help="training batch (default: the config's; the "
                   "default config's 256 needs more than 24 GiB on a CPU)")
    args = parser.parse_args()
    follow(args) if args.command == "follow" else speed(args)


if __name__ == "__main__":
    main()
