"""Generated trajectories as CAST-schema RLDS: episodes, windows, and the cached dataset build."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tensorflow_datasets as tfds

from cast_jax.data import schema
from cast_jax.sim.dataset import DONE, GeneratedTrajectory, build_once, build_trajectory_dataset
from cast_jax.sim.generate import generate
from cast_jax.sim.scene import load_trajectory


def _read_back(data_dir: Path, name: str) -> dict[str, dict[str, dict]]:
    """split -> episode id -> {"meta": episode_metadata, "positions": [N, 2]} as stored."""
    builder = tfds.builder_from_directory(str(data_dir / name / "1.0.0"))
    out: dict[str, dict[str, dict]] = {}
    for split in builder.info.splits:
        episodes = {}
        for ep in tfds.as_numpy(builder.as_dataset(split=split)):
            meta = {k: v.decode() if isinstance(v, bytes) else v for k, v in ep["episode_metadata"].items()}
            positions = np.stack([s["observation"]["position"] for s in ep["steps"]])
            episodes[meta["episode_id"]] = {"meta": meta, "positions": positions}
        out[split] = episodes
    return out


def test_reads_a_trajectory_folder(dataset):
    traj_dir = dataset[0]
    trajectory = GeneratedTrajectory.from_dir(traj_dir)
    _, positions, yaws = load_trajectory(traj_dir)
    assert trajectory.id == f"{traj_dir.parent.name}/{traj_dir.name}"
    assert trajectory.dataset_name == traj_dir.parent.name
    assert len(trajectory) == len(yaws) and trajectory.images[3] == (traj_dir / "3.jpg").read_bytes()
    np.testing.assert_array_equal(trajectory.positions, positions)
    whole = trajectory.episode("whole", ["move forward"])
    assert len(whole) == len(yaws) and whole.instructions == ("move forward",)
    assert whole.branch is schema.Branch.HINDSIGHT and whole.file_path == str(traj_dir)
    assert (whole.source_episode_id, whole.source_start) == ("", 0)
    window = trajectory.episode("window", window=(2, 9))
    assert len(window) == 8 and window.instructions == ()
    assert (window.source_episode_id, window.source_start) == (trajectory.id, 2)
    np.testing.assert_array_equal(window.positions, positions[2:10])
    assert window.images == list(trajectory.images[2:10])
    with pytest.raises(ValueError, match=r"window \(5, 40\) outside frames"):
        trajectory.episode("late", window=(5, 40))


def test_episodes_read_back_through_tfds(tmp_path, dataset):
    trajectories = [GeneratedTrajectory.from_dir(d) for d in dataset]
    episodes = [t.episode(t.id) for t in trajectories] + [t.episode(f"{t.id}/4", window=(4, 10)) for t in trajectories]
    data_dir = schema.write_episodes(tmp_path / "tfds", "sim_test", {"train": episodes})
    stored = _read_back(data_dir.parent.parent, "sim_test")["train"]
    assert sorted(stored) == sorted(e.episode_id for e in episodes)
    for t in trajectories:
        np.testing.assert_allclose(stored[t.id]["positions"], t.positions, atol=1e-6)
        window = stored[f"{t.id}/4"]
        np.testing.assert_allclose(window["positions"], t.positions[4:11], atol=1e-6)
        assert (window["meta"]["source_episode_id"], window["meta"]["source_start"]) == (t.id, 4)
        assert stored[t.id]["meta"]["source_episode_id"] == ""


def test_builds_train_and_val_from_different_seeds(tmp_path):
    root = tmp_path / "cache"
    data_dir = build_trajectory_dataset(root, "sim_unlabeled", num_trajectories=3, val_trajectories=2, seed=4,
                                        image_size=16)
    assert data_dir == root / "tfds" and (root / DONE).is_file() and not (root / "raw").exists()
    stored = _read_back(data_dir, "sim_unlabeled")
    for split, count, seed in (("train", 3, 4), ("val", 2, 5)):
        expected = generate(tmp_path / "expected" / split, count, seed, image_size=16, progress=False)
        ids = [f"{split}/{d.parent.name}/{d.name}" for d in expected]
        assert sorted(stored[split]) == sorted(ids)
        for episode_id, traj_dir in zip(ids, expected, strict=True):
            _, positions, _ = load_trajectory(traj_dir)
            np.testing.assert_allclose(stored[split][episode_id]["positions"], positions, atol=1e-6)
            assert stored[split][episode_id]["meta"]["dataset_name"] == traj_dir.parent.name


def test_an_interrupted_build_is_redone(tmp_path):
    root = tmp_path / "cache"
    calls: list[str] = []

    def interrupted() -> None:
        (root / "half").mkdir(parents=True)
        raise KeyboardInterrupt

    def complete() -> None:
        calls.append("built")
        root.mkdir(parents=True)
        (root / "all").write_text("x")

    with pytest.raises(KeyboardInterrupt):
        build_once(root, interrupted)
    assert (root / "half").is_dir() and not (root / DONE).exists()
    build_once(root, complete)
    assert sorted(p.name for p in root.iterdir()) == ["all", DONE] and calls == ["built"]
    build_once(root, complete)  # a completed build is reused
    assert calls == ["built"]


def test_a_dataset_left_half_written_is_rebuilt(tmp_path):
    root = tmp_path / "cache"
    (root / "raw" / "train").mkdir(parents=True)
    (root / "raw" / "train" / "stale.jpg").write_bytes(b"")
    data_dir = build_trajectory_dataset(root, "sim_unlabeled", num_trajectories=1, val_trajectories=1, seed=0,
                                        image_size=16)
    assert (root / DONE).is_file() and not (root / "raw").exists()
    assert {split: len(eps) for split, eps in _read_back(data_dir, "sim_unlabeled").items()} == {"train": 1, "val": 1}
