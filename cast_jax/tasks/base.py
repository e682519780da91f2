"""The contract between the generic trainer (cast_jax/train/) and a model family (VLA, atomic policy).

The trainer owns the mesh, shardings, optimizer, checkpoints, metrics and the loop; a task owns its model,
its data and its loss. Everything the trainer calls inside `jit` is a pure function of arrays.

Batches are dicts of numpy arrays with a leading (per-host) batch axis; the trainer assembles the global
batch across hosts and shards it over the mesh's ("data", "fsdp") axes.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Protocol

import jax

Params = Any
Batch = dict[str, Any]
Metrics = dict[str, jax.Array]


class DataStream(Protocol):
    """A resumable, per-host stream of batches."""

    def __iter__(self) -> Iterator[Batch]: ...

    def get_state(self) -> dict[str, Any]:
        """JSON-serializable position in the stream (saved with every checkpoint)."""
        ...

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from a position returned by `get_state` (called before iterating)."""
        ...


class Task(Protocol):
    """A trainable model family, built from the run's ml_collections config."""

    def train_stream(self, process_index: int, process_count: int) -> DataStream:
        """This host's share of the training data: batches of config.batch_size // process_count examples."""
        ...

    def eval_stream(self, process_index: int, process_count: int) -> DataStream | None:
        """This host's share of the held-out split, or None when there is none."""
        ...

    def init_params(self, rng: jax.Array) -> Params:
        """Fresh (or pretrained, from config.init_from) parameters; jittable under `jax.eval_shape`."""
        ...

    def loss(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, Metrics]:
        """Training-mode scalar loss and scalar metrics (means over the batch). Pure and jittable."""
        ...

    def evaluate(self, params: Params, batch: Batch, rng: jax.Array) -> Metrics:
        """Inference-mode scalar metrics on a held-out batch (e.g. sampled-action error). Pure and jittable."""
        ...

    def metadata(self) -> dict[str, Any]:
        """JSON-serializable facts a checkpoint needs to be used later (dataset statistics, tokenizer and
        action-bin specs, model config); stored next to every checkpoint."""
        ...
