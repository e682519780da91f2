"""The VLM prompts of the CAST pipeline: text, response schema and version of every stage, in one place.

Stages, in pipeline order (REFERENCE section 6; the texts are ours, after the paper's appendix):
  describe        two consecutive subsampled frames (previous, current) -> one description;
  summarize       10-30 consecutive descriptions -> several 5-10 word instructions;
  filter          a window's instructions + its atomic commands -> {"best": [...], "new": [...]};
  counterfactual  the image at a decision point + commands so far + instructions + the executed
                  command -> alternatives [{"atomic_command", "instruction", "reasoning"}], each with a
                  different command, none the executed one (the schema's enum leaves it out).

Manipulation (a second set, after the paper's appendix; the data already carries its task labels, so there
is no describe/summarize/filter):
  manip_counterfactual  the image at a subtask boundary + the task instructions + the subtasks executed so
                  far + the subtask being started + the subtasks the atomic policy can execute from here
                  -> alternatives [{"task", "subtask", "reasoning"}]: a different task, each paired with
                  the subtask it starts with (an enum of the offered subtasks, the executed one left out).

A builder per stage makes the `VLMRequest` from typed inputs and a parser turns a validated answer into
typed results. Text and schema are part of every request's id, so editing either re-asks every
question; bump the stage's version with any change, so that reports and stores say which prompt
produced an answer.

`ref` (privileged context, see cast_jax.augment.vlm.base) holds what oracle backends read: describe
{"trajectory", "frames": [previous, current]}; summarize and filter {"trajectory", "start", "end"}
(inclusive pose indices of the window); counterfactual {"trajectory", "frame"}; manip_counterfactual
{"episode" (the source episode's file path), "frame"}. The builders add the typed inputs an oracle needs as
well ("instructions" for filter, "executed" for counterfactual; "executed", "instructions" and "subtasks"
for manip_counterfactual).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from cast_jax.atomic_commands import ATOMIC_COMMANDS, AtomicCommand
from cast_jax.augment.vlm.base import (
    COUNTERFACTUAL,
    DESCRIBE,
    FILTER,
    MANIP_COUNTERFACTUAL,
    SUMMARIZE,
    VLMRequest,
    thaw_json,
)


@dataclasses.dataclass(frozen=True)
class StagePrompt:
    """One stage's prompt: a str.format template, its response schema and version."""

    stage: str
    version: str
    template: str
    schema: Mapping[str, Any]


def _object(**properties: Mapping[str, Any]) -> dict[str, Any]:
    """A closed object schema whose properties are all required, in order (what strict APIs want)."""
    return {"type": "object", "properties": dict(properties), "required": list(properties),
            "additionalProperties": False}


_TEXT = {"type": "string", "minLength": 1}
_INSTRUCTIONS = {"type": "array", "items": _TEXT}

DESCRIBE_PROMPT = StagePrompt(DESCRIBE, "describe/1", """\
You are labeling data recorded by the front camera of a small wheeled robot.
The two images are consecutive frames of one drive: the first is the previous frame, the second the current one.
In 2 to 4 sentences, describe the current frame for someone who cannot see it:
- the objects (with their colours) and structures (walls, hallways, doors, furniture, paths) in view;
- where each is relative to the robot (ahead, on the left, on the right; near or far) and to each other;
- how the robot moved between the two frames (forward, turning left or right, stopped).
Describe only what is visible; do not guess where the robot is going.""", _object(description=_TEXT))

SUMMARIZE_PROMPT = StagePrompt(SUMMARIZE, "summarize/1", """\
A small wheeled robot drove a short trajectory. These are descriptions of consecutive moments of it, in order:
{descriptions}

Write 2 to 6 instructions that a person could have given the robot for exactly this drive.
Each instruction has 5 to 10 words, starts with a verb such as "move", "follow" or "turn", and names the objects
or structures the robot reached, passed or followed, in formats like these:
- move to the blue garbage bin
- move past the red chair on the left
- move to the left of the pillar
- move along the glass wall on the right
- turn left at the end of the hallway
Use only objects and motions supported by the descriptions. Left and right are the robot's.""",
    _object(instructions=_INSTRUCTIONS))

FILTER_PROMPT = StagePrompt(FILTER, "filter/1", """\
A small wheeled robot drove a trajectory. Its motion, measured by odometry, is this sequence of atomic commands,
one per short segment, in order:
{commands}

Candidate instructions for the trajectory:
{instructions}

Put in "best" every candidate that is consistent with the motion, copied exactly: for example, "move down the
hallway on the right" does not fit a drive whose commands turn left. If no candidate fits, write in "new" up to
three corrected instructions in the same style (5 to 10 words, starting with "move", "follow" or "turn") that do
fit; otherwise leave "new" empty.""", _object(best=_INSTRUCTIONS, new=_INSTRUCTIONS))

COUNTERFACTUAL_PROMPT = StagePrompt(COUNTERFACTUAL, "counterfactual/1", """\
A small wheeled robot is driving; the image is its current camera view, at a decision point.
It was following any of these instructions:
{instructions}
Its motion so far, as atomic commands in order: {commands}
At this point it executed "{executed}".

Propose instructions the robot could have followed instead, starting from exactly this point. Pair each with the
atomic command its motion starts with, a different one for each, from this list (never "{executed}"): {alternatives}.
- Propose only motions that are feasible here: nothing that drives into a wall, an object or a person.
- Each instruction has 5 to 10 words, refers to what is visible (for example "turn left toward the red door",
  "stop in front of the blue garbage bin") and must agree with its atomic command.
- Give one sentence of reasoning for each, saying what in the image makes it feasible.""",
    _object(counterfactuals={"type": "array", "maxItems": len(ATOMIC_COMMANDS) - 1, "items": _object(
        atomic_command={"type": "string", "enum": list(ATOMIC_COMMANDS)},
        instruction=_TEXT, reasoning={"type": "string"})}))

MAX_MANIP_COUNTERFACTUALS = 8

MANIP_COUNTERFACTUAL_PROMPT = StagePrompt(MANIP_COUNTERFACTUAL, "manip_counterfactual/1", """\
A robot arm is doing a tabletop task; the image is its current camera view, at the moment it starts a new
subtask. The task it was doing is any of these instructions:
{instructions}
Subtasks it has finished so far, in order: {subtasks}
It is now starting the subtask "{executed}".

Propose other tasks the arm could do instead, starting from exactly this moment and this scene: for example
picking up a different object, putting the object into or onto a different container, or, if it already holds
an object, putting that object somewhere else. For each task:
- write it as one short instruction (5 to 15 words) in the style of the original ones, naming objects and
  containers by their colour and kind as they appear in the image;
- propose only tasks that are possible here: every object and container it names is in the image, and while
  the arm holds an object, the task is about that object;
- pair it with the subtask the arm must start with to do it, from this list (never "{executed}"):
{alternatives}
- give one sentence of reasoning saying what in the image makes the task possible.
Every task must differ from the original instructions and from the other proposals.""",
    _object(counterfactuals={"type": "array", "maxItems": MAX_MANIP_COUNTERFACTUALS, "items": _object(
        task=_TEXT, subtask={"type": "string", "enum": ["<the offered subtasks>"]}, reasoning={"type": "string"})}))

PROMPTS: dict[str, StagePrompt] = {
    p.stage: p for p in (DESCRIBE_PROMPT, SUMMARIZE_PROMPT, FILTER_PROMPT, COUNTERFACTUAL_PROMPT,
                         MANIP_COUNTERFACTUAL_PROMPT)
}


@dataclasses.dataclass(frozen=True)
class FilterResult:
    """The filter stage's answer: candidates it kept (`best`) and corrected instructions (`new`)."""

    best: tuple[str, ...]
    new: tuple[str, ...]

    @property
    def kept(self) -> tuple[str, ...]:
        """best then new, without repeats: the window's hindsight labels."""
        return tuple(dict.fromkeys(self.best + self.new))


@dataclasses.dataclass(frozen=True)
class CounterfactualProposal:
    """One alternative; `index` is its position in the answer's list (where backend metadata refers to it)."""

    command: AtomicCommand
    instruction: str
    reasoning: str
    index: int


def _command(value: str | AtomicCommand) -> str:
    if value not in ATOMIC_COMMANDS:
        raise ValueError(f"{value!r} is not an atomic command; expected one of {', '.join(ATOMIC_COMMANDS)}")
    return str(value)


def _texts(values: Sequence[str], what: str) -> list[str]:
    if isinstance(values, str):
        raise TypeError(f"{what} must be a sequence of strings, not one string")
    out = [v.strip() for v in values]
    if not all(out):
        raise ValueError(f"{what} must be non-empty strings, got {list(values)!r}")
    return out


def _numbered(items: Sequence[str]) -> str:
    return "\n".join(f"{i}. {item}" for i, item in enumerate(items, 1)) if items else "(none)"


def _with(ref: Mapping[str, Any], **fields: Any) -> dict[str, Any]:
    """`ref` plus the typed inputs oracles read, refusing a conflicting value already in `ref`."""
    out = thaw_json(ref)
    for key, value in fields.items():
        if key in out and out[key] != value:
            raise ValueError(f"ref[{key!r}] = {out[key]!r} disagrees with the {key} given: {value!r}")
        out[key] = value
    return out


def _image(data: bytes, what: str) -> bytes:
    if not isinstance(data, bytes):
        raise TypeError(f"{what} must be encoded JPEG or PNG bytes, got {type(data).__name__}")
    return data


def describe_request(prev_jpeg: bytes, cur_jpeg: bytes, ref: Mapping[str, Any]) -> VLMRequest:
    """Describe the current frame (`cur_jpeg`) and the motion since the previous one (`prev_jpeg`)."""
    p = DESCRIBE_PROMPT
    return VLMRequest(p.stage, p.version, p.template,
                      (_image(prev_jpeg, "prev_jpeg"), _image(cur_jpeg, "cur_jpeg")), p.schema, ref)


def summarize_request(descriptions: Sequence[str], ref: Mapping[str, Any]) -> VLMRequest:
    """Instructions for a window of consecutive descriptions (in order)."""
    descriptions = _texts(descriptions, "descriptions")
    if not descriptions:
        raise ValueError("summarize needs at least one description")
    p = SUMMARIZE_PROMPT
    return VLMRequest(p.stage, p.version, p.template.format(descriptions=_numbered(descriptions)), (),
                      p.schema, ref)


def filter_request(instructions: Sequence[str], commands: Sequence[str | AtomicCommand],
                   ref: Mapping[str, Any]) -> VLMRequest:
    """Keep the window's `instructions` that fit its atomic `commands` (in order), or correct them."""
    instructions = _texts(instructions, "instructions")
    commands = [_command(c) for c in commands]
    if not commands:
        raise ValueError("filter needs the window's atomic commands (got none)")
    p = FILTER_PROMPT
    text = p.template.format(commands=", ".join(commands), instructions=_numbered(instructions))
    return VLMRequest(p.stage, p.version, text, (), p.schema, _with(ref, instructions=instructions))


def counterfactual_schema(executed: str | AtomicCommand) -> dict[str, Any]:
    """The counterfactual schema with `executed` left out of the command enum."""
    schema = thaw_json(COUNTERFACTUAL_PROMPT.schema)
    command = schema["properties"]["counterfactuals"]["items"]["properties"]["atomic_command"]
    command["enum"] = [c for c in ATOMIC_COMMANDS if c != _command(executed)]
    return schema


def counterfactual_request(image_jpeg: bytes, commands_so_far: Sequence[str | AtomicCommand],
                           instructions: Sequence[str], executed: str | AtomicCommand,
                           ref: Mapping[str, Any]) -> VLMRequest:
    """Alternatives to `executed` at the decision point shown by `image_jpeg`."""
    executed = _command(executed)
    commands = [_command(c) for c in commands_so_far]
    p = COUNTERFACTUAL_PROMPT
    text = p.template.format(
        instructions=_numbered(_texts(instructions, "instructions")),
        commands=", ".join(commands) if commands else "(none yet)", executed=executed,
        alternatives=", ".join(c for c in ATOMIC_COMMANDS if c != executed),
    )
    return VLMRequest(p.stage, p.version, text, (_image(image_jpeg, "image_jpeg"),),
                      counterfactual_schema(executed), _with(ref, executed=executed))


def manip_counterfactual_schema(executed: str, alternatives: Sequence[str]) -> dict[str, Any]:
    """The manipulation schema whose subtask enum is `alternatives` (in order, without repeats and without
    `executed`)."""
    offered = [a for a in dict.fromkeys(_texts(alternatives, "alternatives")) if a != executed]
    if not offered:
        raise ValueError(f"manip_counterfactual needs at least one subtask other than {executed!r} to offer")
    schema = thaw_json(MANIP_COUNTERFACTUAL_PROMPT.schema)
    schema["properties"]["counterfactuals"]["items"]["properties"]["subtask"]["enum"] = offered
    return schema


def manip_counterfactual_request(image_jpeg: bytes, instructions: Sequence[str], subtasks_so_far: Sequence[str],
                                 executed: str, alternatives: Sequence[str],
                                 ref: Mapping[str, Any]) -> VLMRequest:
    """Other tasks at the subtask boundary shown by `image_jpeg`, where the arm starts subtask `executed`;
    `alternatives` are the subtasks the answer may pair them with (the atomic policy's commands)."""
    (executed,) = _texts([executed], "executed")
    instructions = _texts(instructions, "instructions")
    if not instructions:
        raise ValueError("manip_counterfactual needs the episode's task instructions (got none)")
    done = _texts(subtasks_so_far, "subtasks_so_far")
    schema = manip_counterfactual_schema(executed, alternatives)
    offered = schema["properties"]["counterfactuals"]["items"]["properties"]["subtask"]["enum"]
    p = MANIP_COUNTERFACTUAL_PROMPT
    text = p.template.format(instructions=_numbered(instructions), subtasks=", ".join(done) if done else "(none yet)",
                             executed=executed, alternatives="\n".join(f"- {a}" for a in offered))
    return VLMRequest(p.stage, p.version, text, (_image(image_jpeg, "image_jpeg"),), schema,
                      _with(ref, executed=executed, instructions=instructions, subtasks=list(offered)))


@dataclasses.dataclass(frozen=True)
class ManipCounterfactual:
    """One alternative task; `index` is its position in the answer's list."""

    task: str
    subtask: str
    reasoning: str
    index: int


def parse_manip_counterfactual(answer: Mapping[str, Any]) -> list[ManipCounterfactual]:
    """The proposals in answer order, keeping the first of any repeated task (tasks may share a subtask:
    several tasks start by picking up the same object)."""
    out: dict[str, ManipCounterfactual] = {}
    for i, item in enumerate(answer["counterfactuals"]):
        task = item["task"].strip()
        if task not in out:
            out[task] = ManipCounterfactual(task, item["subtask"], item["reasoning"].strip(), i)
    return list(out.values())


def parse_describe(answer: Mapping[str, Any]) -> str:
    return answer["description"].strip()


def parse_summarize(answer: Mapping[str, Any]) -> list[str]:
    """The instructions in answer order (metadata of oracle backends is aligned with it)."""
    return [s.strip() for s in answer["instructions"]]


def parse_filter(answer: Mapping[str, Any]) -> FilterResult:
    return FilterResult(tuple(s.strip() for s in answer["best"]), tuple(s.strip() for s in answer["new"]))


def parse_counterfactual(answer: Mapping[str, Any]) -> list[CounterfactualProposal]:
    """The proposals in answer order, keeping the first of any repeated command (the prompt asks for one
    alternative per command; a repeat only adds a second instruction for the same action)."""
    out: dict[AtomicCommand, CounterfactualProposal] = {}
    for i, item in enumerate(answer["counterfactuals"]):
        command = AtomicCommand(item["atomic_command"])
        if command not in out:
            out[command] = CounterfactualProposal(command, item["instruction"].strip(), item["reasoning"].strip(), i)
    return list(out.values())
