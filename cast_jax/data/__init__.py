"""RLDS datasets and the tf.data input pipeline (stage order: cast_jax.data.pipeline).

Modules: schema (the CAST branch layout and its writer), spacing (waypoint spacing table), rlds (open and
standardize), trajectory (targets, masks, windows), statistics, frames (decode/augment), mixture,
batches (the model-ready batch), pipeline (DataPipeline), subtasks (per-step subtask/move labels of
Bridge-layout episodes), testing (tagged synthetic data).

Names are imported lazily, so that writing episodes (schema) does not pull in TensorFlow.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DataPipeline": "pipeline",
    "DataSource": "config",
    "FrameConfig": "config",
    "Normalization": "config",
    "PipelineConfig": "config",
    "TrajectoryConfig": "config",
    "PromptEncoder": "batches",
    "TokenizerSpec": "batches",
    "make_model_inputs": "batches",
    "ActionStatistics": "statistics",
    "Standardizer": "rlds",
    "Branch": "schema",
    "Episode": "schema",
    "atomic_episode": "schema",
    "counterfactual_episode": "schema",
    "manipulation_counterfactual": "schema",
    "hindsight_episode": "schema",
    "write_episodes": "schema",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
