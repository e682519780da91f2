"""Fixtures for the synthetic-world tests: a hand-built room and a small generated dataset."""

from __future__ import annotations

import pytest

from cast_jax.sim.generate import generate
from cast_jax.sim.world import SceneObject, Structure, Wall, World


@pytest.fixture(scope="session")
def room() -> World:
    """A 10 m x 6 m room: a bin at (5, 0), a chair at (5, 2), and the south wall as a structure."""
    walls = (
        Wall("wall_s", (-1.0, -3.0), (9.0, -3.0), "white wall"),
        Wall("wall_e", (9.0, -3.0), (9.0, 3.0), "grey wall"),
        Wall("wall_n", (9.0, 3.0), (-1.0, 3.0), "glass wall"),
        Wall("wall_w", (-1.0, 3.0), (-1.0, -3.0), "grey wall"),
    )
    objects = (
        SceneObject("bin", "garbage bin", "blue", 5.0, 0.0, 0.0, "circle", (0.25,), 0.8),
        SceneObject("chair", "chair", "red", 5.0, 2.0, 0.0, "box", (0.25, 0.25), 0.9),
    )
    structures = (Structure("south", "white wall", ("wall_s",), ((0.0, -2.3), (8.0, -2.3))),)
    return World("office", 0, walls, objects, structures, (0.0, 0.0, 0.0), (-1.0, -3.0, 9.0, 3.0),
                 {"bin": "bin", "chair": "chair", "south": "south"})


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> list:
    """Three short generated trajectories, one per world kind."""
    out = tmp_path_factory.mktemp("sim_data")
    return generate(out / "data", num_trajectories=3, seed=5, image_size=32, min_frames=12,
                    max_frames=20, progress=False)
