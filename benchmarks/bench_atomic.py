"""Atomic-policy figures: command following on held-out frames, sampling latency, training throughput.

    python benchmarks/bench_atomic.py follow --workdir=W [--per_command=100] [--method=ddpm]
        Confusion matrix of a trained run (python -m cast_jax.train --config=atomic:tiny --config.workdir=W) on
        its validation split: rows = the command given, columns = the band the sampled chunk falls in (the
        decomposition's bands). "own" gives each held-out frame the command it executed; "all" gives every
        frame every command (how counterfactual generation uses the policy).
    python benchmarks/bench_atomic.py speed [--config=atomic:tiny] [--batch=64] [--ddim_steps=5] [--train_batch=N]
        Sampling latency of a batch for DDPM (all training steps) and DDIM, and training steps/s.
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


def speed(args: argparse.Namespace) -> None:
    from cast_jax.train import optimizer as optimizer_lib
    from configs import atomic as atomic_config

    config = atomic_config.get_config(args.config.partition(":")[2] or None)
    cfg = model_lib.AtomicModelConfig.from_dict(config.model.to_dict())
    params = model_lib.init_params(cfg, jax.random.key(0))
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (args.batch, cfg.context, *cfg.input_size, 3), np.uint8)
    command = model_lib.encode_commands([ATOMIC_COMMANDS[i % 6] for i in range(args.batch)], cfg)
    keys = jax.random.split(jax.random.key(0), args.batch)
    schedule = diffusion.squared_cosine_schedule(cfg.diffusion_steps)
    n_params = sum(x.size for x in jax.tree.leaves(params))
    print(f"{args.config}: {n_params / 1e6:.2f}M parameters, batch {args.batch}, "
          f"{jax.devices()[0].device_kind} x {jax.device_count()}")
    for name, (timesteps, eta) in (("ddpm", diffusion.ddpm_timesteps(schedule)),
                                   ("ddim", diffusion.ddim_timesteps(schedule, args.ddim_steps))):
        run = jax.jit(lambda p, i, c, k, t=timesteps, e=eta: model_lib.sample_chunks(cfg, p, i, c, k, t, e))
        run(params, images, command, keys).block_until_ready()
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            run(params, images, command, keys).block_until_ready()
            times.append(time.perf_counter() - t0)
        print(f"sample {name} {len(timesteps):>2} steps: {np.median(times) * 1e3:8.1f} ms per batch of {args.batch} "
              f"(median of {args.repeats})")
    tx = optimizer_lib.make_optimizer(config.optimizer, config.num_steps, params)
    train_batch = args.train_batch or config.batch_size
    actions = jnp.asarray(rng.uniform(-1, 1, (train_batch, cfg.horizon, 2)), jnp.float32)
    train_images = rng.integers(0, 256, (train_batch, cfg.context, *cfg.input_size, 3), np.uint8)
    train_command = model_lib.encode_commands([ATOMIC_COMMANDS[i % 6] for i in range(train_batch)], cfg)

    @jax.jit
    def step(p, opt_state, batch, r):  # the batch is an argument: closed-over arrays would be constant-folded
        loss, grads = jax.value_and_grad(lambda q: model_lib.denoising_loss(cfg, q, *batch, r).mean())(p)
        updates, opt_state = tx.update(grads, opt_state, p)
        return jax.tree.map(jnp.add, p, updates), opt_state, loss

    batch = (train_images, train_command, actions)
    opt_state = tx.init(params)
    params, opt_state, _ = step(params, opt_state, batch, jax.random.key(1))
    jax.block_until_ready(params)
    t0 = time.perf_counter()
    for i in range(args.train_steps):
        params, opt_state, loss = step(params, opt_state, batch, jax.random.key(i))
    jax.block_until_ready(loss)
    rate = args.train_steps / (time.perf_counter() - t0)
    print(f"train: {rate:.2f} steps/s at batch {train_batch} ({rate * train_batch:.0f} samples/s; model only, "
          "the trainer's log has steps_per_s with the input pipeline)")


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
    s.add_argument("--config", default="atomic:tiny")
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
