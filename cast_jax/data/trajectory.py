"""Per-episode transforms (pure TF functions over one trajectory of T steps): targets, masks, windows.

Order inside `frames_of_trajectory`: action targets + padding masks -> which frames train (observed
start, counterfactual rule, the caller's frame mask, e.g. `atomic_frames`, subsampling) -> instruction
per frame -> observation window -> one record per training frame. Normalization is applied by the caller
between targets and frames.
"""

from __future__ import annotations

import numpy as np
import tensorflow as tf

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.augment import decompose
from cast_jax.data.config import TrajectoryConfig

Tensor = tf.Tensor


def _future_index(num_steps: Tensor, horizon: int) -> tuple[Tensor, Tensor]:
    """-> idx [T, H] = t + k, valid [T, H] = idx < T."""
    t = tf.range(num_steps)[:, None]
    idx = t + tf.range(horizon)[None, :]
    return idx, idx < num_steps


def navigation_targets(position: Tensor, yaw: Tensor, spacing: Tensor, horizon: int) -> tuple[Tensor, Tensor]:
    """The next H per-step displacements in the robot frame at t, in units of the waypoint spacing.

    target[t, k] = R(-yaw[t]) (p[t+k+1] - p[t+k]) / spacing, x forward and y left.

    Args:
      position: [T, 2] world frame; yaw: [T]; spacing: [] metres per step.
    Returns:
      targets [T, H, 2] float32 (0 where padded) and mask [T, H] bool (False past the last pose).
    """
    position = tf.cast(position, tf.float32)
    t_steps = tf.shape(position)[0]
    deltas = position[1:] - position[:-1]  # [T-1, 2]
    idx, _ = _future_index(t_steps, horizon)
    valid = idx + 1 < t_steps
    d = tf.gather(deltas, tf.minimum(idx, tf.maximum(t_steps - 2, 0)))  # [T, H, 2]
    d = tf.where(valid[..., None], d, 0.0)
    cos, sin = tf.cos(yaw)[:, None], tf.sin(yaw)[:, None]
    forward = cos * d[..., 0] + sin * d[..., 1]
    left = -sin * d[..., 0] + cos * d[..., 1]
    return tf.stack([forward, left], -1) / tf.cast(spacing, tf.float32), valid


def per_step_targets(action: Tensor, horizon: int) -> tuple[Tensor, Tensor]:
    """target[t, k] = action[t+k]: [T, D] -> targets [T, H, D] (0 where padded), mask [T, H]."""
    t_steps = tf.shape(action)[0]
    idx, valid = _future_index(t_steps, horizon)
    targets = tf.gather(tf.cast(action, tf.float32), tf.minimum(idx, t_steps - 1))
    return tf.where(valid[..., None], targets, 0.0), valid


def train_frame_mask(
    observed: Tensor, target_mask: Tensor, branch_index: Tensor, config: TrajectoryConfig
) -> Tensor:
    """[T] bool: frames that yield a training sample.

    A frame trains when its observation is real and its chunk has at least one (with
    `require_full_chunk`: H) real step. In a counterfactual (branch_index b >= 0), frames after b have no
    observation, and only the last `counterfactual_label_frames` frames before b (None: all) plus b
    itself carry the counterfactual label.
    """
    has_target = tf.reduce_all(target_mask, -1) if config.require_full_chunk else target_mask[:, 0]
    mask = observed & has_target
    if config.counterfactual_label_frames is not None:
        t = tf.range(tf.shape(observed)[0], dtype=tf.int32)
        first = tf.cast(branch_index, tf.int32) - config.counterfactual_label_frames
        mask &= (branch_index < 0) | (t >= first)
    return mask


def atomic_frames(position: Tensor, yaw: Tensor, spacing: Tensor, targets: Tensor, command: str) -> Tensor:
    """[T] bool: frames that are training samples of atomic `command` (decompose.frame_labels on odometry).

    Args:
      position: [T, 2] metres; yaw: [T]; spacing: [] metres per step; targets: [T, H, 2] raw navigation
        targets (waypoint-spacing units, before normalization).
    """
    def labels(p: np.ndarray, y: np.ndarray, s: np.ndarray, tg: np.ndarray) -> np.ndarray:
        return decompose.frame_labels(p, y.reshape(-1), tg, waypoint_spacing=float(s))

    out = tf.numpy_function(labels, [position, yaw, spacing, targets], tf.int32, stateful=False)
    return tf.ensure_shape(out, [None]) == ATOMIC_COMMANDS.index(command)


def subsample_frames(mask: Tensor, max_frames: int | None, seed: Tensor) -> Tensor:
    """Keeps a seeded uniform choice of at most `max_frames` of the True frames of `mask` [T]."""
    if max_frames is None:
        return mask
    scores = tf.where(mask, tf.random.stateless_uniform(tf.shape(mask), seed), 2.0)
    rank = tf.argsort(tf.argsort(scores))  # rank of each frame among the scores
    return mask & (rank < max_frames)


def sample_instructions(instructions: Tensor, num_frames: Tensor, seed: Tensor) -> tuple[Tensor, Tensor]:
    """One instruction per frame, uniform over the non-empty candidates.

    Args:
      instructions: [K] string (empty strings are not candidates).
      seed: [2] int stateless seed.
    Returns:
      [T] string (b"" when there is no candidate) and a [] bool "has a candidate".
    """
    candidates = tf.boolean_mask(instructions, tf.strings.length(tf.strings.strip(instructions)) > 0)
    n = tf.shape(candidates)[0]
    choice = tf.random.stateless_uniform([num_frames], seed, minval=0, maxval=tf.maximum(n, 1), dtype=tf.int32)
    padded = tf.concat([candidates, [""]], 0)
    return tf.gather(padded, tf.where(n > 0, choice, n)), n > 0


def observation_window(image: Tensor, observed: Tensor, window: int) -> tuple[Tensor, Tensor]:
    """[T] encoded frames -> [T, W] frames t-W+1..t and [T, W] mask (False before the start or unobserved)."""
    t = tf.range(tf.shape(image)[0])[:, None]
    idx = t - (window - 1) + tf.range(window)[None, :]
    clipped = tf.maximum(idx, 0)
    mask = (idx >= 0) & tf.gather(observed, clipped)
    return tf.where(mask, tf.gather(image, clipped), ""), mask


def frames_of_trajectory(
    traj: dict[str, Tensor],
    targets: Tensor,
    target_mask: Tensor,
    config: TrajectoryConfig,
    seed: Tensor,
    *,
    allow_empty_instruction: bool,
    frame_mask: Tensor | None = None,
) -> dict[str, Tensor]:
    """All training frames of one trajectory, each a record with a leading [N] axis.

    Args:
      traj: a standardized trajectory (cast_jax.data.rlds).
      targets: [T, H, D] normalized targets; target_mask [T, H].
      seed: [2] stateless seed of this episode (instruction choice, subsampling).
      frame_mask: [T] bool, further frames to leave out (before subsampling), e.g. `atomic_frames`.
    Returns (N = number of training frames):
      image [N, W] string, image_mask [N, W] bool, instruction [N] string, actions [N, H, D] float32,
      action_mask [N, H] bool, frame_index [N] int32, episode_id [N] string, branch_id [N] int32.
    """
    num_steps = tf.shape(traj["observed"])[0]
    seeds = tf.random.experimental.stateless_split(seed, 2)
    mask = train_frame_mask(traj["observed"], target_mask, traj["branch_index"], config)
    if frame_mask is not None:
        mask &= frame_mask
    mask = subsample_frames(mask, config.max_frames_per_episode, seeds[0])
    instruction, has_instruction = sample_instructions(traj["instructions"], num_steps, seeds[1])
    if not allow_empty_instruction:
        mask &= has_instruction
    images, image_mask = observation_window(traj["image"], traj["observed"], config.window)
    keep = tf.where(mask)[:, 0]
    n = tf.shape(keep)[0]
    return {
        "image": tf.gather(images, keep),
        "image_mask": tf.gather(image_mask, keep),
        "instruction": tf.gather(instruction, keep),
        "actions": tf.gather(targets, keep),
        "action_mask": tf.gather(target_mask, keep),
        "frame_index": tf.cast(keep, tf.int32),
        "episode_id": tf.fill([n], traj["episode_id"]),
        "branch_id": tf.fill([n], traj["branch_id"]),
    }
