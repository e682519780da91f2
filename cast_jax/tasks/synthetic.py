"""A generated, in-memory stream of VLA batches: the trainer's test bench, independent of any dataset.

Each example pairs an image (a bright square at a random place on a dark background) with one of a few
instructions; the target chunk is the instruction's base trajectory bent towards the square's horizontal
offset, so a model must read both the instruction and the image to fit it. Global batch `i` is a pure
function of (seed, i) and host `p` of `P` takes its rows [p * B / P, (p + 1) * B / P): the stream is
exactly resumable (its state is the batch index) and the global batch does not depend on the number of
hosts, so single- and multi-process runs can be compared step for step.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import jax
import numpy as np

from cast_jax.data.batches import PromptEncoder, TokenizerSpec, VLABatch, make_model_inputs
from cast_jax.data.normalization import ActionNormalization

INSTRUCTIONS: tuple[str, ...] = (
    "go forward",
    "turn left",
    "turn right",
    "stop",
    "adjust left",
    "adjust right",
)
DATASETS: tuple[str, ...] = ("synthetic_a", "synthetic_b")
NUM_BRANCHES = 3
METRES_PER_UNIT = 1.0


def base_chunk(instruction_index: int, horizon: int) -> np.ndarray:
    """[H, 2] normalized per-step deltas (dx forward, dy left) of an instruction, in [-0.9, 0.9]."""
    t = np.arange(1, horizon + 1) / horizon
    curvature = {0: 0.0, 1: 0.8, 2: -0.8, 3: 0.0, 4: 0.3, 5: -0.3}[instruction_index % 6]
    speed = 0.0 if instruction_index % 6 == 3 else 0.7
    return np.stack([speed * np.cos(curvature * t * np.pi / 2), speed * np.sin(curvature * t * np.pi / 2)], -1)


class SyntheticVLAStream:
    """Endless VLABatches in the model-ready layout of cast_jax/data (see `make_batch`)."""

    def __init__(self, tokenizer: TokenizerSpec, *, batch_size: int, image_size: int, seed: int,
                 process_index: int = 0, process_count: int = 1, instructions: Sequence[str] = INSTRUCTIONS):
        """`batch_size` is the global batch; this host yields batch_size // process_count rows of it."""
        if tokenizer.action.action_dim != 2:
            raise ValueError(f"the synthetic stream makes (dx, dy) actions, not {tokenizer.action.action_dim}-d ones")
        self.encoder = PromptEncoder(tokenizer)
        self.batch_size = batch_size
        self.image_size = image_size
        self.seed = seed
        if batch_size % process_count:
            raise ValueError(f"batch size {batch_size} does not divide over {process_count} hosts")
        local = batch_size // process_count
        self.rows = slice(process_index * local, (process_index + 1) * local)
        self.instructions = tuple(instructions)
        self._index = 0

    def get_state(self) -> dict[str, Any]:
        return {"index": self._index}

    def set_state(self, state: dict[str, Any]) -> None:
        self._index = int(state["index"])

    def __iter__(self) -> Iterator[VLABatch]:
        while True:
            batch = jax.tree.map(lambda v: v[self.rows], self.make_batch(self._index))
            self._index += 1
            yield batch

    def make_batch(self, index: int) -> VLABatch:
        """Global batch number `index` (image uint8 [B, S, S, 3], actions float32 [B, H, 2], every step real,
        random dataset_id and branch_id), laid out by `make_model_inputs` as the input pipeline's are."""
        rng = np.random.default_rng([self.seed, index])
        b, s, h = self.batch_size, self.image_size, self.encoder.spec.action.horizon
        which = rng.integers(0, len(self.instructions), b)
        offset = rng.uniform(-1.0, 1.0, b)
        image = np.full((b, s, s, 3), 20, np.uint8)
        side = max(2, s // 4)
        cols = ((offset + 1) / 2 * (s - side)).astype(int)
        rows = rng.integers(0, s - side + 1, b)
        for i in range(b):
            image[i, rows[i]:rows[i] + side, cols[i]:cols[i] + side] = (230, 200, 60)
        actions = np.stack([base_chunk(w, h) for w in which]).astype(np.float32)
        actions[..., 1] += 0.2 * offset[:, None] * (actions[..., 0] != 0)  # steer towards the square
        return make_model_inputs(image, [self.instructions[w] for w in which], actions, encoder=self.encoder,
                                 dataset_id=rng.integers(0, len(DATASETS), b),
                                 branch_id=rng.integers(0, NUM_BRANCHES, b))


def normalizations() -> dict[str, ActionNormalization]:
    """Per-dataset normalization of the synthetic stream: identity maps (its actions are already in [-1, 1])."""
    return {name: ActionNormalization.identity(2) for name in DATASETS}
