"""AtomicPolicy.sample (determinism, batch invariance, errors) and chunk_to_poses."""

from __future__ import annotations

import numpy as np
import pytest

from cast_jax.data.config import Normalization
from cast_jax.data.normalization import ActionNormalization
from cast_jax.policies import AtomicPolicy, chunk_to_poses

BOUNDS = ActionNormalization(Normalization.MINMAX, [0.8, 0.0], [0.5, 0.4])


@pytest.fixture(scope="module")
def policy(tiny_config, tiny_params):
    return AtomicPolicy(tiny_config, tiny_params, BOUNDS)


def frames(config, batch, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (batch, config.context, *config.input_size, 3), np.uint8)


def test_same_seed_same_chunks_and_batch_size_does_not_change_a_chunk(policy, tiny_config):
    images = frames(tiny_config, 4)
    commands = ["turn left", "stop", "adjust right", "go forward"]
    a = policy.sample(images, commands, seed=3)
    assert a.shape == (4, tiny_config.horizon, 2) and a.dtype == np.float32
    np.testing.assert_array_equal(a, policy.sample(images, commands, seed=3))
    assert np.abs(policy.sample(images, commands, seed=4) - a).max() > 1e-3
    # Chunks come back in waypoint units: inside the un-normalized [-1, 1] box.
    low, high = BOUNDS.center - BOUNDS.scale, BOUNDS.center + BOUNDS.scale
    assert np.all(a >= low - 1e-5) and np.all(a <= high + 1e-5)
    np.testing.assert_allclose(policy.sample(images[:1], commands[:1], seed=3), a[:1], atol=1e-5)
    # Sample i is keyed by its position: the second half of the batch alone is not the same draw...
    alone = policy.sample(images[2:], commands[2:], seed=3)
    assert np.abs(alone - a[2:]).max() > 1e-3
    # ...but other samples' content never leaks in.
    other = images.copy()
    other[1:] = 0
    np.testing.assert_allclose(policy.sample(other, ["turn left", "stop", "stop", "stop"], seed=3)[0], a[0], atol=1e-5)


def test_masked_context_frames_do_not_matter(policy, tiny_config):
    # At an episode's start the past frames do not exist: masked, their pixels must not change the chunk.
    images = frames(tiny_config, 2)
    mask = np.array([[False, True], [True, True]])
    a = policy.sample(images, ["turn left", "stop"], seed=1, image_mask=mask)
    other = images.copy()
    other[0, 0] = 255 - other[0, 0]
    b = policy.sample(other, ["turn left", "stop"], seed=1, image_mask=mask)
    np.testing.assert_allclose(b, a, atol=1e-5)
    # Unmasked, the past frame is seen.
    assert np.abs(policy.sample(other, ["turn left", "stop"], seed=1)[0]
                  - policy.sample(images, ["turn left", "stop"], seed=1)[0]).max() > 1e-4
    with pytest.raises(ValueError, match="image_mask"):
        policy.sample(images, ["stop", "stop"], seed=0, image_mask=np.array([[True, False], [True, True]]))
    with pytest.raises(ValueError, match="image_mask"):
        policy.sample(images, ["stop", "stop"], seed=0, image_mask=np.ones((2, 3), bool))


def test_act_is_sample_of_one(policy, tiny_config):
    images = frames(tiny_config, 1)
    np.testing.assert_array_equal(policy.act(images[0], "turn right", seed=5),
                                  policy.sample(images, ["turn right"], seed=5)[0])
    with pytest.raises(ValueError, match="context frames"):
        policy.act(images[0, 0], "turn right")


def test_bad_input_raises(policy, tiny_config):
    images = frames(tiny_config, 2)
    with pytest.raises(ValueError, match="unknown atomic command 'turn around'"):
        policy.sample(images, ["turn left", "turn around"], seed=0)
    with pytest.raises(ValueError, match="too few frames"):
        policy.sample(images[:, :1], ["stop", "stop"], seed=0)
    with pytest.raises(ValueError, match="wrong layout"):
        policy.sample(frames(tiny_config, 2)[:, :, :16], ["stop", "stop"], seed=0)
    with pytest.raises(ValueError, match="uint8"):
        policy.sample(images.astype(np.float32), ["stop", "stop"], seed=0)
    with pytest.raises(ValueError, match="1 commands for 2 observations"):
        policy.sample(images, ["stop"], seed=0)
    with pytest.raises(ValueError, match="method"):
        AtomicPolicy(tiny_config, policy.params, BOUNDS, method="euler")


def test_ddim_policy_samples(tiny_config, tiny_params):
    ddim = AtomicPolicy(tiny_config, tiny_params, BOUNDS, method="ddim", ddim_steps=3)
    assert len(ddim.timesteps) == 3 and ddim.eta == 0.0
    out = ddim.sample(frames(tiny_config, 2), ["stop", "turn right"], seed=0)
    assert out.shape == (2, tiny_config.horizon, 2) and np.isfinite(out).all()


def test_chunk_to_poses():
    spacing = 0.25
    straight = np.tile([1.0, 0.0], (4, 1))
    poses = chunk_to_poses(straight, np.array([1.0, 2.0, np.pi / 2]), spacing)
    assert poses.shape == (5, 3)
    np.testing.assert_allclose(poses[:, :2], [[1, 2 + 0.25 * k] for k in range(5)], atol=1e-12)
    np.testing.assert_allclose(poses[:, 2], np.pi / 2)
    # A left step in the robot frame moves along -x when the robot faces +y; standing still keeps the heading.
    poses = chunk_to_poses(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([0.0, 0.0, np.pi / 2]), 1.0)
    np.testing.assert_allclose(poses[1, :2], [-1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(poses[1:, 2], np.pi, atol=1e-12)
    with pytest.raises(ValueError, match="expected chunk"):
        chunk_to_poses(np.zeros((4, 3)), np.zeros(3), 1.0)


def test_chunk_to_poses_inverts_the_navigation_targets():
    # Poses -> the pipeline's targets at frame 0 -> chunk_to_poses gives the poses back.
    import tensorflow as tf

    from cast_jax.data.trajectory import navigation_targets

    rng = np.random.default_rng(0)
    yaws = np.cumsum(rng.normal(0, 0.3, 9)) + 0.7
    positions = np.concatenate([[[3.0, -1.0]], 3.0 + np.cumsum(rng.normal(0.2, 0.05, (8, 2)), 0)])
    targets, _ = navigation_targets(tf.constant(positions, tf.float32), tf.constant(yaws, tf.float32), 0.2, 8)
    poses = chunk_to_poses(targets.numpy()[0], np.array([*positions[0], yaws[0]]), 0.2)
    np.testing.assert_allclose(poses[:, :2], positions, atol=1e-4)
