import numpy as np
import pytest

from cast_jax.atomic_commands import AtomicCommand
from cast_jax.sim.labeler import OracleLabeler
from cast_jax.sim.scene import Scene, read_scene, sightings, world_from_dict, world_to_dict


def labeler_for(world, positions, yaws):
    poses = np.column_stack([positions, yaws])
    return OracleLabeler(Scene(world, tuple(sightings(world, p) for p in poses)), positions, yaws)


def straight(start, end, n=20):
    positions = np.linspace(start, end, n)
    heading = np.arctan2(end[1] - start[1], end[0] - start[0])
    return positions, np.full(n, heading)


def test_hindsight_names_the_reached_object(room):
    lab = labeler_for(room, *straight((0.0, 0.0), (4.3, 0.0)))
    labels = lab.hindsight(0, 19)
    assert "move to the garbage bin" in labels
    assert not any("chair" in label and label.startswith("move to") for label in labels)


def test_hindsight_along_wall_and_past(room):
    lab = labeler_for(room, *straight((0.0, -2.3), (7.0, -2.3), 36))
    labels = lab.hindsight(0, 35)
    assert "move along the white wall on the right" in labels
    lab = labeler_for(room, *straight((0.0, 1.0), (8.0, 1.0), 40))
    assert "move past the chair on the left" in lab.hindsight(0, 39)
    assert "move past the garbage bin on the right" in lab.hindsight(0, 39)


def test_hindsight_turn(room):
    t = np.linspace(0, np.pi / 2, 20)
    positions = np.column_stack([2.0 * np.sin(t), 2.0 - 2.0 * np.cos(t)])
    assert "turn left" in labeler_for(room, positions, t).hindsight(0, 19)


def test_counterfactuals_exclude_executed_and_are_feasible(room):
    lab = labeler_for(room, *straight((0.0, 0.0), (4.0, 0.0)))
    assert lab.executed_command(0) == AtomicCommand.GO_FORWARD
    cfs = lab.counterfactuals(0)
    commands = [c.command for c in cfs]
    assert AtomicCommand.GO_FORWARD not in commands and len(set(commands)) == len(commands)
    assert {AtomicCommand.TURN_LEFT, AtomicCommand.TURN_RIGHT, AtomicCommand.STOP} <= set(commands)
    # Facing the east wall 0.5 m away, going forward would collide.
    positions, yaws = np.full((12, 2), [8.5, 0.0]), np.zeros(12)
    wall = labeler_for(room, positions, yaws)
    assert wall.executed_command(0) == AtomicCommand.STOP
    assert AtomicCommand.GO_FORWARD not in [c.command for c in wall.counterfactuals(0)]


def test_counterfactual_grounding(room):
    lab = labeler_for(room, np.full((12, 2), [2.0, 0.0]), np.zeros(12))  # bin 3 m ahead, stopped
    phrases = {c.command: c.instruction for c in lab.counterfactuals(0)}
    assert phrases[AtomicCommand.GO_FORWARD] == "go forward toward the garbage bin"


def test_labeler_on_generated_data(dataset):
    for d in dataset:
        lab = OracleLabeler.from_dir(d)
        n = len(lab.yaws)
        assert all(isinstance(s, str) and s for s in lab.hindsight(0, n - 1))
        for frame in range(0, n, 4):
            for cf in lab.counterfactuals(frame):
                assert cf.command != lab.executed_command(frame)


def test_scene_round_trip_and_errors(room, tmp_path):
    assert world_from_dict(world_to_dict(room)) == room
    (tmp_path / "x.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="not a"):
        read_scene(tmp_path / "x.json")
    with pytest.raises(ValueError, match="disagree"):
        OracleLabeler(Scene(room, ()), np.zeros((3, 2)), np.zeros(3))
    lab = labeler_for(room, *straight((0.0, 0.0), (1.0, 0.0), 5))
    with pytest.raises(ValueError, match="start < end"):
        lab.hindsight(3, 2)
