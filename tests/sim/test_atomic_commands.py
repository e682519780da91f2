import pytest

from cast_jax.atomic_commands import ATOMIC_COMMANDS, AtomicCommand, command_for_motion


def test_exact_strings():
    assert ATOMIC_COMMANDS == ("turn left", "turn right", "adjust left", "adjust right",
                               "go forward", "stop")
    assert AtomicCommand("go forward") is AtomicCommand.GO_FORWARD


@pytest.mark.parametrize(
    ("dyaw", "dist", "expected"),
    [(1.0, 1.0, "turn left"), (-1.0, 0.1, "turn right"), (0.05, 1.0, "go forward"),
     (0.05, 0.2, "stop"), (0.3, 1.0, "adjust left"), (-0.3, 1.0, "adjust right"),
     (0.7, 1.0, None), (2 * 3.14159265 + 1.0, 1.0, "turn left")],
)
def test_bands(dyaw, dist, expected):
    assert command_for_motion(dyaw, dist) == (None if expected is None else AtomicCommand(expected))
