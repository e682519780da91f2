"""What the experiment compares: trained arms (a nav config on one augmentation's dataset) and baselines.

Every trained arm of a seed trains the same model for the same steps, batch and seed; arms differ only in the
dataset they read (`augmentation`) and its branch mixture (`branch_weights`). Baselines are evaluated as they
are, without training.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence

from cast_jax.cli import UsageError

HINDSIGHT = {"hindsight": 1.0, "counterfactual": 0.0, "atomic": 0.0}
NO_ATOMIC = {"hindsight": 1.0, "counterfactual": 1.0, "atomic": 0.0}
CAST = {"hindsight": 1.0, "counterfactual": 1.0, "atomic": 0.25}  # configs/nav.py CAST_MIXTURE


@dataclasses.dataclass(frozen=True)
class Augmentation:
    """One augmentation run per seed: the folder `<seed dir>/<folder>` and how its config differs from
    configs/augment.py's scale variant (oracle backend, atomic-policy actions)."""

    name: str
    folder: str
    overrides: tuple[tuple[str, object], ...] = ()


ORACLE = Augmentation("oracle", "augmented")
NOISY = Augmentation("noisy_oracle_60_70", "augmented_acc60_70", (
    ("vlm.backend", "noisy_oracle"), ("vlm.accuracy_hindsight", 0.6), ("vlm.accuracy_counterfactual", 0.7)))
PLANNER = Augmentation("planner_actions", "augmented_planner", (("counterfactual_actions", "planner"),))


@dataclasses.dataclass(frozen=True)
class Arm:
    name: str
    description: str
    branch_weights: dict[str, float] | None = None  # None: a baseline, not trained
    augmentation: Augmentation = ORACLE
    # The augmentation report's information-bound entry that describes this arm's training data ("" for none), and
    # a note.
    information: str = "after"
    information_note: str = ""
    # baselines: a cast_jax.sim.policies.BUILTIN_POLICIES name, or "hierarchical" (the manipulation experiment's:
    # a cast_jax.tabletop.policies.BUILTIN_POLICIES name)
    baseline: str = ""
    # True: trains on the privileged planner's demonstrations of the benchmark's tasks (cast_jax.sim.demonstrations)
    # instead of an augmentation's dataset
    demonstrations: bool = False

    @property
    def trained(self) -> bool:
        return self.branch_weights is not None


ARMS: dict[str, Arm] = {a.name: a for a in (
    Arm("standard", "Standard VLA: hindsight labels only", HINDSIGHT, information="before"),
    Arm("cast", "CounterfactualVLA (CAST): hindsight + counterfactual + atomic", CAST),
    Arm("cast_acc60_70", "CAST with a noisy VLM: 60% correct hindsight, 70% correct counterfactual labels", CAST,
        NOISY),
    Arm("cast_no_atomic", "CAST without the atomic-command episodes", NO_ATOMIC,
        information_note="includes the atomic episodes this arm leaves out"),
    Arm("cast_planner_actions", "CAST with counterfactual actions from the privileged planner", CAST, PLANNER),
    Arm("planner_demos", "the same VLA trained on the planner's demonstrations of the benchmark's own tasks (what "
        "this model and compute can reach with perfect, matched data)", HINDSIGHT, demonstrations=True,
        information=""),
    Arm("oracle", "privileged planner (upper bound)", baseline="oracle"),
    Arm("forward", "drives straight ahead", baseline="forward"),
    Arm("random", "random arcs", baseline="random"),
    Arm("hierarchical", "atomic policy + privileged command chooser", baseline="hierarchical"),
)}
DEFAULT = ("standard", "cast", "oracle", "forward", "random", "hierarchical")
ABLATIONS = ("cast_acc60_70", "cast_no_atomic", "cast_planner_actions", "planner_demos")


def parse_arms(text: str, registry: Mapping[str, Arm] | None = None, default: Sequence[str] = DEFAULT,
               ablations: Sequence[str] = ABLATIONS) -> tuple[str, ...]:
    """--arms: comma-separated names, "default", or "all" (default + ablations); in registry order (ARMS and
    its default and ablations unless another experiment passes its own)."""
    registry = ARMS if registry is None else registry
    chosen: set[str] = set()
    for name in (n.strip() for n in text.split(",")):
        if name == "all":
            chosen |= {*default, *ablations}
        elif name == "default":
            chosen |= set(default)
        elif name in registry:
            chosen.add(name)
        else:
            raise UsageError(f"--arms: unknown arm {name!r}; expected comma-separated names of "
                             f"{', '.join(registry)}, or default, or all")
    if not chosen:
        raise UsageError("--arms: no arms given")
    return tuple(a for a in registry if a in chosen)


def augmentations(arms: Iterable[str]) -> list[Augmentation]:
    """The augmentation runs the trained arms need, each once, in a fixed order."""
    found: list[Augmentation] = []
    for name in arms:
        arm = ARMS[name]
        if arm.trained and not arm.demonstrations and arm.augmentation not in found:
            found.append(arm.augmentation)
    return found


def ordered(names: Sequence[str]) -> list[str]:
    return [a for a in ARMS if a in names]
