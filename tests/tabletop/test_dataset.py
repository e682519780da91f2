"""The demonstrations written as a Bridge-layout RLDS dataset, read back with tfds and the Bridge reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tensorflow_datasets as tfds

from cast_jax.data import rlds
from cast_jax.data.config import DataSource
from cast_jax.tabletop.dataset import episode_seed, write_dataset
from cast_jax.tabletop.demos import scripted_demo
from cast_jax.tabletop.goals import Goal
from cast_jax.tabletop.scene import scene_from_dict


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("tabletop") / "data", 3, val_episodes=1, seed=5, image_size=32)


def test_bridge_layout_reads_back(written):
    builder = tfds.builder_from_directory(str(written / "tfds" / "tabletop" / "1.0.0"))
    assert set(builder.info.splits) == {"train", "val"}
    steps = builder.info.features["steps"]
    assert set(steps.keys()) == {"observation", "action", "language_instruction", "reward", "discount",
                                 "is_first", "is_last", "is_terminal"}
    assert set(steps["observation"].keys()) == {"image_0", "state"}
    episodes = {ep["episode_metadata"]["file_path"].decode(): ep
                for ep in tfds.as_numpy(builder.as_dataset(split="train"))}
    assert sorted(episodes) == [f"tabletop/train/{i:05d}" for i in range(3)]
    path = "tabletop/train/00001"
    demo = scripted_demo(episode_seed(5, "train", 1), image_size=32)
    ep = episodes[path]
    actions = np.stack([s["action"] for s in ep["steps"]])
    states = np.stack([s["observation"]["state"] for s in ep["steps"]])
    images = np.stack([s["observation"]["image_0"] for s in ep["steps"]])
    np.testing.assert_array_equal(actions, demo.actions)
    np.testing.assert_array_equal(states, demo.states)
    assert images.shape == (len(demo), 32, 32, 3)
    assert np.abs(images.astype(int) - demo.frames).mean() < 8  # JPEG
    flags = [(s["is_first"], s["is_last"], s["is_terminal"], s["reward"]) for s in ep["steps"]]
    assert flags[0][0] and flags[-1][1:] == (True, True, 1.0) and not any(f[1] for f in flags[:-1])
    assert {s["language_instruction"].decode() for s in ep["steps"]} == {demo.instruction}
    assert int(ep["episode_metadata"]["episode_id"]) == 1


def test_subtask_file_and_scenes(written):
    labels = json.loads((written / "embodied_features.json").read_text())
    scenes = json.loads((written / "scenes.json").read_text())
    assert sorted(labels) == sorted(scenes) == [*(f"tabletop/train/{i:05d}" for i in range(3)), "tabletop/val/00000"]
    demo = scripted_demo(episode_seed(5, "train", 2), image_size=32)
    entry = labels["tabletop/train/00002"]["2"]
    assert [entry["reasoning"][str(t)]["subtask"] for t in range(len(demo))] == list(demo.subtasks)
    assert entry["features"]["move_primitive"] == list(demo.moves)
    assert entry["reasoning"]["0"]["task"] == demo.instruction
    assert len(entry["features"]["gripper_position"]) == len(demo)
    assert list(labels["tabletop/val/00000"]) == ["3"]  # episode ids run on across splits
    truth = scenes["tabletop/train/00002"]
    assert scene_from_dict(truth["scene"]) == demo.scene
    assert Goal(**truth["goal"]) == demo.goal


def test_the_bridge_reader_standardizes_it(written):
    source = DataSource(name="tabletop", data_dir=str(written / "tfds"), standardize="bridge")
    builder = rlds.open_builder(source)
    episode = next(iter(rlds.read_episodes(builder, "val", shuffle=False, seed=0, num_threads=1)))
    trajectory = rlds.standardize_bridge(rlds.stack_steps(episode), source)
    assert trajectory["action"].shape[1] == 7 and trajectory["image"].dtype.name == "string"
    assert trajectory["instructions"].numpy()[0].decode().startswith(("pick up the", "put the"))


def test_same_seed_same_bytes_and_no_overwrite(written, tmp_path):
    again = write_dataset(tmp_path / "again", 3, val_episodes=1, seed=5, image_size=32)
    for name in ("tabletop-train.tfrecord-00000-of-00001", "tabletop-val.tfrecord-00000-of-00001"):
        a = (written / "tfds" / "tabletop" / "1.0.0" / name).read_bytes()
        assert a == (again / "tfds" / "tabletop" / "1.0.0" / name).read_bytes()
    assert (written / "embodied_features.json").read_bytes() == (again / "embodied_features.json").read_bytes()
    with pytest.raises(FileExistsError, match="not empty"):
        write_dataset(written, 1)
