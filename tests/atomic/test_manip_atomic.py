"""The manipulation atomic policy: its atomic-segment data, the command-following matrix, a tiny run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cast_jax.data.config import DataSource
from cast_jax.data.subtasks import atomic_episodes, labeled_episodes, segments, write_atomic_dataset
from cast_jax.tabletop import gripper, labels, planner
from cast_jax.tabletop.constants import MAX_TRANSLATION
from cast_jax.tabletop.dataset import write_dataset
from cast_jax.tabletop.demos import MAX_STEPS, demo_setup
from cast_jax.tasks.manip_atomic import CommandFollowing, command_following, held_out_seed, main, move_index

from .conftest import tiny_model_config

IMAGE = 32


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("tabletop"), 3, val_episodes=1, image_size=IMAGE)


def test_segments() -> None:
    assert segments([]) == []
    assert segments(["a", "a", "b", "a"]) == [(0, 1, "a"), (2, 2, "b"), (3, 3, "a")]


def test_atomic_episodes_cut_every_labeled_segment(demos: Path) -> None:
    source = DataSource(name="tabletop", data_dir=str(demos / "tfds"), split="train", standardize="bridge")
    (labeled, *_) = list(labeled_episodes(source, str(demos / "embodied_features.json")))
    episodes = atomic_episodes(labeled, "atomic")
    by_level = {level: [e for e in episodes if f"/{level}" in e.episode_id] for level in ("subtask", "move")}
    for level, cut in by_level.items():
        assert [e.instructions for e in cut] == [(label,) for _, _, label in segments(labeled.labels(level))]
        assert sum(len(e) for e in cut) == len(labeled)  # the segments tile the episode
        np.testing.assert_array_equal(np.concatenate([e.actions for e in cut]), labeled.actions)
        assert all(e.atomic_command == e.instructions[0] and e.branch.label == "atomic" for e in cut)
    np.testing.assert_allclose(episodes[0].positions[0], labeled.states[0, :2], atol=1e-6)
    data = write_atomic_dataset([source], str(demos / "embodied_features.json"), str(demos / "atomic"), "atomic")
    assert Path(data, "dataset_info.json").is_file()


def exact_sampler(images, masks, commands, seed):
    """The action that makes each move with the gripper open (so a motion made closed reads "open gripper")."""
    out = []
    for command in commands:
        action = np.array([0, 0, 0, 0, 0, 0, 1.0])
        if command == "close gripper":
            action[6] = 0.0
        for word, (axis, sign) in {"forward": (0, 1), "backward": (0, -1), "left": (1, 1), "right": (1, -1),
                                   "up": (2, 1), "down": (2, -1)}.items():
            if word in command.split():
                action[axis] = sign * 0.5 * MAX_TRANSLATION
        out.append(action)
    return np.stack(out)


def test_command_following_counts_the_moves_made() -> None:
    commands = ["move up", "move forward left", "close gripper", "open gripper"]
    result = command_following(exact_sampler, context=2, image_size=IMAGE, commands=commands, scenes=2, every=4)
    open_frames = closed_frames = 0
    for index in range(2):  # the same held-out demonstrations, replayed without frames
        scene, goal, start, config = demo_setup(held_out_seed(1, index))
        state, states = gripper.initial_state(scene, start), []
        for _ in range(MAX_STEPS):
            action, phase = planner.plan(scene, state, goal, config)
            states.append(state)
            if phase == "done":
                break
            state = gripper.step(scene, state, action)
        opened = [s.is_open for s in states[::4]]
        open_frames, closed_frames = open_frames + sum(opened), closed_frames + len(opened) - sum(opened)
    assert closed_frames > 0 and open_frames > 0
    for motion in ("move up", "move forward left"):
        assert result.counts[motion] == {motion: open_frames, "open gripper": closed_frames}
    assert result.counts["close gripper"] == {"close gripper": open_frames}  # asked only where it can happen
    assert result.counts["open gripper"] == {"open gripper": closed_frames}
    assert result.rate("close gripper") == 1.0 == result.rate("open gripper")
    assert result.rate("move up") == pytest.approx(open_frames / (open_frames + closed_frames))
    assert "| move up |" in result.table()


def test_command_following_defaults_to_the_demonstrations_moves_and_rejects_others() -> None:
    def still(images, masks, commands, seed):
        return np.tile([0, 0, 0, 0, 0, 0, 1.0], (len(commands), 1))

    result = command_following(still, context=1, image_size=IMAGE, scenes=1, every=50)
    assert {"move down", "move up", "close gripper"} <= set(result.commands) <= set(labels.MOVES)
    assert result.rate("move up") == 0.0 and set(result.counts["move up"]) <= {"stop", "open gripper"}
    with pytest.raises(ValueError, match="not moves"):
        command_following(still, context=1, image_size=IMAGE, commands=["pick up the red block"], scenes=1)


def test_move_index() -> None:
    assert move_index("close gripper") == 0 and move_index("pick up the red block") == -1
    assert len(set(labels.MOVES)) == len(labels.MOVES) == 31


def test_a_follow_matrix_round_trips_to_json() -> None:
    result = CommandFollowing(("move up",), {"move up": {"move up": 3, "stop": 1}})
    assert result.to_json()["rates"] == {"move up": 0.75} and result.mean_rate == 0.75


@pytest.mark.slow
def test_tiny_manip_run_trains_loads_and_is_measured(tmp_path: Path, capsys) -> None:
    from cast_jax.policies import AtomicPolicy
    from cast_jax.train.loop import train
    from configs.atomic import get_config

    config = get_config("manip_tiny")
    small = tiny_model_config(input_size=(IMAGE, IMAGE), image_size=(IMAGE, IMAGE), horizon=1, action_dim=7,
                              command_encoder="text", denoiser="mlp", max_command_bytes=48).to_dict()
    config.model.update({k: tuple(v) if isinstance(v, list) else v for k, v in small.items() if k in config.model})
    config.data.tabletop.episodes, config.data.tabletop.val_episodes, config.data.tabletop.image_size = 3, 1, IMAGE
    config.data.shuffle_buffer, config.data.num_threads = 200, 1
    config.workdir, config.cache_dir = str(tmp_path / "run"), str(tmp_path / "cache")
    config.batch_size, config.eval.batch_size, config.eval.num_batches = 8, 8, 1
    config.num_steps, config.save_interval, config.eval_interval, config.log_interval = 2, 2, 2, 1
    config.optimizer.warmup_steps = 0
    config.checkpoint.async_save = False
    train(config)
    metrics = [json.loads(line) for line in Path(config.workdir, "metrics.jsonl").read_text().splitlines()]
    assert any("val/follows_move" in m and "val/gripper_agreement" in m for m in metrics)

    policy = AtomicPolicy.load(config.workdir)
    action = policy.act(np.zeros((2, IMAGE, IMAGE, 3), np.uint8), "pick up the red block", seed=3)
    assert action.shape == (1, 7) and np.isfinite(action).all()
    assert main(["--workdir", config.workdir, "--scenes", "1", "--every", "40", "--commands", "move up,close gripper",
                 "--out", str(tmp_path / "following")]) == 0
    found = json.loads((tmp_path / "following" / "following.json").read_text())
    assert found["commands"] == ["move up", "close gripper"]
    assert sum(found["counts"]["move up"].values()) > 0 and "| move up |" in capsys.readouterr().out
