"""VLM requests (identity), the schema subset, prompts (builders, parsers) and the validating/budget wrappers."""

from __future__ import annotations

import dataclasses
import pickle
from collections.abc import Sequence
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cast_jax.atomic_commands import ATOMIC_COMMANDS, AtomicCommand
from cast_jax.augment import prompts
from cast_jax.augment.vlm import (
    STAGES,
    AnswerError,
    BackendError,
    BudgetBackend,
    BudgetExceeded,
    SchemaViolation,
    ValidatingBackend,
    VLMBackend,
    VLMRequest,
    VLMResponse,
    image_mime_type,
    validate,
)

JPEG = b"\xff\xd8\xff\xe0" + bytes(range(40))
PNG = b"\x89PNG\r\n\x1a\n" + bytes(40)
SCHEMAS = [
    {"type": "object", "properties": {"a": {"type": "string"}}, "required": ["a"]},
    {"type": "array", "items": {"type": "integer"}, "maxItems": 3},
    {"type": "string", "enum": ["x", "y"]},
]

json_scalars = st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False,
                                                                                     allow_infinity=False) | st.text()
json_values = st.recursive(json_scalars, lambda inner: st.lists(inner, max_size=3)
                           | st.dictionaries(st.text(max_size=5), inner, max_size=3), max_leaves=8)
images = st.lists(st.binary(max_size=30).map(lambda b: JPEG[:4] + b) | st.binary(max_size=30).map(lambda b: PNG + b),
                  max_size=3)
fields = st.fixed_dictionaries({
    "stage": st.sampled_from([*STAGES, "other_stage"]), "prompt_version": st.text(max_size=8),
    "prompt": st.text(max_size=40), "images": images, "schema": st.sampled_from(SCHEMAS),
    "ref": st.dictionaries(st.text(max_size=6), json_values, max_size=4),
})


def request(**kw: Any) -> VLMRequest:
    return VLMRequest(**{"stage": "describe", "prompt_version": "v", "prompt": "p", "images": (JPEG,),
                         "schema": SCHEMAS[0], "ref": {}, **kw})


def reversed_keys(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: reversed_keys(value[k]) for k in reversed(list(value))}
    return value


@settings(max_examples=150, deadline=None)
@given(fields, st.data())
def test_request_id_is_stable_and_changes_with_every_field(kw: dict[str, Any], data: st.DataObject) -> None:
    req = VLMRequest(**kw)
    same = VLMRequest(**{**kw, "images": list(kw["images"]), "ref": reversed_keys(kw["ref"])})
    assert req.id == same.id and req == same and hash(req) == hash(same)
    assert len(req.id) == 64 and int(req.id, 16) >= 0
    assert pickle.loads(pickle.dumps(req)).id == req.id
    changed = {
        "stage": data.draw(st.sampled_from([*STAGES, "other_stage"]).filter(lambda s: s != kw["stage"])),
        "prompt_version": kw["prompt_version"] + "'",
        "prompt": kw["prompt"] + " ",
        "images": [*kw["images"], JPEG] if not kw["images"] else [kw["images"][0] + b"\0", *kw["images"][1:]],
        "schema": {**kw["schema"], "description": "changed"},
        "ref": {**kw["ref"], "\0longer": data.draw(json_values)},  # keys drawn are at most 6 long
    }
    for name, value in changed.items():
        assert VLMRequest(**{**kw, name: value}).id != req.id, name


def test_request_is_read_only_and_owns_its_data() -> None:
    ref = {"frames": [3, 6]}
    req = request(ref=ref)
    ref["frames"].append(9)
    assert list(req.ref["frames"]) == [3, 6]
    with pytest.raises(TypeError):
        req.ref["frames"] = [1]  # type: ignore[index]
    with pytest.raises(dataclasses.FrozenInstanceError):
        req.prompt = "other"  # type: ignore[misc]
    assert request(ref={"frames": (3, 6)}).id == req.id  # a tuple and a list are the same JSON


def test_request_rejects_what_it_cannot_identify() -> None:
    with pytest.raises(ValueError, match="stage"):
        request(stage="Bad Stage")
    with pytest.raises(ValueError, match="neither JPEG nor PNG"):
        request(images=(b"GIF89a...",))
    with pytest.raises(TypeError, match=r"\$.x: set"):
        request(ref={"x": {1}})
    with pytest.raises(TypeError, match="not a JSON number"):
        request(ref={"x": float("nan")})
    with pytest.raises(ValueError, match="unsupported keywords"):
        request(schema={"type": "string", "pattern": "^a"})
    assert image_mime_type(JPEG) == "image/jpeg" and image_mime_type(PNG) == "image/png"


def test_validate_subset() -> None:
    integer = {"type": "integer"}
    validate(3, integer)
    validate(3.0, integer)
    for bad, schema in [(True, integer), (3.5, integer), (float("nan"), {"type": "number"}), ("1", integer),
                        ({"a": 1, "b": 2}, {"type": "object", "additionalProperties": False,
                                            "properties": {"a": {}}}),
                        ([1, 2, 3, 4], SCHEMAS[1]), ([], {"type": "array", "minItems": 1}),
                        ("", {"type": "string", "minLength": 1}), ("z", SCHEMAS[2])]:
        with pytest.raises(SchemaViolation):
            validate(bad, schema)
    with pytest.raises(SchemaViolation) as e:
        validate({"a": [1, "x"]}, {"type": "object", "properties": {"a": SCHEMAS[1]}})
    assert e.value.path == "$.a[1]"


# -- prompts -------------------------------------------------------------------------------------


REF = {"trajectory": "sim_office/s0_00000", "start": 0, "end": 24}


def all_requests() -> list[VLMRequest]:
    return [
        prompts.describe_request(JPEG, PNG, {"trajectory": "t", "frames": [0, 3]}),
        prompts.summarize_request(["a corridor ahead", "a red chair on the left"], REF),
        prompts.filter_request(["move past the red chair"], ["go forward", AtomicCommand.TURN_LEFT], REF),
        prompts.counterfactual_request(JPEG, ["go forward"], ["move past the red chair"], "turn left",
                                       {"trajectory": "t", "frame": 9}),
    ]


def test_builders_fill_prompts_and_ref() -> None:
    describe, summarize, filt, cf = all_requests()
    assert [r.stage for r in all_requests()] == list(STAGES)
    assert describe.images == (JPEG, PNG) and describe.prompt_version == prompts.DESCRIBE_PROMPT.version
    assert "1. a corridor ahead\n2. a red chair on the left" in summarize.prompt
    assert "go forward, turn left" in filt.prompt and list(filt.ref["instructions"]) == ["move past the red chair"]
    assert cf.ref["executed"] == "turn left" and 'executed "turn left"' in cf.prompt
    assert "{" not in "".join(r.prompt for r in all_requests())  # every placeholder filled
    enum = cf.schema["properties"]["counterfactuals"]["items"]["properties"]["atomic_command"]["enum"]
    assert list(enum) == [c for c in ATOMIC_COMMANDS if c != "turn left"]


def test_builders_reject_bad_inputs() -> None:
    with pytest.raises(ValueError, match="not an atomic command"):
        prompts.filter_request(["x"], ["go backward"], REF)
    with pytest.raises(ValueError, match="disagrees"):
        prompts.counterfactual_request(JPEG, [], [], "stop", {"executed": "turn left"})
    with pytest.raises(TypeError, match="one string"):
        prompts.summarize_request("one description", REF)
    with pytest.raises(ValueError, match="non-empty"):
        prompts.filter_request(["  "], ["stop"], REF)
    with pytest.raises(TypeError, match="bytes"):
        prompts.describe_request("0.jpg", JPEG, {})  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["DESCRIBE_PROMPT", "SUMMARIZE_PROMPT", "FILTER_PROMPT", "COUNTERFACTUAL_PROMPT"])
@pytest.mark.parametrize("part", ["version", "template", "schema"])
def test_prompt_changes_change_ids(monkeypatch: pytest.MonkeyPatch, name: str, part: str) -> None:
    before = [r.id for r in all_requests()]
    prompt = getattr(prompts, name)
    changed = {"version": prompt.version + "b", "template": prompt.template + " Be brief.",
               "schema": {**prompt.schema, "description": "changed"}}[part]
    monkeypatch.setattr(prompts, name, dataclasses.replace(prompt, **{part: changed}))
    after = [r.id for r in all_requests()]
    assert [b != a for b, a in zip(before, after, strict=True)] == [s == prompt.stage for s in STAGES]


def test_parsers() -> None:
    assert prompts.parse_describe({"description": " A door. "}) == "A door."
    assert prompts.parse_summarize({"instructions": [" move to the door", "turn left"]}) == ["move to the door",
                                                                                           "turn left"]
    result = prompts.parse_filter({"best": ["a", "b"], "new": ["b", "c"]})
    assert result.best == ("a", "b") and result.kept == ("a", "b", "c")
    proposals = prompts.parse_counterfactual({"counterfactuals": [
        {"atomic_command": "stop", "instruction": "stop here", "reasoning": "r"},
        {"atomic_command": "stop", "instruction": "stop at the door", "reasoning": "r"},
        {"atomic_command": "turn left", "instruction": "turn left toward the door", "reasoning": "r"},
    ]})
    assert [(p.command, p.instruction, p.index) for p in proposals] == [
        (AtomicCommand.STOP, "stop here", 0), (AtomicCommand.TURN_LEFT, "turn left toward the door", 2)]


# -- wrappers ------------------------------------------------------------------------------------


class Scripted:
    """A backend that answers every request with `answer(request)`, under the id `request_id(request)`."""

    name = "scripted"

    def __init__(self, answer: Any, request_id: Any = lambda r: r.id, cost: float | None = None) -> None:
        self._answer, self._request_id, self._cost = answer, request_id, cost
        self.sent: list[str] = []

    def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
        self.sent += [r.id for r in requests]
        return [VLMResponse(self._request_id(r), self._answer(r), "raw", self.name, cost_usd=self._cost)
                for r in requests]


def cf_answer(command: str, **item: Any) -> dict[str, Any]:
    return {"counterfactuals": [{"atomic_command": command, "instruction": "turn right at the door",
                                 "reasoning": "the door is open", **item}]}


def test_validating_backend_accepts_valid_answers() -> None:
    _, summarize, filt, cf = all_requests()
    answers = {summarize.id: {"instructions": ["move to the door"]}, filt.id: {"best": [], "new": ["turn left"]},
               cf.id: cf_answer("turn right")}
    backend = ValidatingBackend(Scripted(lambda r: answers[r.id]))
    assert isinstance(backend, VLMBackend) and backend.name == "scripted"
    assert [r.answer for r in backend.answer([summarize, filt, cf])] == list(answers.values())


@pytest.mark.parametrize(("answer", "path"), [
    ({}, r"\$"),  # the field is missing
    ({"counterfactuals": "turn right"}, r"\$\.counterfactuals"),  # wrong type
    (cf_answer("turn around"), r"\$\.counterfactuals\[0\]\.atomic_command"),  # outside the enum
    (cf_answer("turn left"), r"\$\.counterfactuals\[0\]\.atomic_command"),  # the executed command
    (cf_answer("stop", instruction=3), r"\$\.counterfactuals\[0\]\.instruction"),
    (cf_answer("stop", extra="x"), r"\$\.counterfactuals\[0\]"),
])
def test_validation_names_request_and_field(answer: dict[str, Any], path: str) -> None:
    cf = all_requests()[3]
    with pytest.raises(AnswerError, match=rf"counterfactual request {cf.id} with .* at {path}$") as e:
        ValidatingBackend(Scripted(lambda r: answer)).answer([cf])
    assert e.value.request_id == cf.id


def test_a_wrong_request_id_is_an_error() -> None:
    reqs = all_requests()[1:3]
    swapped = {reqs[0].id: reqs[1].id, reqs[1].id: reqs[0].id}
    backend = ValidatingBackend(Scripted(lambda r: {"instructions": []}, request_id=lambda r: swapped[r.id]))
    with pytest.raises(BackendError, match=f"answer 0 is for request {reqs[1].id}"):
        backend.answer(reqs)

    class Short(Scripted):
        def answer(self, requests: Sequence[VLMRequest]) -> list[VLMResponse]:
            return super().answer(requests)[:-1]

    with pytest.raises(BackendError, match="1 answers for 2 requests"):
        ValidatingBackend(Short(lambda r: {"instructions": []})).answer(reqs)


def test_budget_refuses_before_sending() -> None:
    reqs = all_requests()
    inner = Scripted(lambda r: {}, cost=0.5)
    budget = BudgetBackend(inner, max_requests=3)
    budget.answer(reqs[:2])
    with pytest.raises(BudgetExceeded, match="limit of 3"):
        budget.answer(reqs[2:])
    assert len(inner.sent) == 2 and budget.cost_usd == 1.0
    spender = BudgetBackend(Scripted(lambda r: {}, cost=0.5), max_cost_usd=1.0)
    spender.answer(reqs[:2])
    with pytest.raises(BudgetExceeded, match=r"spent \$1.00"):
        spender.answer(reqs[2:])
    unpriced = BudgetBackend(Scripted(lambda r: {}), max_cost_usd=0.1)
    unpriced.answer(reqs)
    assert unpriced.unpriced == 4 and unpriced.cost_usd == 0.0
