import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from cast_jax.sim.constants import DATASET_NAMES, ROBOT_RADIUS
from cast_jax.sim.generate import generate, main
from cast_jax.sim.scene import load_trajectory


def test_gnm_layout(dataset):
    assert {d.parent.name for d in dataset} == set(DATASET_NAMES.values())
    for d in dataset:
        data = pickle.loads((d / "traj_data.pkl").read_bytes())
        assert set(data) == {"position", "yaw"}
        n = len(data["yaw"])
        assert data["position"].shape == (n, 2) and data["position"].dtype == np.float64
        assert data["yaw"].shape == (n,) and data["yaw"].dtype == np.float64
        assert 12 <= n <= 20
        assert sorted(p.name for p in d.glob("*.jpg")) == sorted(f"{i}.jpg" for i in range(n))
        scene = json.loads((d / "scene.json").read_text())
        assert scene["waypoint_spacing"] == 0.2 and scene["frame_rate"] == 4.0
        assert scene["dataset"] == d.parent.name and len(scene["frames"]) == n
        assert {"id", "kind", "colour", "x", "y", "yaw"} <= set(scene["world"]["objects"][0])


def test_motion_is_physical_and_collision_free(dataset):
    for d in dataset:
        scene, position, yaw = load_trajectory(d)
        steps = np.linalg.norm(np.diff(position, axis=0), axis=1)
        assert steps.max() <= 0.2 + 1e-9
        assert np.all(np.abs(yaw) <= np.pi)
        assert scene.world.clearance(position).min() >= ROBOT_RADIUS


def test_same_seed_gives_identical_bytes(tmp_path, dataset):
    again = generate(tmp_path / "again", 3, seed=5, image_size=32, min_frames=12, max_frames=20,
                     progress=False)
    for a, b in zip(dataset, again, strict=True):
        files = sorted(p.name for p in a.iterdir())
        assert files == sorted(p.name for p in b.iterdir())
        for name in files:
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
    parallel = generate(tmp_path / "parallel", 3, seed=5, image_size=32, min_frames=12, max_frames=20,
                        progress=False, workers=2)
    for a, b in zip(dataset, parallel, strict=True):  # processes side by side write the same files
        assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
        assert all((a / p.name).read_bytes() == (b / p.name).read_bytes() for p in a.iterdir())
    other = generate(tmp_path / "other", 1, seed=6, image_size=32, min_frames=12, max_frames=20,
                     progress=False)
    assert (other[0] / "traj_data.pkl").read_bytes() != (dataset[0] / "traj_data.pkl").read_bytes()


def test_refuses_non_empty_output(tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        generate(tmp_path, 1, seed=0, progress=False)
    assert (tmp_path / "keep.txt").read_text() == "mine"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="unknown world kind"):
        generate(tmp_path / "a", 1, seed=0, world="moon", progress=False)
    with pytest.raises(ValueError, match="num_trajectories"):
        generate(tmp_path / "b", 0, seed=0, progress=False)
    with pytest.raises(ValueError, match="workers must be >= 0"):
        generate(tmp_path / "c", 1, seed=0, progress=False, workers=-1)
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


def test_cli_one_world(tmp_path, capsys):
    main([f"--out={tmp_path / 'cli'}", "--num_trajectories=1", "--seed=1", "--world=park",
          "--image_size=16", "--min_frames=5", "--max_frames=6"])
    assert [p.name for p in Path(tmp_path / "cli").iterdir()] == ["sim_park"]
    assert "wrote 1 trajectories" in capsys.readouterr().out
