import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.tabletop import gripper
from cast_jax.tabletop.constants import MAX_ROTATION, MAX_TRANSLATION, WORKSPACE_HIGH, WORKSPACE_LOW
from cast_jax.tabletop.gripper import NOT_HELD, initial_state, step

OPEN, CLOSE = 1.0, 0.0


def at(table, x, y, z, gripper_open=True):
    state = initial_state(table, np.array([x, y, z, 0.0, 0.0, 0.0]))
    return state if gripper_open else step(table, state, [0, 0, 0, 0, 0, 0, CLOSE])


def act(dx=0.0, dy=0.0, dz=0.0, g=OPEN):
    return np.array([dx, dy, dz, 0.0, 0.0, 0.0, g])


def test_closing_around_an_object_grasps_it_and_carries_it(table):
    state = step(table, at(table, 0.35, 0.10, 0.02), act(g=CLOSE))  # the red block, fingertips mid-height
    assert state.held == table.index("block_red") and not state.is_open
    for _ in range(4):
        state = step(table, state, act(dz=0.02, g=CLOSE))
    np.testing.assert_allclose(state.positions[0], [0.35, 0.10, 0.08])
    assert state.vector().shape == (7,) and state.vector().dtype == np.float32


def test_closing_out_of_reach_grasps_nothing(table):
    assert step(table, at(table, 0.35 + 0.03, 0.10, 0.02), act(g=CLOSE)).held == NOT_HELD  # beside it
    assert step(table, at(table, 0.35, 0.10, 0.08), act(g=CLOSE)).held == NOT_HELD  # above it
    assert step(table, at(table, 0.45, 0.10, 0.02), act(g=CLOSE)).held == NOT_HELD  # vessels are not grasped
    # A gripper already closed does not grasp by moving onto an object.
    closed = at(table, 0.35, 0.10, 0.10, gripper_open=False)
    for _ in range(5):
        closed = step(table, closed, act(dz=-0.02, g=CLOSE))
    assert closed.held == NOT_HELD


def carry_to(table, x, y):
    state = step(table, at(table, 0.35, 0.10, 0.02), act(g=CLOSE))
    state = step(table, state, act(dz=0.03, g=CLOSE))
    state = gripper.ArmState(np.array([x, y, 0.09, 0, 0, 0]), state.gripper,
                             state.positions, state.held, state.grasp_offset)
    state = step(table, state, act(g=CLOSE))  # carried along to the new pose
    return step(table, state, act(g=OPEN))


def test_release_over_a_vessel_lands_on_its_floor_else_on_the_table(table):
    in_bowl = carry_to(table, 0.46, 0.11)
    assert in_bowl.held == NOT_HELD and in_bowl.is_open
    np.testing.assert_allclose(in_bowl.positions[0], [0.46, 0.11, table.item("bowl_blue").spec.floor])
    on_table = carry_to(table, 0.55, 0.2)
    np.testing.assert_allclose(on_table.positions[0], [0.55, 0.2, 0.0])
    on_plate = carry_to(table, 0.31, -0.12)
    assert on_plate.positions[0, 2] == pytest.approx(table.item("plate_yellow").spec.floor)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7))
def test_actions_are_clipped_and_poses_stay_in_the_workspace(table, action):
    state = initial_state(table, np.array([0.6, 0.27, 0.01, 0.45, -0.45, 3.1]))
    new = step(table, state, np.array(action))
    clipped = gripper.clip_action(np.array(action))
    assert np.linalg.norm(clipped[:3]) <= MAX_TRANSLATION + 1e-12
    assert np.abs(clipped[3:6]).max() <= MAX_ROTATION + 1e-12
    assert (new.pose[:3] >= WORKSPACE_LOW - 1e-12).all() and (new.pose[:3] <= WORKSPACE_HIGH + 1e-12).all()
    assert -np.pi <= new.pose[5] < np.pi
    assert new.gripper in (0.0, 1.0)


def test_bad_actions_are_errors(table):
    with pytest.raises(ValueError, match="7 finite numbers"):
        step(table, initial_state(table), np.zeros(6))
    with pytest.raises(ValueError, match="7 finite numbers"):
        step(table, initial_state(table), [0, 0, np.nan, 0, 0, 0, 1])
