import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.tabletop import detectors
from cast_jax.tabletop.gripper import NOT_HELD, ArmState, initial_state


def with_block(table, position, held=NOT_HELD, gripper=1.0) -> ArmState:
    state = initial_state(table)
    positions = state.positions.copy()
    positions[0] = position
    return ArmState(state.pose, gripper, positions, held)


def test_picked_up_needs_holding_closed_and_lifted(table):
    lifted = detectors.picked_up(table, with_block(table, [0.35, 0.1, 0.05], held=0, gripper=0.0), "block_red")
    assert lifted is True  # a Python bool: results are counted and written as JSON
    assert not detectors.picked_up(table, with_block(table, [0.35, 0.1, 0.02], held=0, gripper=0.0), "block_red")
    assert not detectors.picked_up(table, with_block(table, [0.35, 0.1, 0.05]), "block_red")  # not held
    assert not detectors.picked_up(table, with_block(table, [0.35, 0.1, 0.05], held=0, gripper=0.0), "cup_green")


def test_placed_needs_rest_on_the_floor_of_the_named_vessel(table):
    floor = table.item("bowl_blue").spec.floor
    assert detectors.placed(table, with_block(table, [0.45, 0.1, floor]), "block_red", "bowl_blue")
    assert not detectors.placed(table, with_block(table, [0.45, 0.1, floor], held=0, gripper=0.0),
                                "block_red", "bowl_blue")  # still held
    assert not detectors.placed(table, with_block(table, [0.45, 0.1, 0.03]), "block_red", "bowl_blue")  # in the air
    assert not detectors.placed(table, with_block(table, [0.45, 0.1, floor]), "block_red", "plate_yellow")
    assert not detectors.placed(table, with_block(table, [0.45, 0.1, floor]), "block_red", "cup_green")


@settings(max_examples=80, deadline=None)
@given(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1))
def test_placed_matches_the_footprint(table, dx, dy):
    bowl = table.item("bowl_blue")
    state = with_block(table, [bowl.x + dx, bowl.y + dy, bowl.spec.floor])
    assert detectors.placed(table, state, "block_red", "bowl_blue") == (np.hypot(dx, dy) <= bowl.spec.size[0])


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 0.1))
def test_picked_up_matches_the_lift_height(table, z):
    state = with_block(table, [0.35, 0.1, z], held=0, gripper=0.0)
    assert detectors.picked_up(table, state, "block_red") == (z >= detectors.LIFT_HEIGHT)
