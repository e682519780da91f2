"""Trained policies, below the tasks that train them: ``policy = cast_jax.policies.load(workdir)``.

`load` reads the run's checkpoint metadata (model config, tokenizer spec, action normalization; see the
policies' `from_metadata`), restores only the inference parameters (cast_jax/policies/checkpoint.py) and
builds the policy the run's metadata names. Preprocessing is the training preprocessing.

    policy = cast_jax.policies.load("runs/nav")          # a VLAPolicy: act(image, instruction) -> [H, D]
    atomic = cast_jax.policies.load("runs/atomic")       # an AtomicPolicy: sample(images, commands, seed)
    hier = cast_jax.policies.HierarchicalPolicy.load("runs/atomic")  # pi_a + planning, a benchmark policy
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
from etils import epath

from cast_jax.policies.atomic import AtomicPolicy, chunk_to_poses
from cast_jax.policies.checkpoint import RunCheckpoint, RunNotFoundError, open_run
from cast_jax.policies.hierarchical import CommandOracle, HierarchicalPolicy
from cast_jax.policies.vla import VLAPolicy


class Policy(Protocol):
    """A trained model wrapped for acting."""

    def act(self, image: np.ndarray, instruction: str) -> np.ndarray:
        """image uint8 [H, W, 3] (or the context frames [C, H, W, 3]), instruction -> the un-normalized
        action chunk [horizon, action_dim]."""
        ...


# What a run's metadata "policy" entry names (written by the task that trained it).
POLICY_CLASSES: dict[str, Any] = {"vla": VLAPolicy, "atomic": AtomicPolicy}


def load(workdir: str | epath.PathLike, step: int | None = None, **kwargs) -> VLAPolicy | AtomicPolicy:
    """The policy of checkpoint `step` (default: the latest) of the run in `workdir`; kwargs go to its
    constructor (e.g. `dataset=` for a VLA, `method=` for the atomic policy)."""
    run = open_run(workdir, step)
    kind = run.metadata.get("policy")
    if kind not in POLICY_CLASSES:
        raise RunNotFoundError(f"{workdir}: checkpoint {run.step} names no known policy ({kind!r}; expected one of "
                               f"{sorted(POLICY_CLASSES)})")
    cls = POLICY_CLASSES[kind]
    return cls.from_metadata(run.metadata, run.restore_params(cls.abstract_params(run.metadata)), **kwargs)


__all__ = ["AtomicPolicy", "CommandOracle", "HierarchicalPolicy", "Policy", "RunCheckpoint", "RunNotFoundError",
           "VLAPolicy", "chunk_to_poses", "load", "open_run"]
