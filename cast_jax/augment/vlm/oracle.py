"""Oracle VLM backends: every stage answered from the trajectory's scene (cast_jax.sim), exactly or with
controlled, realistic mistakes.

They read `request.ref` (keys in cast_jax.augment.prompts) and never the prompt or the images. A
trajectory is loaded with `OracleLabeler`, which reads `traj_data.pkl` with pickle: only point them at
generated folders you trust.

What "correct" means, per answer item:
  * a hindsight instruction (summarize, filter) is correct iff it is in `OracleLabeler.hindsight(start, end)`
    of its window;
  * a counterfactual pair is correct iff (command, instruction) is one of the labeler's counterfactuals at
    the frame, the executed command being the one in the request (the pipeline's decomposition defines it,
    not the labeler's own reading of the odometry).
Each response records this in `meta["truth"][field]`: one {"correct", "mistake", "source"} per item of
`answer[field]`, in order ("mistake" is a kind from cast_jax.augment.vlm.mistakes or None, "source" the
true instruction the item was made from); `label_correctness` reads it.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cast_jax.atomic_commands import ATOMIC_COMMANDS, AtomicCommand
from cast_jax.augment.vlm import mistakes
from cast_jax.augment.vlm.base import COUNTERFACTUAL, DESCRIBE, FILTER, SUMMARIZE, VLMRequest, VLMResponse
from cast_jax.sim.labeler import Counterfactual, OracleLabeler

# Part of the backends' names, hence of their answer stores: bump it when answers change.
ORACLE_VERSION = 3


class _AllFeasibleLabeler(OracleLabeler):
    """An OracleLabeler whose `counterfactuals(frame)` lists every collision-free command.

    OracleLabeler leaves out whatever `executed_command` returns; the executed command here is the one
    in the request, which the backend removes itself, so the labeler is told of none.
    """

    def executed_command(self, frame: int) -> None:
        return None


@dataclasses.dataclass
class _Trajectory:
    """A loaded trajectory with memoized labels (many requests ask about the same windows and frames)."""

    labeler: _AllFeasibleLabeler
    _hindsight: dict[tuple[int, int], tuple[str, ...]] = dataclasses.field(default_factory=dict)
    _feasible: dict[int, tuple[Counterfactual, ...]] = dataclasses.field(default_factory=dict)

    def hindsight(self, start: int, end: int) -> tuple[str, ...]:
        if (start, end) not in self._hindsight:
            self._hindsight[start, end] = tuple(dict.fromkeys(self.labeler.hindsight(start, end)))
        return self._hindsight[start, end]

    def feasible(self, frame: int) -> tuple[Counterfactual, ...]:
        if frame not in self._feasible:
            self._feasible[frame] = tuple(self.labeler.counterfactuals(frame))
        return self._feasible[frame]


@dataclasses.dataclass(frozen=True)
class _Item:
    text: str
    source: str
    mistake: str | None = None

    def record(self) -> dict[str, Any]:
        return {"correct": self.mistake is None, "mistake": self.mistake, "source": self.source}


def _ref(request: VLMRequest, key: str) -> Any:
    try:
        return request.ref[key]
    except KeyError:
        raise ValueError(f"{request.stage} request {request.id} has no ref[{key!r}], which oracle backends "
                         "read (see cast_jax.augment.prompts)") from None


def _seeded(*parts: object) -> np.random.Generator:
    """A generator determined by `parts` alone (so answers do not depend on order or batching)."""
    digest = hashlib.sha256("\0".join(map(str, parts)).encode()).hexdigest()
    return np.random.default_rng(int(digest, 16))


def _where(bearing: float) -> str:
    if abs(bearing) < 0.3:
        return "ahead"
    return "on the left" if bearing > 0 else "on the right"


class OracleBackend:
    """Exact answers from privileged scene knowledge (see the module docstring).

    describe: the current frame's sightings (scene.json) and the motion between the two frames;
    summarize: the window's hindsight instructions; filter: the given instructions that are true as
    best, or, when none is, the true ones as new; counterfactual: the labeler's feasible alternatives
    at the frame, without the executed command given in the request.

    Args:
        root: folder that relative `ref["trajectory"]` paths are read from (default: the working directory).
        max_cached_trajectories: loaded trajectories kept in memory (least recently used go first).
    """

    # Every label correct; NoisyOracleBackend sets its own.
    accuracy_hindsight: float = 1.0
    accuracy_counterfactual: float = 1.0
    seed: int = 0

    def __init__(self, root: str | Path | None = None, max_cached_trajectories: int = 64) -> None:
        if max_cached_trajectories < 1:
            raise ValueError(f"max_cached_trajectories must be >= 1, got {max_cached_trajectories}")
        self.root = Path(root) if root is not None else None
        self.max_cached_trajectories = max_cached_trajectories
        self._trajectories: collections.OrderedDict[Path, _Trajectory] = collections.OrderedDict()
        self._stages: dict[str, Callable[[VLMRequest, np.random.Generator], tuple[dict[str, Any], dict]]] = {
            DESCRIBE: self._describe, SUMMARIZE: self._summarize, FILTER: self._filter,
            COUNTERFACTUAL: self._counterfactual,
        }

    @property
    def name(self) -> str:
        return f"oracle/{ORACLE_VERSION}"

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        return [self._respond(r) for r in requests]

    def _respond(self, request: VLMRequest) -> VLMResponse:
        stage = self._stages.get(request.stage)
        if stage is None:
            raise ValueError(f"{self.name} cannot answer stage {request.stage!r}; it knows {sorted(self._stages)}")
        answer, truth = stage(request, _seeded("answer", self.seed, request.id))
        return VLMResponse(request.id, answer, json.dumps(answer), self.name, meta={"truth": truth} if truth else {})

    def true_hindsight(self, trajectory: str, start: int, end: int) -> tuple[str, ...]:
        """The correct hindsight instructions of a window (for scoring another backend's labels)."""
        return self._load(trajectory).hindsight(start, end)

    def true_counterfactuals(self, trajectory: str, frame: int, executed: str) -> list[tuple[str, str]]:
        """The correct (command, instruction) alternatives at a decision point, without `executed`."""
        return [(cf.command.value, cf.instruction) for cf in self._load(trajectory).feasible(frame)
                if cf.command != executed]

    def _trajectory(self, request: VLMRequest) -> _Trajectory:
        return self._load(_ref(request, "trajectory"))

    def _load(self, trajectory: str) -> _Trajectory:
        path = Path(trajectory)
        if self.root is not None and not path.is_absolute():
            path = self.root / path
        trajectory = self._trajectories.get(path)
        if trajectory is None:
            trajectory = self._trajectories[path] = _Trajectory(_AllFeasibleLabeler.from_dir(path))
            if len(self._trajectories) > self.max_cached_trajectories:
                self._trajectories.popitem(last=False)
        self._trajectories.move_to_end(path)
        return trajectory

    # -- describe ------------------------------------------------------------------------------

    def _describe(self, request: VLMRequest, rng: np.random.Generator) -> tuple[dict[str, Any], dict]:
        labeler = self._trajectory(request).labeler
        frames = _ref(request, "frames")
        n = len(labeler.yaws)
        if len(frames) != 2 or not all(isinstance(f, int) and 0 <= f < n for f in frames):
            raise ValueError(f"describe request {request.id}: ref['frames'] must be [previous, current] frame "
                             f"indices in [0, {n}), got {list(frames)}")
        prev, cur = frames
        travel = float(np.linalg.norm(labeler.positions[cur] - labeler.positions[prev]))
        turn = math.remainder(labeler.yaws[cur] - labeler.yaws[prev], math.tau)
        if abs(turn) > 0.35:
            motion = f"turned {'left' if turn > 0 else 'right'}"
        elif travel < 0.1:
            motion = "stood still"
        elif abs(turn) > 0.1:
            motion = f"moved forward, veering {'left' if turn > 0 else 'right'}"
        else:
            motion = "moved forward"
        seen = [
            f"the {labeler.world.object(s.id).name} {_where(s.bearing)}, "
            + ("close" if s.distance < 1.0 else f"about {round(s.distance)} m away")
            for s in labeler.scene.frames[cur][:5]
        ]
        view = f"In view: {'; '.join(seen)}." if seen else "No objects are in view."
        return {"description": f"The robot {motion}. {view}"}, {}

    # -- hindsight -----------------------------------------------------------------------------

    def _window(self, request: VLMRequest) -> tuple[_Trajectory, int, int, tuple[str, ...]]:
        trajectory = self._trajectory(request)
        start, end = int(_ref(request, "start")), int(_ref(request, "end"))
        return trajectory, start, end, trajectory.hindsight(start, end)

    def _hindsight_item(self, request: VLMRequest, trajectory: _Trajectory, true: str, truth: tuple[str, ...],
                        correct: bool, used: set[str]) -> _Item:
        """`true`, or a wrong variant of it. Which variant depends on the window and the instruction only,
        so summarize and filter make the same mistake and filter can wrongly accept summarize's."""
        if correct:
            return _Item(true, true)
        window = (_ref(request, "trajectory"), _ref(request, "start"), _ref(request, "end"))
        rng = _seeded("mistake", self.seed, *window, true)
        world = trajectory.labeler.world

        def acceptable(text: str) -> bool:
            return text not in truth and text not in used

        choice = (mistakes.pick(mistakes.phrase_mistakes(true, world), rng, acceptable)
                  or mistakes.pick({"motion": mistakes.MOTIONS}, rng, acceptable))
        if choice is None:  # MOTIONS has four phrases and a window's truth holds at most two of them
            raise RuntimeError(f"no wrong variant of {true!r} left in request {request.id}")
        kind, text = choice
        return _Item(text, true, kind)

    def _summarize(self, request: VLMRequest, rng: np.random.Generator) -> tuple[dict[str, Any], dict]:
        trajectory, _, _, truth = self._window(request)
        used: set[str] = set()
        items = []
        for true, correct in zip(truth, rng.random(len(truth)) < self.accuracy_hindsight, strict=True):
            items.append(self._hindsight_item(request, trajectory, true, truth, bool(correct), used))
            used.add(items[-1].text)
        return {"instructions": [i.text for i in items]}, {"instructions": [i.record() for i in items]}

    def _filter(self, request: VLMRequest, rng: np.random.Generator) -> tuple[dict[str, Any], dict]:
        trajectory, _, _, truth = self._window(request)
        given = list(_ref(request, "instructions"))
        kept = [g for g in dict.fromkeys(given) if g in truth] or list(truth)
        used: set[str] = set()
        best, new = [], []
        for true, correct in zip(kept, rng.random(len(kept)) < self.accuracy_hindsight, strict=True):
            item = self._hindsight_item(request, trajectory, true, truth, bool(correct), used)
            used.add(item.text)
            (best if item.text in given else new).append(item)
        return ({"best": [i.text for i in best], "new": [i.text for i in new]},
                {"best": [i.record() for i in best], "new": [i.record() for i in new]})

    # -- counterfactual ------------------------------------------------------------------------

    def _counterfactual(self, request: VLMRequest, rng: np.random.Generator) -> tuple[dict[str, Any], dict]:
        trajectory = self._trajectory(request)
        frame, executed = int(_ref(request, "frame")), AtomicCommand(_ref(request, "executed"))
        feasible = trajectory.feasible(frame)
        truth = [cf for cf in feasible if cf.command != executed]
        pairs = {(cf.command, cf.instruction) for cf in truth}
        draws = rng.random(len(truth)) < self.accuracy_counterfactual
        used = {cf.instruction for cf, correct in zip(truth, draws, strict=True) if correct}
        in_view = {s.id for s in trajectory.labeler.scene.frames[frame]}
        world = trajectory.labeler.world
        items: list[tuple[AtomicCommand, _Item]] = []
        for cf, correct in zip(truth, draws, strict=True):
            if correct:
                items.append((cf.command, _Item(cf.instruction, cf.instruction)))
                continue

            def acceptable(text: str, command: AtomicCommand = cf.command) -> bool:
                return (command, text) not in pairs and text not in used

            candidates = mistakes.phrase_mistakes(cf.instruction, world, exclude_objects=in_view)
            candidates["command"] = [o.instruction for o in feasible if o.command != cf.command]
            fallback = {"command": [c for c in ATOMIC_COMMANDS if c != cf.command]}
            choice = mistakes.pick(candidates, rng, acceptable) or mistakes.pick(fallback, rng, acceptable)
            if choice is None:  # five other command names, at most four of them used
                raise RuntimeError(f"no wrong variant of {cf.instruction!r} left in request {request.id}")
            kind, text = choice
            used.add(text)
            items.append((cf.command, _Item(text, cf.instruction, kind)))
        answer = {"counterfactuals": [
            {"atomic_command": command.value, "instruction": item.text,
             "reasoning": f"'{command.value}' is collision-free from this pose; the robot executed '{executed.value}'."}
            for command, item in items
        ]}
        return answer, {"counterfactuals": [item.record() for _, item in items]}


class NoisyOracleBackend(OracleBackend):
    """The oracle with controlled label accuracy and realistic mistakes (cast_jax.augment.vlm.mistakes).

    Where the knobs apply (each draw independent, seeded by `seed` and the request id, so a request gets
    the same answer whatever the order or batching):
      * accuracy_hindsight: each instruction the filter stage keeps (best + new) is correct with this
        probability, whatever summarize produced. Filter keeps as many instructions as the exact oracle
        would (the true ones it was given, else all true ones); each is the true one or a wrong variant
        of it (colour, object, side, or else motion). summarize has the same per-instruction accuracy
        and makes the same mistake as filter for the same window and instruction, so a wrong candidate
        that filter wrongly keeps lands in best, as with a real VLM.
      * accuracy_counterfactual: each counterfactual pair is correct with this probability. A wrong pair
        keeps its command (feasible, distinct from the others, never the executed one) and gets a wrong
        instruction: the instruction of another feasible command (command), or a colour, object or
        side mistake.
      * describe is exact (the oracles' summarize reads the scene, not the descriptions).
    """

    def __init__(self, accuracy_hindsight: float = 0.6, accuracy_counterfactual: float = 0.7, seed: int = 0,
                 root: str | Path | None = None, max_cached_trajectories: int = 64) -> None:
        for label, value in (("accuracy_hindsight", accuracy_hindsight),
                             ("accuracy_counterfactual", accuracy_counterfactual)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{label} must be in [0, 1], got {value}")
        super().__init__(root, max_cached_trajectories)
        self.accuracy_hindsight = float(accuracy_hindsight)
        self.accuracy_counterfactual = float(accuracy_counterfactual)
        self.seed = int(seed)

    @property
    def name(self) -> str:
        return (f"noisy-oracle/{ORACLE_VERSION}(hindsight={self.accuracy_hindsight:g},"
                f"counterfactual={self.accuracy_counterfactual:g},seed={self.seed})")


def label_correctness(response: VLMResponse, field: str) -> list[bool] | None:
    """Per item of `response.answer[field]`, whether it is correct; None for a backend that does not know."""
    truth = response.meta.get("truth", {})
    return [item["correct"] for item in truth[field]] if field in truth else None
