"""The one training loop, for every task: resume-or-init, step, log, evaluate, checkpoint, stop on preemption."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm import tqdm

from cast_jax import fs
from cast_jax.errors import ConfigError
from cast_jax.policies.checkpoint import inference_params_key, restore_meta
from cast_jax.tasks.base import Batch, Task, build_task
from cast_jax.train import checkpoints
from cast_jax.train import mesh as mesh_lib
from cast_jax.train import metrics as metrics_lib
from cast_jax.train import optimizer as optimizer_lib
from cast_jax.train import state as state_lib
from cast_jax.train.step import make_eval_step, make_train_step

# Dispatch is asynchronous: without a bound the host runs a whole log interval ahead of the device, holding
# that many batches on device and leaving the input pipeline idle, then waits for all of them at the log.
STEPS_IN_FLIGHT = 2


def log(message: str) -> None:
    if jax.process_index() == 0:
        print(message, flush=True)


def check_batch_sizes(config: ml_collections.ConfigDict, num_devices: int, process_count: int) -> None:
    """The global batch splits evenly over hosts, devices and accumulation steps (checked before any compute)."""
    accum = config.optimizer.grad_accum_steps
    for key, size in (("batch_size", config.batch_size), ("eval.batch_size", config.eval.batch_size)):
        if size % process_count:
            raise ConfigError(f"config.{key}={size} does not divide across the {process_count} hosts")
        per = accum if key == "batch_size" else 1
        if size % (num_devices * per):
            what = f"{num_devices} devices" + (f" x optimizer.grad_accum_steps={accum}" if per > 1 else "")
            raise ConfigError(f"config.{key}={size} does not divide over {what}")


@dataclasses.dataclass
class Run:
    """What `train` builds before the first step (the dry run stops here)."""

    task: Task
    mesh: jax.sharding.Mesh
    tx: Any
    schedule: Any
    abstract: state_lib.TrainState
    shardings: state_lib.TrainState
    frozen: Any


def build(config: ml_collections.ConfigDict, task: Task, devices=None) -> Run:
    """The mesh, optimizer and the abstract, sharded layout of the state (nothing allocated)."""
    devices = list(jax.devices() if devices is None else devices)
    mesh = mesh_lib.make_mesh(config.mesh, devices)
    check_batch_sizes(config, len(devices), jax.process_count())
    abstract_params = jax.eval_shape(task.init_params, jax.random.PRNGKey(0))
    tx = optimizer_lib.make_optimizer(config.optimizer, config.num_steps, abstract_params)
    schedule = optimizer_lib.learning_rate_schedule(config.optimizer, config.num_steps)
    frozen = optimizer_lib.frozen_mask(abstract_params, config.optimizer.freeze)
    abstract = state_lib.abstract_state(task.init_params, tx, config.optimizer.ema_decay > 0)
    shardings = state_lib.state_shardings(abstract, mesh, config.mesh.min_shard_bytes)
    return Run(task, mesh, tx, schedule, abstract, shardings, frozen)


def global_batch(local: Batch, sharding: jax.sharding.NamedSharding) -> Batch:
    """Per-host numpy batch -> global jax arrays sharded over the mesh (each host contributes its rows)."""
    return jax.tree.map(lambda v: jax.make_array_from_process_local_data(sharding, np.asarray(v)), local)


def _check_local_batch(batch: Batch, expected: int, what: str) -> None:
    sizes = {jax.tree_util.keystr(path): np.shape(v)[0] for path, v in jax.tree_util.tree_leaves_with_path(batch)}
    if set(sizes.values()) != {expected}:
        raise ValueError(f"{what} batch: expected {expected} examples per host on every key, got {sizes}")


def evaluate(run: Run, config: ml_collections.ConfigDict, eval_step, params: Any) -> dict[str, float]:
    """The task's metrics over config.eval.num_batches batches of the held-out split (exact (sum, count) means)."""
    stream = run.task.eval_stream(jax.process_index(), jax.process_count())
    if stream is None:
        return {}
    sharding = mesh_lib.batch_sharding(run.mesh)
    totals: dict[str, list] = {}
    for i, local in zip(range(config.eval.num_batches), stream, strict=False):
        _check_local_batch(local, config.eval.batch_size // jax.process_count(), "eval")
        for k, (s, c) in eval_step(params, global_batch(local, sharding), i).items():
            totals.setdefault(k, []).append((s, c))
    out = {}
    for k, pairs in totals.items():
        s, c = np.sum(jax.device_get(pairs), axis=0)
        if c > 0:  # a group absent from the whole split has no value, rather than a misleading 0
            out[k] = float(s / c)
    return out


def _mean_metrics(history: list[dict[str, jax.Array]]) -> dict[str, float]:
    stacked = jax.device_get(history)
    return {k: float(np.mean([m[k] for m in stacked])) for k in stacked[0]}


def train(config: ml_collections.ConfigDict) -> dict[str, Any]:
    """Trains `config` in config.workdir, resuming from its latest checkpoint if there is one.

    Returns a summary: {"step": last step, "preempted": bool, "metrics": last logged train metrics}.
    """
    if not config.workdir:
        raise ConfigError("config.workdir is empty: set --config.workdir=DIR (a local path or gs:// URL)")
    optimizer_lib.learning_rate_schedule(config.optimizer, config.num_steps)  # validates the schedule's fields
    # A gs:// workdir in a bucket this machine may not write to fails here, naming it, before anything is built.
    fs.check_writable(config.workdir, "config.workdir")
    manager = checkpoints.make_manager(config.workdir, config.checkpoint)
    latest = manager.latest_step()
    metadata, meta = None, None
    if latest is not None:
        meta = restore_meta(manager, latest)
        checkpoints.check_compatible(meta["config"], config, config.workdir)
        metadata = meta["task"]
        if len(meta["data_state"]) != jax.process_count():
            raise ConfigError(f"{config.workdir}: checkpoint {latest} was written by {len(meta['data_state'])} "
                              f"processes, this run has {jax.process_count()}; the data streams cannot be resumed")
        if latest >= config.num_steps:  # finished: nothing to train, so no data stream to rebuild or restore
            manager.close()
            log(f"{config.workdir} is trained to step {latest} (num_steps {config.num_steps}): nothing to do")
            return {"step": int(latest), "preempted": False, "metrics": {}}
    task = build_task(config, metadata)
    # The task checks that its data and weights exist first: on a fresh machine that is what to fix first.
    stream = task.train_stream(jax.process_index(), jax.process_count())
    run = build(config, task)
    log(f"mesh {dict(run.mesh.shape)} over {jax.device_count()} devices ({jax.process_count()} processes); "
        f"state {_gib(per_device_bytes(run))} GiB per device")

    if meta is not None:
        stream.set_state(meta["data_state"][jax.process_index()])
    batches: Iterator[Batch] = iter(stream)

    target = state_lib.with_shardings(run.abstract, run.shardings)
    if latest is None:
        state = state_lib.init_sharded(run.task.init_params, run.tx, jax.random.PRNGKey(config.seed),
                                       config.optimizer.ema_decay > 0, run.shardings)
        state = dataclasses.replace(state, params=run.task.load_pretrained(state.params))
        if state.ema is not None:
            # A copy: the train step donates the state, and params and ema must not share buffers.
            state = dataclasses.replace(state, ema=jax.tree.map(jnp.copy, state.params))
        log(f"initialized a fresh run in {config.workdir}")
    else:
        state = checkpoints.restore_state(manager, latest, target)
        log(f"resumed {config.workdir} from step {latest}")
    metadata = run.task.metadata()

    base_rng = jax.random.PRNGKey(config.seed)
    batch_sharding = mesh_lib.batch_sharding(run.mesh)
    train_step = jax.jit(
        make_train_step(run.task.loss, run.tx, run.schedule, run.frozen, jax.random.fold_in(base_rng, 1), run.mesh,
                        config.optimizer.grad_accum_steps, config.optimizer.ema_decay),
        in_shardings=(run.shardings, batch_sharding), out_shardings=(run.shardings, mesh_lib.replicated(run.mesh)),
        donate_argnums=0)
    eval_step = jax.jit(make_eval_step(run.task.loss, run.task.evaluate, jax.random.fold_in(base_rng, 2)),
                        out_shardings=mesh_lib.replicated(run.mesh))

    writer = metrics_lib.MetricWriter(config.workdir, config, resumed_from=latest)
    n_frozen = sum(int(np.prod(a.shape)) for a, f in zip(jax.tree.leaves(run.abstract.params),
                                                         jax.tree.leaves(run.frozen), strict=True) if f)
    n_total = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(run.abstract.params))
    throughput = metrics_lib.Throughput(
        config.batch_size, run.task.tokens_per_example(),
        metrics_lib.train_flops_per_token(n_total - n_frozen, n_frozen),
        metrics_lib.peak_flops(jax.devices()[0], config.metrics.peak_flops), jax.device_count())
    watch = checkpoints.PreemptionWatch()
    local_batch = config.batch_size // jax.process_count()

    step = int(latest or 0)
    history: list[dict[str, jax.Array]] = []
    last_metrics: dict[str, float] = {}
    preempted = False
    progress = tqdm(total=config.num_steps, initial=step, desc="train", disable=jax.process_index() != 0,
                    dynamic_ncols=True, mininterval=5.0)
    throughput.start(step)
    try:
        while step < config.num_steps:
            local = next(batches)
            if step == latest or step == 0:
                _check_local_batch(local, local_batch, "train")
            state, step_metrics = train_step(state, global_batch(local, batch_sharding))
            step += 1
            progress.update(1)
            history.append(step_metrics)
            if len(history) > STEPS_IN_FLIGHT:
                jax.block_until_ready(history[-STEPS_IN_FLIGHT - 1])
            if step % config.log_interval == 0 or step == config.num_steps:
                last_metrics = {**_mean_metrics(history), **throughput.measure(step)}
                history = []
                writer.write(step, last_metrics)
            if config.eval_interval and (step % config.eval_interval == 0 or step == config.num_steps):
                params = state.ema if inference_params_key(config) == "ema" else state.params
                writer.write(step, evaluate(run, config, eval_step, params), prefix="val/")
                throughput.start(step)  # evaluation time is not training throughput
            preempted = watch.reached(step)
            if preempted or step % config.save_interval == 0 or step == config.num_steps:
                checkpoints.save(manager, step, state, config, metadata, stream.get_state(), force=preempted)
            if preempted:
                # Every process says which step it saved (they agree: see checkpoints.PreemptionWatch).
                who = f"process {jax.process_index()}: " if jax.process_count() > 1 else ""
                print(f"{who}preemption notice: saved step {step}; rerun the same command to resume", flush=True)
                break
    finally:
        progress.close()
        manager.wait_until_finished()
        manager.close()
        writer.close()
        watch.close()
    return {"step": step, "preempted": preempted, "metrics": last_metrics}


def per_device_bytes(run: Run) -> int:
    """Bytes of the train state on the most loaded device, by the sharding rule."""
    sizes = dict(run.mesh.shape)
    total = 0
    for a, s in zip(jax.tree.leaves(run.abstract), jax.tree.leaves(run.shardings), strict=True):
        total += mesh_lib.bytes_per_device(a.shape, np.dtype(a.dtype).itemsize, s.spec, sizes)
    return total


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f}"
