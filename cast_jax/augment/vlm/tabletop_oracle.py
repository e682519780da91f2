"""The tabletop oracle: manipulation counterfactual tasks answered from the tabletop world's privileged truth.

It answers `manip_counterfactual` requests (cast_jax.augment.prompts) for the tabletop demonstrations
(`python -m cast_jax.tabletop.dataset`), reading `<root>/scenes.json` (each episode's scene and goal) and
`request.ref` ({"episode": file path, "frame", "executed", "instructions", "subtasks"}), never the prompt
or the image. At a decision point the arm holds what the executed subtask says (`labels.held_at`); the
counterfactual tasks are the other goals the scene affords from there (`goals.counterfactuals`), each
written as the tabletop's own instruction (`goals.describe`) and paired with the label of the planner's
first step towards it (`labels.first_subtask`). A goal whose subtask is the executed one or is not offered
by the request, and keeping hold of the held object, are left out. Every answer item is correct:
`meta["truth"]["counterfactuals"]` says so per item, as the navigation oracles do.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cast_jax.augment.prompts import MAX_MANIP_COUNTERFACTUALS
from cast_jax.augment.vlm.base import MANIP_COUNTERFACTUAL, VLMRequest, VLMResponse
from cast_jax.errors import InputError
from cast_jax.tabletop import goals, labels
from cast_jax.tabletop.scene import Scene, scene_from_dict

# Part of the backend's name, hence of its answer store: bump it when answers change.
TABLETOP_ORACLE_VERSION = 1
SCENES_FILE = "scenes.json"


class MissingScenesError(InputError, FileNotFoundError):
    """A data root without the tabletop's scenes.json, or an episode it does not list."""


def counterfactual_tasks(scene: Scene, goal: goals.Goal, executed: str,
                         offered: Sequence[str] | None = None) -> list[tuple[str, str, goals.Goal]]:
    """(instruction, subtask, goal) of every counterfactual task at the decision point where the arm starts
    subtask `executed` of `goal`, in `goals.counterfactuals` order; `offered`: the subtasks allowed (None: all)."""
    held, lowered = labels.held_at(scene, goal, executed), labels.lowered_at(scene, goal, executed)
    out = []
    for other in goals.counterfactuals(scene, goal, held):
        subtask = labels.first_subtask(scene, other, held, lowered)
        if subtask is None or subtask == executed or (offered is not None and subtask not in offered):
            continue
        out.append((goals.describe(scene, other), subtask, other))
    return out


class TabletopOracleBackend:
    """Exact manipulation counterfactuals from scenes.json (see the module docstring).

    Args:
        root: the tabletop dataset folder (where scenes.json is).
        max_tasks: at most this many tasks per answer (the schema's maxItems).
    """

    def __init__(self, root: str | Path, max_tasks: int = MAX_MANIP_COUNTERFACTUALS) -> None:
        self.root = Path(root)
        self.max_tasks = max_tasks
        self._episodes: dict[str, tuple[Scene, goals.Goal]] | None = None

    @property
    def name(self) -> str:
        return f"tabletop-oracle/{TABLETOP_ORACLE_VERSION}"

    def episodes(self) -> dict[str, tuple[Scene, goals.Goal]]:
        """{file path: (scene, goal)} of every episode in scenes.json (read once)."""
        if self._episodes is None:
            path = self.root / SCENES_FILE
            if not path.is_file():
                raise MissingScenesError(f"{path}: no scenes file; the tabletop oracle answers for tabletop "
                                         "demonstrations (python -m cast_jax.tabletop.dataset)")
            entries = json.loads(path.read_text())
            self._episodes = {
                file_path: (scene_from_dict(e["scene"]), goals.Goal(e["goal"]["object"], e["goal"]["vessel"]))
                for file_path, e in entries.items()}
        return self._episodes

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        return [self._respond(r) for r in requests]

    def _respond(self, request: VLMRequest) -> VLMResponse:
        if request.stage != MANIP_COUNTERFACTUAL:
            raise ValueError(f"{self.name} answers only {MANIP_COUNTERFACTUAL!r} requests, not {request.stage!r}")
        ref = request.ref
        missing = [k for k in ("episode", "executed", "instructions", "subtasks") if k not in ref]
        if missing:
            raise ValueError(f"{request.stage} request {request.id} has no ref{missing}, which the tabletop oracle "
                             "reads (see cast_jax.augment.prompts)")
        found = self.episodes().get(ref["episode"])
        if found is None:
            raise MissingScenesError(f"{self.root / SCENES_FILE}: no episode {ref['episode']!r}")
        scene, goal = found
        originals = {" ".join(t.lower().split()) for t in ref["instructions"]}
        tasks = [(text, subtask, other) for text, subtask, other
                 in counterfactual_tasks(scene, goal, ref["executed"], list(ref["subtasks"]))
                 if text not in originals][: self.max_tasks]
        holding = labels.held_at(scene, goal, ref["executed"])
        state = f"holding the {scene.item(holding).name}" if holding else "with an empty gripper"
        answer = {"counterfactuals": [
            {"task": text, "subtask": subtask,
             "reasoning": f"the arm is {state} and every item this task names is on the table."}
            for text, subtask, _ in tasks]}
        truth: dict[str, Any] = {"counterfactuals": [
            {"correct": True, "mistake": None, "source": text} for text, _, _ in tasks]}
        return VLMResponse(request.id, answer, json.dumps(answer), self.name, meta={"truth": truth})
