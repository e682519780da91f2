"""Fixtures for the data tests: tiny GNM folders, their RLDS build, CAST-branch and Bridge datasets."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import tensorflow as tf
import tensorflow_datasets as tfds
from data_helpers import CF_BRANCH_FRAME, CF_START, GNM_LENGTHS, IMAGE, build_gnm, counterfactual_path

from cast_jax.data import schema, testing

tf.config.set_visible_devices([], "GPU")


@dataclasses.dataclass(frozen=True)
class GnmData:
    raw: Path
    data_dir: Path
    truth: dict[str, testing.GnmTrajectory]  # by episode id
    builder: tfds.core.DatasetBuilder


@pytest.fixture(scope="session")
def gnm_data(tmp_path_factory) -> GnmData:
    root = tmp_path_factory.mktemp("gnm")
    truth = testing.write_gnm_folders(root / "raw", GNM_LENGTHS, image_size=IMAGE, step=0.2, seed=1)
    builder = build_gnm(root / "raw", root / "rlds", val_fraction=0.3, split_seed=0)
    return GnmData(root / "raw", root / "rlds", {t.episode_id: t for t in truth}, builder)


@dataclasses.dataclass(frozen=True)
class BranchData:
    data_dir: Path
    sources: dict[str, schema.Episode]
    counterfactuals: list[schema.Episode]
    atomics: list[schema.Episode]


@pytest.fixture(scope="session")
def branch_data(tmp_path_factory) -> BranchData:
    """One dataset, three branches: 6 hindsight episodes, 2 counterfactuals each of 3 of them, atomics."""
    root = tmp_path_factory.mktemp("branches")
    sources = {}
    for k in range(6):
        ep = testing.tagged_episode("sim_office", f"ep{k}", k, 15 + k, seed=k,
                                    instructions=[f"go to the door {k}", "", f"follow the wall {k}"])
        sources[ep.episode_id] = ep
    cfs, atomics = [], []
    for k in range(3):
        src = sources[f"ep{k}"]
        for j, (turn, command) in enumerate([(0.3, "turn left"), (-0.3, "turn right")]):
            cfs.append(schema.counterfactual_episode(
                src, start=CF_START, branch_frame=CF_BRANCH_FRAME,
                counterfactual_positions=counterfactual_path(src, CF_BRANCH_FRAME, 8, turn),
                instruction=f"take the {command.split()[1]} exit {k}", atomic_command=command, counterfactual_index=j,
            ))
        atomics.append(schema.atomic_episode(src, start=3, end=12, command="go forward"))
    schema.write_episodes(root, "cast_sim", {"train": [*sources.values(), *cfs, *atomics]})
    return BranchData(root, sources, cfs, atomics)


