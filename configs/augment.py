"""CAST augmentation pipeline (``python -m cast_jax.augment --config=augment[:VARIANT]``).

Variants:
  (none), nav  the paper's numbers: a description every 3rd frame, windows of 10-30 described frames.
  tiny         small windows and splits for tests on 30-50 frame generated trajectories.
  demo         what python -m cast_jax.demo runs: windows of 12-28 frames on its explorer trajectories.

Fields listed in `RESUMABLE_FIELDS` (cast_jax.augment.pipeline) may change between a run and its
resume; every other field is recorded in DIR/manifest.json and must match.
"""

from __future__ import annotations

import ml_collections


def get_config(variant: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.src = ""  # GNM-layout root: <src>/<dataset>/<trajectory>/{0.jpg.., traj_data.pkl}
    c.out = ""  # output folder: stage rows, VLM answers, tfds/<name>, report.{json,md}
    c.name = "cast_augmented"  # TFDS dataset name under <out>/tfds
    c.atomic_policy = ""  # workdir of a trained atomic-policy run (--config=atomic)
    c.seed = 0  # windows, counterfactual action samples and the train/val split
    c.on_bad = "error"  # error | skip: a bad trajectory stops the run, or is counted and left out

    c.describe_every = 3  # K: describe frame pairs (t - K, t) for t = K, 2K, ...
    c.window_min = 10  # hindsight windows span this many described frames at least ...
    c.window_max = 30  # ... and at most
    c.windows_per_trajectory = 4  # random windows drawn per trajectory (repeats are drawn once)

    c.counterfactual_prefix = -1  # observed frames before the branch; -1 = from the window start
    c.val_fraction = 0.1  # share of trajectories in the val split

    c.vlm = ml_collections.ConfigDict()
    c.vlm.backend = "oracle"  # oracle | noisy_oracle (answers from the generated scenes)
    c.vlm.accuracy_hindsight = 0.6  # noisy_oracle only
    c.vlm.accuracy_counterfactual = 0.7  # noisy_oracle only
    c.vlm.seed = 0  # noisy_oracle only
    c.vlm.batch_size = 64  # requests per backend call

    c.progress = True  # tqdm bars on the long stages

    if variant in (None, "", "nav"):
        return c
    if variant == "tiny":
        c.window_min, c.window_max, c.windows_per_trajectory = 4, 8, 2
        c.val_fraction = 0.34
        c.vlm.batch_size = 16
        c.progress = False
        return c
    if variant == "demo":  # python -m cast_jax.demo: 40-120 frame explorer runs, short windows (~3-7 s)
        c.describe_every = 2
        c.window_min, c.window_max, c.windows_per_trajectory = 6, 14, 6
        return c
    raise ValueError(f"unknown augment variant {variant!r}; known: nav, tiny, demo")
