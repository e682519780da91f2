import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.atomic_commands import AtomicCommand
from cast_jax.sim.grounding import chunk_bearing
from cast_jax.sim.labeler import OracleLabeler, bearing_chunk, command_toward, primitive_chunk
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


def test_hindsight_names_a_corridor_and_rows_as_people_do():
    from cast_jax.sim.layouts import generate_world

    office = generate_world("office", 0)
    corridor = office.structure(office.role("corridor_left"))
    guide = np.array(corridor.guide)
    entry = guide[0] - 1.5 * (guide[-1] - guide[0]) / np.linalg.norm(guide[-1] - guide[0])
    positions = np.linspace(entry, guide[-1], 30)
    heading = np.arctan2(*(guide[-1] - guide[0])[::-1])
    labels = labeler_for(office, positions, np.full(30, heading)).hindsight(0, 29)
    assert any(label.startswith("move along the corridor on the ") for label in labels), labels
    kitchen = generate_world("kitchen", 0)
    rows = np.array(kitchen.structure(kitchen.role("chair_rows")).guide)
    labels = labeler_for(kitchen, np.linspace(rows[0], rows[-1], 20), np.zeros(20)).hindsight(0, 19)
    assert "move between the rows of chairs" in labels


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
    assert {AtomicCommand.TURN_LEFT, AtomicCommand.TURN_RIGHT} <= set(commands)
    assert AtomicCommand.STOP not in commands  # nothing ahead to stop at: open space is no place to stand
    # Facing the east wall 0.5 m away, going forward would collide.
    positions, yaws = np.full((12, 2), [8.5, 0.0]), np.zeros(12)
    wall = labeler_for(room, positions, yaws)
    assert wall.executed_command(0) == AtomicCommand.STOP
    assert AtomicCommand.GO_FORWARD not in [c.command for c in wall.counterfactuals(0)]


def test_a_stop_is_offered_in_front_of_an_object(room):
    near = labeler_for(room, *straight((3.6, 0.0), (4.5, 0.0), n=6))  # driving at the bin, 1.4 m ahead
    assert near.executed_command(0) == AtomicCommand.GO_FORWARD
    phrases = {c.command: c.instruction for c in near.counterfactuals(0)}
    assert phrases[AtomicCommand.STOP] == "stop in front of the garbage bin"


def test_counterfactual_grounding(room):
    """Task-level instructions, as a person would give them: the object on a command's side is its goal, the
    object ahead is passed on the side a veer goes, and only where nothing fits is the command named."""
    lab = labeler_for(room, np.full((12, 2), [2.0, 0.0]), np.zeros(12))  # bin 3 m ahead, chair ahead-left
    phrases = {c.command: c.instruction for c in lab.counterfactuals(0)}
    assert phrases == {
        AtomicCommand.GO_FORWARD: "move to the garbage bin",
        AtomicCommand.TURN_LEFT: "move to the chair",
        AtomicCommand.ADJUST_LEFT: "move to the left of the garbage bin",
        AtomicCommand.ADJUST_RIGHT: "move to the right of the garbage bin",
        AtomicCommand.TURN_RIGHT: "turn right",
    }


def test_counterfactuals_follow_a_structure_beside_the_robot(room):
    """A wall is named with its side, and also without where no other structure shares its name; the wording
    varies over decision points (frames), so both phrasings reach the training data."""
    def phrases(lab, command):
        return {next(c.instruction for c in lab.counterfactuals(f) if c.command == command) for f in (0, 1)}

    both = {"move along the white wall on the right", "move along the white wall"}
    beside = labeler_for(room, np.full((12, 2), [1.0, -2.0]), np.zeros(12))  # the wall's guide 0.3 m right
    assert phrases(beside, AtomicCommand.GO_FORWARD) == both
    off = labeler_for(room, np.full((12, 2), [1.0, -1.2]), np.zeros(12))  # 1.1 m off it: veer toward it
    assert phrases(off, AtomicCommand.ADJUST_RIGHT) == both
    assert phrases(off, AtomicCommand.GO_FORWARD) == {"go straight ahead"}
    across = labeler_for(room, np.full((12, 2), [1.0, -2.0]), np.full(12, np.pi / 2))  # facing away from it
    assert "wall" not in " ".join(c.instruction for c in across.counterfactuals(0))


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


@settings(max_examples=60, deadline=None)
@given(st.floats(-1.2, 1.2))
def test_bearing_chunk_ends_on_the_line_of_sight(bearing: float):
    chunk = bearing_chunk(bearing)
    quarter = primitive_chunk(AtomicCommand.TURN_LEFT)
    if abs(bearing) <= np.pi / 4:  # within a quarter turn: the chord of an arc turning by 2b points at b
        np.testing.assert_allclose(chunk_bearing(chunk), bearing, atol=0.02)
    else:  # beyond it: TURN_LEFT's motion (or its mirror)
        np.testing.assert_allclose(chunk, quarter * [1.0, np.sign(bearing)], atol=1e-12)
    assert np.allclose(bearing_chunk(-bearing), chunk * [1.0, -1.0])  # mirror-symmetric
    np.testing.assert_allclose(bearing_chunk(0.0), primitive_chunk(AtomicCommand.GO_FORWARD), atol=1e-12)


def test_bearing_chunks_tell_apart_what_commands_lump_together():
    bearings = np.linspace(0.13, 0.34, 5)  # all ADJUST_LEFT
    assert {command_toward(b) for b in bearings} == {AtomicCommand.ADJUST_LEFT}
    ends = np.array([chunk_bearing(bearing_chunk(b)) for b in bearings])
    assert np.all(np.diff(ends) > 0.03)
