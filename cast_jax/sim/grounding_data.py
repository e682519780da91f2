"""A dense grounding dataset: can a model learn to tell two objects apart by colour at all?

    python -m cast_jax.sim.grounding_data --out=DIR [--worlds=2400] [--seed=0] [--image_size=64]
        [--scene=worlds|squares] [--colours=red,blue,...] [--labels=command|bearing]

writes the RLDS dataset ``DIR/tfds/sim_grounding/1.0.0`` (CAST schema, hindsight branch): single-frame episodes
from poses facing a coloured pair of same-kind objects ("the red couch" and "the green couch") with both in view,
each frame twice, once per name, labelled with the canonical chunk of the atomic command that heads for the named
object (`labeler.command_toward`). Every image thus carries both answers and only the colour word picks one: the
easiest possible data for colour grounding, far denser than any trajectory's. A model trained on it alone
(`python -m cast_jax.train --config=nav:sim --config.data.data_dir=DIR/tfds --config.data.datasets=sim_grounding
...`) and probed with `python -m cast_jax.evaluate --grounding` separates "the navigation data does not teach
grounding" from "the model does not learn it from any data". The worlds are seeded apart from the benchmark's.

`--scene=squares` takes the world away: two coloured squares on a grey background, one image per "world", named
"the <colour> couch" so the benchmark's vocabulary covers them, with the command toward the named square as seen
through the benchmark's camera (90 degree field of view). A model that fails even there fails at binding itself.
`--labels=bearing` labels every frame with the arc that heads for the named object exactly
(`labeler.bearing_chunk`) instead of the canonical motion of one of five atomic commands: a target that says where
the object is, which a model can only meet by finding it. `--colours` draws the squares from a subset of the
palette: a binding curriculum's first stage (two colours are learned long before eight, and a model that binds two
learns the rest far faster than from scratch).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cast_jax import cli
from cast_jax.data import schema
from cast_jax.errors import InputError
from cast_jax.outputs import check_fresh, staged
from cast_jax.sim.constants import CAMERA_FOV, WAYPOINT_SPACING, WORLD_KINDS
from cast_jax.sim.grounding import pair_visible
from cast_jax.sim.labeler import bearing_chunk, chunk_path, command_toward, primitive_chunk
from cast_jax.sim.layouts import generate_world
from cast_jax.sim.render import Renderer
from cast_jax.sim.world import COLOURS, SceneObject, World

DATASET = "sim_grounding"
VAL_EVERY = 10  # every 10th world is a validation world
MAX_DISTANCE = 8.0  # metres from the robot to either object of the pair
POSE_TRIES = 8  # random poses tried per pair and world
STREAM = 11  # the seed stream of these worlds, apart from the benchmark's and the generated data's
SCENES = ("worlds", "squares")
LABELS = ("command", "bearing")
SQUARE_COLOURS = ("red", "green", "blue", "yellow", "purple", "orange", "black", "white")
SQUARE_GAP = 3 / 16  # of the image width: the least horizontal distance between the two squares' left edges


class GroundingDataError(InputError, ValueError):
    """An argument that cannot make the dataset."""


def coloured_pairs(world: World) -> list[tuple[SceneObject, SceneObject]]:
    """The kinds of which the world holds exactly two objects, of different colours (tables excepted: the kitchen's
    are named by place, "the table next to the pillar")."""
    by_kind: dict[str, list[SceneObject]] = {}
    for obj in world.objects:
        by_kind.setdefault(obj.kind, []).append(obj)
    return [(objs[0], objs[1]) for kind, objs in by_kind.items()
            if kind != "table" and len(objs) == 2 and objs[0].colour != objs[1].colour]


def pair_poses(world: World, a: SceneObject, b: SceneObject, rng: np.random.Generator,
               tries: int = POSE_TRIES) -> Iterator[tuple[np.ndarray, tuple[float, float]]]:
    """Collision-free poses (x, y, yaw) near the pair, facing its midpoint give or take 0.3 rad, with both objects in
    view and seen (`grounding.pair_visible`: not behind a wall) and within MAX_DISTANCE; with the two objects'
    bearings (radians, left positive)."""
    midpoint = (a.position + b.position) / 2
    for _ in range(tries):
        xy = midpoint + rng.uniform(-MAX_DISTANCE + 1, MAX_DISTANCE - 1, 2)
        d = midpoint - xy
        pose = np.array([*xy, np.arctan2(d[1], d[0]) + rng.uniform(-0.3, 0.3)])
        if world.clearance(pose[None, :2])[0] < 0.4:
            continue
        if max(np.linalg.norm(o.position - xy) for o in (a, b)) > MAX_DISTANCE:
            continue
        angles = pair_visible(world, pose, a, b)  # after the cheap checks: it casts rays at every object
        if angles is not None:
            yield pose, angles


def label_chunk(angle: float, labels: str) -> np.ndarray:
    """[H, 2] the chunk toward something at `angle` (radians, left positive): "command", the canonical motion of
    the atomic command toward it (five motions); "bearing", the arc that heads for it exactly."""
    if labels == "bearing":
        return bearing_chunk(angle)
    if labels == "command":
        return primitive_chunk(command_toward(angle))
    raise GroundingDataError(f"labels must be one of {', '.join(LABELS)}, got {labels!r}")


def labelled_frame(episode_id: str, image: bytes, pose: np.ndarray, instruction: str, angle: float,
                   labels: str = "command") -> schema.Episode:
    """One encoded frame at pose (x, y, yaw) with `instruction` and, as its future, the path of
    `label_chunk(angle, labels)`."""
    path = chunk_path(pose, label_chunk(angle, labels), WAYPOINT_SPACING)
    yaws = schema.headings(np.vstack([pose[:2], path]), pose[2], 1e-3 * WAYPOINT_SPACING)[1:]
    return schema.hindsight_episode(episode_id, DATASET, [image], pose[None, :2], pose[None, 2], [instruction],
                                    WAYPOINT_SPACING, future_positions=path, future_yaws=yaws)


def world_episodes(index: int, seed: int, image_size: int, labels: str = "command") -> list[schema.Episode]:
    """The episodes of world `index` (kinds in turn): two per pose, one per name of its pair."""
    kind = WORLD_KINDS[index % len(WORLD_KINDS)]
    world_seed = int(np.random.SeedSequence([seed, index, STREAM]).generate_state(1)[0])
    world = generate_world(kind, world_seed)
    rng = np.random.default_rng(world_seed)
    renderer, out = Renderer(world, image_size), []
    for a, b in coloured_pairs(world):
        for pose, angles in pair_poses(world, a, b, rng):
            image = schema.encode_image(renderer.render(pose))
            for obj, angle in zip((a, b), angles, strict=True):
                out.append(labelled_frame(f"{kind}/{index}/{len(out)}", image, pose,
                                          f"move to the {obj.colour} {obj.kind}", angle, labels))
    return out


def squares_episodes(index: int, seed: int, image_size: int,
                     palette: tuple[str, ...] = SQUARE_COLOURS, labels: str = "command") -> list[schema.Episode]:
    """The two episodes of squares image `index`: two squares (1/8 of the image wide) of two of `palette`'s colours
    at one height, left edges at least SQUARE_GAP apart, each named once; the robot at the origin facing +x."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, STREAM, 1]))
    n, side = image_size, max(1, image_size // 8)
    image = np.full((n, n, 3), 128, np.uint8)
    colours = [palette[i] for i in rng.choice(len(palette), 2, replace=False)]
    while True:
        lefts = rng.integers(0, n - side + 1, 2)
        if abs(int(lefts[0]) - int(lefts[1])) >= SQUARE_GAP * n:
            break
    top = int(rng.integers(n // 4, 3 * n // 4 - side + 1))
    pose, out = np.zeros(3), []
    for colour, left in zip(colours, lefts, strict=True):
        image[top:top + side, left:left + side] = COLOURS[colour]
    encoded = schema.encode_image(image)
    focal = (n / 2) / np.tan(CAMERA_FOV / 2)
    for colour, left in zip(colours, lefts, strict=True):
        angle = float(np.arctan((n / 2 - (left + side / 2)) / focal))  # left of the image centre is positive
        out.append(labelled_frame(f"squares/{index}/{len(out)}", encoded, pose, f"move to the {colour} couch", angle,
                                  labels))
    return out


def write(out: str | Path, worlds: int, seed: int = 0, image_size: int = 64, scene: str = "worlds",
          colours: tuple[str, ...] | None = None, labels: str = "command") -> dict[str, int]:
    """Writes `out/tfds/sim_grounding/1.0.0` from `worlds` seeded worlds (or squares images, their colours drawn
    from `colours`, all of SQUARE_COLOURS by default); returns the episode count per split."""
    problems = [f"{name} must be >= {low}, got {value}" for name, value, low in
                (("worlds", worlds, VAL_EVERY + 1), ("seed", seed, 0), ("image_size", image_size, 8)) if value < low]
    if scene not in SCENES:
        problems.append(f"scene must be one of {', '.join(SCENES)}, got {scene!r}")
    if labels not in LABELS:
        problems.append(f"labels must be one of {', '.join(LABELS)}, got {labels!r}")
    if colours is not None:
        unknown = [c for c in colours if c not in SQUARE_COLOURS]
        if scene != "squares":
            problems.append("colours applies to scene 'squares' only (the worlds' objects have their own colours)")
        elif unknown or len(set(colours)) < 2:
            problems.append(f"colours must be two or more distinct names from {', '.join(SQUARE_COLOURS)}, "
                            f"got {', '.join(colours) or 'none'}")
    if problems:
        raise GroundingDataError("; ".join(problems))
    label = f"--out={out}"
    check_fresh(out, label)  # before the minutes of rendering
    splits: dict[str, list[schema.Episode]] = {"train": [], "val": []}
    palette = tuple(dict.fromkeys(colours or SQUARE_COLOURS))
    for index in tqdm(range(worlds), desc=f"grounding {scene}", unit="image" if scene == "squares" else "world"):
        episodes = (squares_episodes(index, seed, image_size, palette, labels) if scene == "squares"
                    else world_episodes(index, seed, image_size, labels))
        splits["val" if index % VAL_EVERY == 0 else "train"] += episodes
    with staged(out, label) as scratch:
        schema.write_episodes(scratch / "tfds", DATASET, splits,
                              description="Single frames facing coloured pairs, each labelled once per name"
                                          + (" (coloured squares on grey)." if scene == "squares" else "."))
    return {split: len(eps) for split, eps in splits.items()}


def main(argv: list[str] | None = None) -> dict[str, int]:
    parser = argparse.ArgumentParser(prog="python -m cast_jax.sim.grounding_data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="a new (or empty) folder")
    parser.add_argument("--worlds", type=int, default=2400, help="worlds (with --scene=squares: images)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image_size", type=int, default=64)
    parser.add_argument("--scene", default="worlds", choices=SCENES,
                        help="worlds: poses facing coloured pairs; squares: two coloured squares on grey")
    parser.add_argument("--colours", default=None, help="squares only: the colours to draw from, comma-separated "
                                                         f"(default: {','.join(SQUARE_COLOURS)})")
    parser.add_argument("--labels", default="command", choices=LABELS,
                        help="command: the atomic command's canonical motion toward the named object; "
                             "bearing: the arc that heads for it exactly")
    args = parser.parse_args(argv)
    colours = None if args.colours is None else tuple(c.strip() for c in args.colours.split(",") if c.strip())
    counts = write(args.out, args.worlds, args.seed, args.image_size, args.scene, colours, args.labels)
    print(f"{DATASET}: {counts['train']} train and {counts['val']} val episodes in {Path(args.out) / 'tfds'}")
    return counts


if __name__ == "__main__":
    sys.exit(cli.run(main))
