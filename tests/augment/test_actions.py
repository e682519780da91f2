"""Stage 6's action sources: the privileged planner ablation (canonical motions, collision-checked against the
scene) end to end, and the config checks that choose between it and the atomic policy."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cast_jax import cli
from cast_jax.atomic_commands import ATOMIC_COMMANDS, AtomicCommand
from cast_jax.augment import actions
from cast_jax.augment.__main__ import main
from cast_jax.augment.decompose import chunk_band
from cast_jax.augment.ingest import discover, read
from cast_jax.errors import ConfigError
from cast_jax.sim.constants import ACTION_HORIZON, ROBOT_RADIUS
from cast_jax.sim.labeler import primitive_chunk, primitive_path
from cast_jax.sim.scene import read_scene
from tests.augment.conftest import rows


@pytest.mark.parametrize("command", list(AtomicCommand))
def test_every_canonical_motion_lies_in_its_commands_band(command: AtomicCommand) -> None:
    chunk = primitive_chunk(command)
    assert chunk.shape == (ACTION_HORIZON, 2)
    assert int(chunk_band(chunk, xp=np)) == ATOMIC_COMMANDS.index(command.value)


def _first_trajectory(src: Path):
    traj_id, path = discover(src)[0]
    return read(traj_id, path)


def test_the_planner_draws_the_canonical_motion_where_it_is_free(src: Path) -> None:
    traj = _first_trajectory(src)
    world = read_scene(traj.path / "scene.json").world
    planner = actions.PlannerActions()
    free = 0
    for frame in range(0, len(traj), 3):
        pose = np.array([*traj.positions[frame], traj.yaws[frame]])
        for command in AtomicCommand:
            chunk = planner(traj, frame, command.value, seed=0)
            if world.clearance(primitive_path(pose, command, traj.spacing)).min() < ROBOT_RADIUS:
                assert chunk is None
            else:
                np.testing.assert_array_equal(chunk, primitive_chunk(command))
                free += 1
    assert free > 0


def test_the_planner_refuses_a_motion_into_a_wall(src: Path) -> None:
    traj = _first_trajectory(src)
    world = read_scene(traj.path / "scene.json").world
    wall = world.walls[0]
    a, b = np.array(wall.start), np.array(wall.end)
    normal = np.array([a[1] - b[1], b[0] - a[0]]) / np.linalg.norm(b - a)
    mid = (a + b) / 2
    if np.linalg.norm(mid + normal - world.start[:2]) > np.linalg.norm(mid - normal - world.start[:2]):
        normal = -normal  # point into the room
    facing = mid + (ROBOT_RADIUS + 0.15) * normal  # 15 cm from the wall, looking at it
    positions, yaws = traj.positions.copy(), traj.yaws.copy()
    positions[0], yaws[0] = facing, np.arctan2(-normal[1], -normal[0])
    at_wall = type(traj)(traj.id, traj.path, traj.dataset, traj.spacing, positions, yaws, traj.frames)
    planner = actions.PlannerActions()
    assert planner(at_wall, 0, "go forward", seed=0) is None
    np.testing.assert_array_equal(planner(at_wall, 0, "stop", seed=0), primitive_chunk(AtomicCommand.STOP))


def test_the_planner_needs_the_synthetic_worlds_scene(src: Path, tmp_path: Path) -> None:
    traj = _first_trajectory(src)
    copy = tmp_path / "traj"
    copy.mkdir()
    planner = actions.PlannerActions()
    bare = type(traj)(traj.id, copy, traj.dataset, traj.spacing, traj.positions, traj.yaws, traj.frames)
    with pytest.raises(actions.MissingSceneError, match=rf"{copy / 'scene.json'}.*counterfactual_actions=planner"):
        planner(bare, 0, "go forward", seed=0)


def test_the_config_names_its_action_source() -> None:
    from configs import augment

    c = augment.get_config("tiny")
    assert c.counterfactual_actions == "atomic_policy"
    with pytest.raises(ConfigError, match=r"--config.atomic_policy is required"):
        actions.check(c)
    c.counterfactual_actions = "world"
    with pytest.raises(ConfigError, match=r"--config.counterfactual_actions='world': expected atomic_policy or "
                                          r"planner"):
        actions.check(c)
    c.counterfactual_actions = "planner"
    actions.check(c)  # no atomic policy needed
    assert isinstance(actions.make_source(c), actions.PlannerActions)


@pytest.mark.slow
def test_augmentation_with_planner_actions_end_to_end(src: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    argv = ["--config=augment:tiny", f"--config.src={src}", f"--config.out={out}", "--config.vlm.backend=oracle",
            "--config.counterfactual_actions=planner"]
    assert cli.run(main, argv) == 0
    report = json.loads((out / "report.json").read_text())["stages"]["actions"]
    assert report["in"] > 0 and report["kept"] + sum(report["rejected"].values()) == report["in"]
    assert report["rejected"]["outside_band"] == 0  # canonical motions always lie in their band
    # The exact oracle proposes only collision-free commands, so the planner keeps every one of them.
    assert report["kept"] == report["in"]
    for row in rows(out, "actions").values():
        traj = read(row["trajectory"], src / row["trajectory"])
        pose = np.array([*traj.positions[row["frame"]], traj.yaws[row["frame"]]])
        expected = primitive_path(pose, AtomicCommand(row["command"]), traj.spacing)
        np.testing.assert_allclose(np.array(row["poses"])[1:, :2], expected, atol=1e-9)
