"""The experiment's sizes, in one place: how much data, how long each model trains, how it is evaluated.

    tiny  the end-to-end test: 9 trajectories at 32 px, a 2-step atomic policy (a few thousand parameters, 4
          diffusion steps, batch 8: `atomic_overrides`), 10 VLA steps of nav:demo's
          small model at batch 8 (one validation batch at the end, for the diagnostics), 1 trial on 3 tasks
          (one per category). Checks the plumbing, not CAST.
    demo  python -m cast_jax.demo's sizes: 60 trajectories at 64 px, an 800-step atomic policy, nav:demo
          (1,500 steps at batch 32), 2 trials on all 27 tasks.
    sim   the synthetic-world experiment proper: the nav:sim variant of configs/nav.py with its own steps
          and batch, 5 trials on all 27 tasks. Its config is read only when this scale is asked for.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import ml_collections

from cast_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Scale:
    name: str
    num_trajectories: int  # explorer trajectories per seed
    image_size: int  # generated frames (and the evaluation's camera), pixels
    atomic_steps: int  # training steps of the atomic policy (configs/atomic.py demo variant)
    nav_variant: str  # configs/nav.py variant the arms train
    nav_overrides: tuple[tuple[str, Any], ...] = ()  # (dotted field, value) applied to that variant
    trials: int = 5  # start states per task (per seed)
    tasks: tuple[str, ...] | None = None  # benchmark task selectors; None = all 27
    augment_variant: str = "demo"  # configs/augment.py variant
    demo_worlds: int = 40  # worlds per task of the planner_demos arm's data (cast_jax.sim.demonstrations)
    atomic_overrides: tuple[tuple[str, Any], ...] = ()  # applied to the atomic policy's config (demo variant)

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for key in ("nav_overrides", "atomic_overrides"):
            d[key] = [[k, list(v) if isinstance(v, tuple) else v] for k, v in d[key]]
        d["tasks"] = None if self.tasks is None else list(self.tasks)
        return d


# The atomic policy of both experiments' tiny scales (configs/atomic.py fields): a few thousand parameters and 4
# diffusion steps. Its train step and parameter initialisation compile in about 18 s under the tests' compile
# flags, against about 29 s for the demo variant's model; those scales check the plumbing, not the policy.
TINY_ATOMIC_MODEL: tuple[tuple[str, Any], ...] = (
    ("model.encoder_depth", 0.2), ("model.encoder_head_channels", 64), ("model.embed_dim", 32),
    ("model.fusion_layers", 1), ("model.fusion_heads", 2), ("model.mlp_width", 32), ("model.mlp_blocks", 1),
    ("model.time_embed_dim", 16), ("model.diffusion_steps", 4))

SCALES: dict[str, Scale] = {
    "tiny": Scale(
        "tiny", num_trajectories=9, image_size=32, atomic_steps=2, nav_variant="demo",
        nav_overrides=(("num_steps", 10), ("batch_size", 8), ("eval_interval", 10), ("eval.batch_size", 8),
                       ("eval.num_batches", 1), ("save_interval", 10),
                       ("log_interval", 5), ("optimizer.warmup_steps", 2), ("data.shuffle_buffer", 64),
                       ("model.vision.image_size", 28)),
        trials=1, tasks=("office/chair", "office/door_on_right", "kitchen/windows"), demo_worlds=2,
        atomic_overrides=(*TINY_ATOMIC_MODEL, ("model.unet_dims", (16, 32)), ("model.norm_groups", 4),
                          ("batch_size", 8), ("data.shuffle_buffer", 100))),
    "demo": Scale("demo", num_trajectories=60, image_size=64, atomic_steps=800, nav_variant="demo", trials=2),
    "sim": Scale("sim", num_trajectories=300, image_size=64, atomic_steps=1500, nav_variant="sim", trials=5,
                 augment_variant="sim", demo_worlds=100),
}


def get_scale(name: str) -> Scale:
    if name not in SCALES:
        raise ConfigError(f"--scale={name}: unknown scale; expected one of {', '.join(SCALES)}")
    return SCALES[name]


def nav_config(scale: Scale) -> ml_collections.ConfigDict:
    """The unlocked nav config the arms train (before the per-arm data fields); read on demand, so a variant
    that configs/nav.py does not define fails only the scale that uses it."""
    from cast_jax.train.config_loading import load_config

    try:
        c = load_config(f"nav:{scale.nav_variant}")
    except ConfigError as e:
        raise ConfigError(f"--scale={scale.name} trains nav:{scale.nav_variant}, which configs/nav.py cannot "
                          f"give: {e}") from e
    return apply_overrides(c, scale.nav_overrides, f"scale {scale.name}: nav:{scale.nav_variant}")


def apply_overrides(c: ml_collections.ConfigDict, overrides: tuple[tuple[str, Any], ...],
                    where: str) -> ml_collections.ConfigDict:
    """Sets each (dotted field, value) of `overrides` in `c`; a field `c` lacks is a ConfigError naming `where`."""
    for dotted, value in overrides:
        *parents, leaf = dotted.split(".")
        node = c
        for key in parents:
            node = node[key]
        if leaf not in node:
            raise ConfigError(f"{where} has no field {dotted!r}")
        node[leaf] = value
    return c
