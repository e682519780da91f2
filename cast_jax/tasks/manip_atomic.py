"""The manipulation atomic policy: pi_a(a_t | subtask or move command, o_t), one 7-D Bridge action per step.

The paper's manipulation pi_a outputs non-chunked Cartesian deltas conditioned on an atomic command, the
Embodied-CoT-style subtask ("move the red block to the blue bowl") or move ("move left down", "close
gripper"). It is the navigation atomic policy's model and trainer (`AtomicTask`) with horizon 1, 7-D actions
and a text command encoder, trained on atomic-branch episodes of the CAST schema with per-step actions
(standardizer "cast_manip"): every labeled segment of a Bridge-layout episode is an episode whose only
instruction is its label (`cast_jax.data.subtasks.atomic_episodes`), so each frame is a sample of its
subtask and of its move. Actions are mapped onto [-1, 1] by the training split's per-dimension min/max,
the gripper (0 closed, 1 open) left as it is.

Data (config.data.source):
  * tabletop: scripted tabletop demonstrations (`cast_jax.tabletop.dataset`), written and converted on
    first use under cache_dir (data.tabletop.*: episodes, val_episodes, seed, image_size);
  * rlds: a CAST-schema dataset with per-step actions and atomic episodes (data.data_dir, data.name), e.g.
    one `write_atomic_dataset` wrote or a manipulation augmentation's output.

`command_following` measures, on held-out tabletop scenes, how often the policy's action makes the
commanded move (`cast_jax.tabletop.labels.move`, the labels' own rule), as a matrix of commanded x produced
moves:

    python -m cast_jax.tasks.manip_atomic --workdir=RUN [--scenes=20] [--seed=1] [--every=3] [--out=DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cast_jax import cli
from cast_jax.data.config import DataSource, FrameConfig, TrajectoryConfig
from cast_jax.data.subtasks import LABEL_FIELDS, write_atomic_dataset
from cast_jax.errors import ConfigError
from cast_jax.models import atomic as model_lib
from cast_jax.policies import atomic as atomic_policy
from cast_jax.tabletop import gripper, labels, planner
from cast_jax.tabletop.constants import GRIPPER_THRESHOLD
from cast_jax.tabletop.demos import MAX_STEPS, demo_setup
from cast_jax.tabletop.render import Renderer
from cast_jax.tasks import pipeline_stream
from cast_jax.tasks.atomic import NORMALIZATION, AtomicBatch, AtomicTask
from cast_jax.tasks.base import Params, SumCount

TABLETOP_DATASET = "cast_atomic_tabletop"
GRIPPER_MOVES = ("close gripper", "open gripper")


def manip_pipeline_config(config: ml_collections.ConfigDict, model: model_lib.AtomicModelConfig, *, data_dir: str,
                          name: str, split: str, batch_size: int, augment: bool):
    """One source: the atomic episodes of the dataset, each step a sample of its label (horizon 1)."""
    d = config.data
    source = DataSource(name=name, data_dir=data_dir, split=split, standardize="cast_manip", branches=("atomic",),
                        label=f"{name}/atomic")
    return pipeline_stream.pipeline_config(
        config, [source], trajectory=TrajectoryConfig(horizon=model.horizon, window=model.context,
                                                      require_full_chunk=True),
        frames=FrameConfig(image_size=tuple(model.input_size), augment=augment, history_dropout=d.history_dropout),
        normalization=NORMALIZATION, batch_size=batch_size, episode_buffer=d.episode_buffer)


def move_index(command: str) -> int:
    """The command's index in `labels.MOVES`, or -1 for a subtask."""
    return labels.MOVES.index(command) if command in labels.MOVES else -1


class ManipAtomicTask(AtomicTask):
    """`AtomicTask` on per-step manipulation actions (see the module docstring)."""

    def __init__(self, config: ml_collections.ConfigDict, metadata: dict[str, Any] | None = None):
        super().__init__(config, metadata)
        m = self.model_config
        if m.horizon != 1 or m.command_encoder != "text" or m.action_dim != 7:
            raise ConfigError(f"config.model: the manipulation atomic policy takes text commands and gives one 7-D "
                              f"action (horizon 1), got command_encoder={m.command_encoder!r}, horizon={m.horizon}, "
                              f"action_dim={m.action_dim}")

    def data_dir(self) -> tuple[str, str]:
        d = self.config.data
        if d.source == "rlds":
            return super().data_dir()
        if d.source != "tabletop":
            raise ConfigError(f"config.data.source={d.source!r}: expected 'tabletop' or 'rlds'")
        from cast_jax.tabletop.dataset import write_dataset

        levels = tuple(v.strip() for v in d.levels.split(",") if v.strip())
        if not levels or any(v not in LABEL_FIELDS for v in levels):
            raise ConfigError(f"config.data.levels={d.levels!r}: a comma-separated subset of {', '.join(LABEL_FIELDS)}")
        t = d.tabletop
        spec = {"n": t.episodes, "val": t.val_episodes, "seed": t.seed, "size": t.image_size, "levels": levels}
        key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]
        root = Path(self.config.cache_dir).expanduser() / "atomic_tabletop" / key
        final = root / "atomic"
        if not final.is_dir():
            demos = root / "demos"
            if not (demos / "scenes.json").is_file():
                if demos.exists():  # an interrupted write
                    shutil.rmtree(demos)
                write_dataset(demos, t.episodes, val_episodes=t.val_episodes, seed=t.seed, image_size=t.image_size)
            scratch = root / "atomic.partial"
            if scratch.exists():
                shutil.rmtree(scratch)
            splits = ["train"] + (["val"] if t.val_episodes else [])
            sources = [DataSource(name="tabletop", data_dir=str(demos / "tfds"), split=s, standardize="bridge")
                       for s in splits]
            write_atomic_dataset(sources, str(demos / "embodied_features.json"), str(scratch), TABLETOP_DATASET,
                                 levels)
            scratch.rename(final)
        return str(final), TABLETOP_DATASET

    data_kind = "manipulation atomic data"

    def pipeline_config(self, *, data_dir: str, name: str, split: str, batch_size: int, augment: bool):
        return manip_pipeline_config(self.config, self.model_config, data_dir=data_dir, name=name, split=split,
                                     batch_size=batch_size, augment=augment)

    def _stream(self, split: str, batch_size: int, seed: int, process_index: int, process_count: int,
                train: bool):
        stream = super()._stream(split, batch_size, seed, process_index, process_count, train)
        stream.to_batch = lambda b: manip_batch(b, self.model_config)
        return stream

    def metadata(self) -> dict[str, Any]:
        return {**super().metadata(), "commands": [], "domain": "manipulation"}

    def evaluate(self, params: Params, batch: AtomicBatch, rng: jax.Array) -> dict[str, SumCount]:
        """Sampled actions vs the held-out ones: mean absolute error per dimension (metres, radians, gripper),
        the gripper command's side, and, for move commands, whether the sampled translation moves along the
        same axes in the same directions as the demonstrated one (labels.MOVE_THRESHOLD per axis)."""
        b = batch.actions.shape[0]
        keys = jax.random.split(rng, b)
        normalized = model_lib.sample_chunks(self.model_config, params, batch.image, batch.command, keys,
                                             *self.sampler(), batch.image_mask)
        norm = self.normalization()
        sampled, target = norm.unnormalize(normalized)[:, 0], norm.unnormalize(batch.actions)[:, 0]
        n = jnp.asarray(b, jnp.float32)
        error = jnp.abs(sampled - target)
        gripper_ok = ((sampled[:, 6] < GRIPPER_THRESHOLD) == (target[:, 6] < GRIPPER_THRESHOLD)).astype(jnp.float32)

        def axes(a: jax.Array) -> jax.Array:
            return jnp.where(jnp.abs(a[:, :3]) >= labels.MOVE_THRESHOLD, jnp.sign(a[:, :3]), 0.0)

        is_move = (batch.command_index >= 0).astype(jnp.float32)
        same_axes = jnp.all(axes(sampled) == axes(target), axis=-1).astype(jnp.float32) * gripper_ok
        return {"translation_error": (error[:, :3].mean(-1).sum(), n),
                "rotation_error": (error[:, 3:6].mean(-1).sum(), n), "gripper_agreement": (gripper_ok.sum(), n),
                "follows_move": ((same_axes * is_move).sum(), is_move.sum())}


def manip_batch(batch: dict[str, np.ndarray], model: model_lib.AtomicModelConfig) -> AtomicBatch:
    """A pipeline frame batch as the atomic model's batch; `command_index` is the move's index in
    `labels.MOVES`, -1 for a subtask."""
    image = batch["image"]
    if image.ndim == 4:
        image = image[:, None]
    mask = batch.get("image_mask")
    commands = [c.decode() if isinstance(c, bytes) else str(c) for c in batch["instruction"]]
    return AtomicBatch(image=image, image_mask=np.ones(image.shape[:2], bool) if mask is None else mask.astype(bool),
                       command=model_lib.encode_commands(commands, model),
                       command_index=np.asarray([move_index(c) for c in commands], np.int32),
                       actions=batch["actions"].astype(np.float32))


# --- command following on held-out tabletop scenes --------------------------------------------------------

SampleFn = Callable[[np.ndarray, np.ndarray, Sequence[str], int], np.ndarray]  # images, masks, commands, seed


@dataclasses.dataclass(frozen=True)
class CommandFollowing:
    """counts[c][m]: how often commanding c produced move m (`labels.move` of the sampled action)."""

    commands: tuple[str, ...]
    counts: dict[str, dict[str, int]]

    def trials(self, command: str) -> int:
        return sum(self.counts[command].values())

    def rate(self, command: str) -> float:
        """The share of trials of `command` whose action made that move."""
        n = self.trials(command)
        return self.counts[command].get(command, 0) / n if n else float("nan")

    @property
    def mean_rate(self) -> float:
        rates = [self.rate(c) for c in self.commands if self.trials(c)]
        return float(np.mean(rates)) if rates else float("nan")

    def to_json(self) -> dict[str, Any]:
        return {"commands": list(self.commands), "counts": self.counts,
                "rates": {c: self.rate(c) for c in self.commands}, "mean_rate": self.mean_rate}

    def table(self) -> str:
        """A markdown matrix: rows the commands, columns the produced moves (shares of the row's trials)."""
        order = {m: i for i, m in enumerate(labels.MOVES)}
        produced = sorted({m for row in self.counts.values() for m in row}, key=lambda m: order.get(m, len(order)))
        lines = ["| command | trials | follows | " + " | ".join(produced) + " |",
                 "|---|---|---|" + "---|" * len(produced)]
        for c in self.commands:
            n = self.trials(c)
            cells = [f"{self.counts[c].get(m, 0) / n:.2f}" if n else "-" for m in produced]
            lines.append(f"| {c} | {n} | {self.rate(c):.2f} | " + " | ".join(cells) + " |")
        lines.append(f"\nmean follow rate over commands: {self.mean_rate:.3f}")
        return "\n".join(lines)


def held_out_seed(seed: int, index: int) -> int:
    """Demonstration seeds no tabletop dataset split uses (their stream differs from `dataset.episode_seed`'s)."""
    return int(np.random.SeedSequence([seed, index, 97]).generate_state(1)[0])


def command_following(sample: SampleFn, *, context: int, image_size: int, commands: Sequence[str] | None = None,
                      scenes: int = 20, seed: int = 1, every: int = 3) -> CommandFollowing:
    """Every `every`-th frame of `scenes` held-out scripted demonstrations, each command sampled there.

    commands: moves of `labels.MOVES`; None = those the held-out demonstrations make themselves. A gripper
    command is tried only where it changes the gripper ("close gripper" with it open), since an action can
    make that move only there; every other command at every chosen frame. The observation is the
    demonstration's last `context` frames (masked before its start), as the policy saw them in training.
    """
    demos = []
    for index in range(scenes):
        scene, goal, start, config = demo_setup(held_out_seed(seed, index))
        renderer, state = Renderer(scene, image_size), gripper.initial_state(scene, start)
        frames, states, moves = [], [], []
        for _ in range(MAX_STEPS):
            action, phase = planner.plan(scene, state, goal, config)
            frames.append(renderer.render(state))
            states.append(state)
            moves.append(labels.move(action, state.gripper))
            if phase == "done":
                break
            state = gripper.step(scene, state, action)
        demos.append((frames, states, moves))
    if commands is None:
        made = {m for _, _, moves in demos for m in moves}
        commands = [m for m in labels.MOVES if m in made]
    unknown = [c for c in commands if c not in labels.MOVES]
    if unknown:
        raise ValueError(f"commands {unknown} are not moves; expected some of {', '.join(labels.MOVES)}")
    counts: dict[str, dict[str, int]] = {c: {} for c in commands}
    for index, (frames, states, _) in enumerate(demos):
        for t in range(0, len(frames), every):
            is_open = states[t].is_open
            asked = [c for c in commands if c not in GRIPPER_MOVES or (c == "close gripper") == is_open]
            if not asked:
                continue
            idx = np.arange(t - context + 1, t + 1)
            window = np.stack([frames[max(int(i), 0)] for i in idx])
            images = np.repeat(window[None], len(asked), axis=0)
            masks = np.repeat((idx >= 0)[None], len(asked), axis=0)
            actions = sample(images, masks, asked, int(held_out_seed(seed + 1, index * MAX_STEPS + t) >> 1))
            for command, action in zip(asked, actions, strict=True):
                move = labels.move(np.asarray(action, np.float64), states[t].gripper)
                counts[command][move] = counts[command].get(move, 0) + 1
    return CommandFollowing(tuple(commands), counts)


def policy_sampler(policy: atomic_policy.AtomicPolicy) -> SampleFn:
    """An AtomicPolicy (horizon 1) as `command_following` samples it: one action (7,) per observation."""
    return lambda images, masks, commands, seed: policy.sample(images, list(commands), seed, masks)[:, 0]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Command following of a manipulation atomic-policy run on held-out "
                                                 "tabletop scenes.")
    parser.add_argument("--workdir", required=True, help="the atomic-policy run (--config=atomic:manip)")
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--every", type=int, default=3, help="ask at every n-th frame")
    parser.add_argument("--commands", default="", help="comma-separated moves (default: those the held-out "
                                                       "demonstrations make)")
    parser.add_argument("--out", default="", help="a folder for following.json and following.md")
    args = parser.parse_args(argv)
    policy = atomic_policy.AtomicPolicy.load(args.workdir)
    if policy.config.horizon != 1 or policy.config.action_dim != 7:
        raise cli.UsageError(f"{args.workdir}: not a manipulation atomic policy (horizon {policy.config.horizon}, "
                             f"{policy.config.action_dim}-D actions)")
    commands = [c.strip() for c in args.commands.split(",") if c.strip()] or None
    unknown = [c for c in commands or () if c not in labels.MOVES]
    if unknown:
        raise cli.UsageError(f"--commands: {unknown} are not moves; expected some of {', '.join(labels.MOVES)}")
    size = policy.config.input_size
    if size[0] != size[1]:
        raise cli.UsageError(f"{args.workdir}: the tabletop renders square frames, the policy takes {size}")
    result = command_following(policy_sampler(policy), context=policy.config.context, image_size=size[0],
                               commands=commands, scenes=args.scenes, seed=args.seed, every=args.every)
    print(result.table())
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "following.json").write_text(json.dumps(result.to_json(), indent=2) + "\n")
        (out / "following.md").write_text(result.table() + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
