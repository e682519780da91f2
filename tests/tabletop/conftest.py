"""Fixtures for the tabletop tests: a hand-built scene with a block, a cup, a bowl and a plate."""

from __future__ import annotations

import pytest

from cast_jax.tabletop.scene import Item, Scene


@pytest.fixture(scope="session")
def table() -> Scene:
    """Red block at (0.35, 0.1), green cup at (0.45, -0.1), blue bowl at (0.45, 0.1), yellow plate at (0.3, -0.1)."""
    return Scene((
        Item("block_red", "block", "red", 0.35, 0.10),
        Item("cup_green", "cup", "green", 0.45, -0.10),
        Item("bowl_blue", "bowl", "blue", 0.45, 0.10),
        Item("plate_yellow", "plate", "yellow", 0.30, -0.10),
    ))
