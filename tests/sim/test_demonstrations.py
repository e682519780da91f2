"""cast_jax.sim.demonstrations: the planner's successful rollouts of the benchmark's tasks, in worlds apart from the
benchmark's, written as hindsight episodes whose frames are what the robot saw at its poses; the command line
writes a dataset and its instruction corpus, and refuses bad arguments before writing anything."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from cast_jax.data import schema
from cast_jax.sim import demonstrations
from cast_jax.sim.detectors import Rollout
from cast_jax.sim.evaluation import start_poses
from cast_jax.sim.render import Renderer
from cast_jax.sim.tasks import TASKS, build_task_in_world, task_seed


@pytest.mark.parametrize("name", ["office/left_of_pillar", "kitchen/couch", "park/hedge"])
def test_each_episode_is_a_successful_planner_rollout_from_a_benchmark_start(name: str):
    episodes = demonstrations.task_episodes(name, index=0, seed=0, image_size=32, starts=2)
    assert 1 <= len(episodes) <= 2
    task = build_task_in_world(name, demonstrations.world_seed(0, 0, name))
    starts = start_poses(task, 2, 0)
    renderer = Renderer(task.world, 32)
    for episode in episodes:
        assert episode.branch == schema.Branch.HINDSIGHT and episode.instructions == (task.instruction,)
        assert episode.observed.all() and len(episode.images) > 8
        assert any(np.allclose(episode.positions[0], s[:2]) and np.isclose(episode.yaws[0], s[2]) for s in starts)
        assert task.rule.check(task.world, Rollout(episode.positions))  # what the benchmark counts as success
        steps = np.linalg.norm(np.diff(episode.positions, axis=0), axis=1)
        assert steps.max() < 0.3  # 4 Hz poses of one continuous drive (at most 1 m/s)
        for i in (0, len(episode.images) // 2):  # each frame shows the pose it is stored with
            pose = np.array([*episode.positions[i], episode.yaws[i]])
            decoded = np.asarray(Image.open(io.BytesIO(episode.images[i])), np.int16)
            assert np.abs(decoded - renderer.render(pose)).mean() < 6  # JPEG's loss only


def test_the_worlds_are_not_the_benchmarks():
    for name in TASKS:
        seeds = {demonstrations.world_seed(0, i, name) for i in range(20)}
        assert len(seeds) == 20
        assert not seeds & {task_seed(s, name) for s in range(20)}


def test_the_command_line_writes_a_dataset_and_its_instructions(tmp_path, capsys):
    import tensorflow_datasets as tfds

    out = tmp_path / "demos"
    counts = demonstrations.main([f"--out={out}", "--worlds=3", "--image_size=16", "--tasks=office/chair,park"])
    assert counts["train"] > 0 and counts["val"] > 0  # fewer than 10 worlds: the last one is validation
    builder = tfds.builder_from_directory(str(out / "tfds" / demonstrations.DATASET / "1.0.0"))
    assert {s: builder.info.splits[s].num_examples for s in ("train", "val")} == counts
    corpus = (out / demonstrations.CORPUS).read_text().splitlines()
    assert "move to the person" in corpus and any(line.startswith("move to the ") and "chair" in line
                                                  for line in corpus)
    assert f"{demonstrations.DATASET}:" in capsys.readouterr().out


def test_bad_arguments_and_a_used_folder_are_refused_before_writing(tmp_path):
    with pytest.raises(demonstrations.DemonstrationsError, match="worlds must be >= 2, got 1; image_size"):
        demonstrations.write(tmp_path / "a", worlds=1, image_size=4)
    with pytest.raises(demonstrations.DemonstrationsError, match="unknown task 'office/sofa'"):
        demonstrations.write(tmp_path / "a", worlds=2, tasks=["office/sofa"])
    assert not (tmp_path / "a").exists()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="--out="):
        demonstrations.write(tmp_path / "b", worlds=2, image_size=16, tasks=["office/chair"])
    assert (tmp_path / "b" / "keep.txt").read_text() == "mine"
