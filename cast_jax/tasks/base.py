"""The contract between the generic trainer (cast_jax/train/) and a model family (VLA, atomic policy).

The trainer owns the mesh, shardings, optimizer, checkpoints, metrics and the loop; a task owns its model,
its data and its loss. Everything the trainer calls inside `jit` is a pure function of arrays.

A run's config names its task by import path (``config.task = "cast_jax.tasks.vla.VLATask"``); the trainer
builds it with ``TaskClass(config, metadata)``, where `metadata` is None for a fresh run and the dict a
previous `metadata()` returned when resuming or loading a checkpoint: a task must then reuse what it
stored (dataset statistics, tokenizer) instead of recomputing it, so a resumed or served model sees
exactly the preprocessing it was trained with.

Batches are typed pytrees of numpy arrays with a leading (per-host) batch axis (`VLABatch`, `AtomicBatch`);
the trainer assembles the global batch across hosts and shards it over the mesh's ("data", "fsdp") axes.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from typing import Any, Protocol

import jax
import ml_collections

from cast_jax.policies import Policy

Params = Any
Batch = Any  # a pytree of arrays with a leading batch axis (VLABatch, AtomicBatch)
Metrics = dict[str, jax.Array]
# An evaluation metric as (sum, count) over the examples of one batch, so the trainer's average over the
# whole held-out split is exact, also for per-group metrics (per branch, per dataset) that a batch may
# hold few or none of. The reported value is sum(sums) / sum(counts).
SumCount = tuple[jax.Array, jax.Array]


class DataStream(Protocol):
    """A resumable, per-host stream of batches."""

    def __iter__(self) -> Iterator[Batch]: ...

    def get_state(self) -> dict[str, Any]:
        """JSON-serializable position right after the last batch yielded (saved with every checkpoint).

        Prefetching streams must count yielded batches, not produced ones: the trainer saves this after
        step N and expects batch N + 1 to come next after `set_state`.
        """
        ...

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from a position returned by `get_state` (called before iterating)."""
        ...


class Task(Protocol):
    """A trainable model family. Constructed as ``TaskClass(config, metadata=None)`` (see above)."""

    def train_stream(self, process_index: int, process_count: int) -> DataStream:
        """This host's share of the training data: batches of config.batch_size // process_count examples.

        Called before any compute: raise a clear error here when something training needs (data, pretrained
        weights) is missing, rather than in the constructor, which also serves dry runs and checkpoints."""
        ...

    def eval_stream(self, process_index: int, process_count: int) -> DataStream | None:
        """This host's share of the held-out split from its beginning (called at every evaluation), or None."""
        ...

    def init_params(self, rng: jax.Array) -> Params:
        """Fresh (or pretrained, from config.init_from) parameters; jittable under `jax.eval_shape`.

        Pretrained weights are loaded outside `jit` by `load_pretrained`; this returns the random init.
        """
        ...

    def load_pretrained(self, params: Params) -> Params:
        """`params` (random init, already sharded) with pretrained weights from config.init_from merged in;
        returns `params` unchanged when config.init_from is empty. Raises on missing or unexpected keys."""
        ...

    def loss(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, Metrics]:
        """Training-mode scalar loss and scalar metrics (means over the batch). Pure and jittable."""
        ...

    def evaluate(self, params: Params, batch: Batch, rng: jax.Array) -> dict[str, SumCount]:
        """Inference-mode metrics on a held-out batch as (sum, count) pairs (e.g. sampled-action error).
        Pure and jittable."""
        ...

    def tokens_per_example(self) -> int:
        """Sequence positions the model processes per example (for tokens/s and the MFU estimate)."""
        ...

    def metadata(self) -> dict[str, Any]:
        """JSON-serializable facts a checkpoint needs to be used later (dataset statistics, tokenizer and
        action-bin specs, model config); stored with every checkpoint and passed back to the constructor."""
        ...

    def make_policy(self, params: Params) -> Policy:
        """Wraps trained parameters (host or device arrays) for acting, with the training preprocessing (the
        policy `cast_jax.policies.load` builds from this task's checkpoints)."""
        ...


def task_class(config: ml_collections.ConfigDict) -> type:
    """The class named by ``config.task`` ("package.module.ClassName")."""
    path = config.get("task", "")
    module_name, _, class_name = path.rpartition(".")
    if not module_name:
        raise ValueError(f"config.task must be an import path like 'cast_jax.tasks.vla.VLATask', got {path!r}")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise ValueError(f"config.task={path!r}: cannot import module {module_name!r} ({e})") from e
    if not hasattr(module, class_name):
        raise ValueError(f"config.task={path!r}: module {module_name!r} has no {class_name!r}")
    return getattr(module, class_name)


def build_task(config: ml_collections.ConfigDict, metadata: dict[str, Any] | None = None) -> Task:
    """Instantiates the run's task; `metadata` is what a checkpoint stored (None for a fresh run)."""
    return task_class(config)(config, metadata)
