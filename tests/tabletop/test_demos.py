import numpy as np
import pytest

from cast_jax.tabletop import labels
from cast_jax.tabletop.demos import scripted_demo
from cast_jax.tabletop.goals import Goal
from cast_jax.tabletop.planner import PHASES


def test_demos_are_deterministic_bit_for_bit_and_succeed():
    a, b = scripted_demo(7, image_size=32), scripted_demo(7, image_size=32)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.subtasks == b.subtasks and a.moves == b.moves
    assert not np.array_equal(a.frames[0], scripted_demo(8, image_size=32).frames[0])
    for seed in range(12):
        demo = scripted_demo(seed, image_size=16)
        assert demo.success, (seed, demo.instruction)
        assert demo.frames.shape == (len(demo), 16, 16, 3) and demo.states.shape == demo.actions.shape == (len(demo), 7)
        assert demo.actions.dtype == np.float32 and demo.phases[-1] == "done"
        assert demo.subtasks[0] == f"pick up the {demo.scene.item(demo.goal.object).name}"


def test_put_demo_labels_follow_the_stages():
    demo = next(d for d in (scripted_demo(s, image_size=16) for s in range(20)) if d.goal.is_put)
    obj, vessel = demo.scene.item(demo.goal.object), demo.scene.item(demo.goal.vessel)
    stages = list(dict.fromkeys(demo.subtasks))
    assert stages == [f"pick up the {obj.name}", f"move the {obj.name} to the {vessel.name}",
                      f"place the {obj.name} {vessel.spec.preposition} the {vessel.name}",
                      f"move away from the {vessel.name}", "stop"]
    assert demo.moves.count("close gripper") == 1 and demo.moves.count("open gripper") == 1


def test_move_primitives():
    def a(dx=0.0, dy=0.0, dz=0.0, dyaw=0.0, g=1.0):
        return np.array([dx, dy, dz, 0.0, 0.0, dyaw, g])

    assert labels.move(a(dx=0.03), 1.0) == "move forward"
    assert labels.move(a(dx=-0.01, dy=0.02, dz=-0.02), 1.0) == "move backward left down"
    assert labels.move(a(dy=-0.03, dz=0.001), 1.0) == "move right"
    assert labels.move(a(g=0.0), 1.0) == "close gripper"
    assert labels.move(a(dx=0.03, g=1.0), 0.0) == "open gripper"
    assert labels.move(a(dyaw=-0.2), 1.0) == "rotate clockwise"
    assert labels.move(a(), 1.0) == labels.move(a(g=0.0), 0.0) == "stop"


def test_subtask_of_every_phase(table):
    goal = Goal("block_red", "bowl_blue")
    assert labels.subtask(table, goal, "lower") == "move the red block to the blue bowl"
    assert labels.subtask(table, goal, "drop", held="green cup") == "release the green cup"
    placing = labels.subtask(table, Goal("cup_green", "plate_yellow"), "release")
    assert placing == "place the green cup on the yellow plate"
    assert all(labels.subtask(table, goal, phase, held="green cup") for phase in PHASES)
    with pytest.raises(ValueError, match="unknown planner phase"):
        labels.subtask(table, goal, "dance")
