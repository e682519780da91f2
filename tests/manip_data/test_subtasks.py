"""Importing Embodied-Chain-of-Thought-layout subtask labels onto Bridge-layout episodes, and its errors."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from cast_jax.data import testing
from cast_jax.data.config import DataSource
from cast_jax.data.subtasks import SubtaskLabelError, labeled_episodes
from cast_jax.tabletop.dataset import episode_seed
from cast_jax.tabletop.demos import scripted_demo

EPISODE = "tabletop/train/00001"


def source(tabletop_data, split: str = "train") -> DataSource:
    return DataSource(name="tabletop", data_dir=str(tabletop_data / "tfds"), split=split, standardize="bridge")


def labels_of(tabletop_data) -> dict:
    return json.loads((tabletop_data / "embodied_features.json").read_text())


def write_labels(tmp_path, labels: dict) -> str:
    path = tmp_path / "labels.json"
    path.write_text(json.dumps(labels))
    return str(path)


def test_every_step_gets_its_subtask_and_move(tabletop_data):
    episodes = labeled_episodes(source(tabletop_data), str(tabletop_data / "embodied_features.json"))
    episodes = sorted(episodes, key=lambda e: e.episode_id)  # records are in TFDS's (hashed) order
    assert [e.file_path for e in episodes] == [f"tabletop/train/{i:05d}" for i in range(3)]
    for index, episode in enumerate(episodes):
        demo = scripted_demo(episode_seed(3, "train", index), image_size=32)
        assert episode.episode_id == index and episode.instruction == demo.instruction
        assert episode.subtasks == tuple(demo.subtasks) and episode.moves == tuple(demo.moves)
        np.testing.assert_array_equal(episode.actions, demo.actions)
        assert len(episode) == len(demo) and all(image[:2] == b"\xff\xd8" for image in episode.images)  # JPEG
    (val,) = labeled_episodes(source(tabletop_data, "val"), str(tabletop_data / "embodied_features.json"))
    assert val.episode_id == 3  # ids run on across splits, and the labels follow them


def _drop_episode(labels: dict) -> None:
    del labels[EPISODE]


def _drop_step(labels: dict) -> None:
    reasoning = labels[EPISODE]["1"]["reasoning"]
    n = len(reasoning)
    reasoning[str(n)] = reasoning.pop("4")  # as many steps, but step 4 is not labeled


def _extra_step(labels: dict) -> None:
    reasoning = labels[EPISODE]["1"]["reasoning"]
    reasoning[str(len(reasoning))] = reasoning["0"]


def _no_move(labels: dict) -> None:
    del labels[EPISODE]["1"]["reasoning"]["2"]["move"]


@pytest.mark.parametrize("corrupt, message", [
    (_drop_episode, r"episode 'tabletop/train/00001' \(episode_id 1\): no entry in the subtask file"),
    (_drop_step, r"episode 'tabletop/train/00001' \(episode_id 1\), step 4: no labels"),
    (_extra_step, r"episode 'tabletop/train/00001' \(episode_id 1\), step \d+: \d+ labeled steps for the episode's "
                  r"\d+ steps"),
    (_no_move, r"episode 'tabletop/train/00001' \(episode_id 1\), step 2: no 'move' label"),
])
def test_labels_that_do_not_fit_name_the_episode_and_step(tabletop_data, tmp_path, corrupt, message):
    labels = copy.deepcopy(labels_of(tabletop_data))
    corrupt(labels)
    with pytest.raises(SubtaskLabelError, match=message):
        list(labeled_episodes(source(tabletop_data), write_labels(tmp_path, labels)))


def test_a_truncated_label_file_names_the_first_unlabeled_step(tabletop_data, tmp_path):
    labels = copy.deepcopy(labels_of(tabletop_data))
    reasoning = labels[EPISODE]["1"]["reasoning"]
    n = len(reasoning)
    del reasoning[str(n - 1)], reasoning[str(n - 2)]
    with pytest.raises(SubtaskLabelError, match=rf"\(episode_id 1\), step {n - 2}: {n - 2} labeled steps for the "
                                                rf"episode's {n} steps"):
        list(labeled_episodes(source(tabletop_data), write_labels(tmp_path, labels)))


def test_actions_that_are_not_7_d_name_the_episode(tmp_path):
    episode = testing.bridge_episode(0, np.zeros((4, 7), np.float32), "pick up the block")
    for step in episode["steps"]:
        step["action"] = step["action"][:6]
    data_dir = tmp_path / "rlds"
    testing.write_bridge_dataset(data_dir, [episode], action_dim=6)
    labels = {"raw/traj0": {"0": {"reasoning": {str(t): {"subtask": "pick", "move": "stop"} for t in range(4)}}}}
    src = DataSource(name="bridge_dataset", data_dir=str(data_dir), standardize="bridge")
    with pytest.raises(SubtaskLabelError, match=r"episode 'raw/traj0' \(episode_id 0\), step 0: actions of shape "
                                                r"\(6,\), expected \(7,\)"):
        list(labeled_episodes(src, write_labels(tmp_path, labels)))
