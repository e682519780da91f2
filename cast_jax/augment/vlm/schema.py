"""The JSON-schema subset our response schemas use, and a validator for it.

Supported keywords: type (object, array, string, integer, number, boolean, null), properties,
required, additionalProperties (true/false), items, enum, minItems, maxItems, minLength, maxLength;
description and title are annotations. A schema using anything else is rejected
when a request is built, so no constraint is ever silently unchecked.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

_KEYWORDS = frozenset({
    "type", "properties", "required", "additionalProperties", "items", "enum",
    "minItems", "maxItems", "minLength", "maxLength",
})
_ANNOTATIONS = frozenset({"description", "title"})
_TYPES = frozenset({"object", "array", "string", "integer", "number", "boolean", "null"})


class SchemaViolation(ValueError):
    """`instance` breaks `schema` at `path` (JSONPath-like: $.counterfactuals[0].atomic_command)."""

    def __init__(self, path: str, problem: str) -> None:
        super().__init__(f"{problem} at {path}")
        self.path, self.problem = path, problem


def check_schema(schema: Mapping[str, Any], path: str = "$") -> None:
    """Raise ValueError for a schema outside the supported subset (names the keyword and its path)."""
    if not isinstance(schema, Mapping):
        raise ValueError(f"schema at {path} must be an object, got {type(schema).__name__}")
    unknown = set(schema) - _KEYWORDS - _ANNOTATIONS
    if unknown:
        raise ValueError(f"schema at {path} uses unsupported keywords {sorted(unknown)}")
    if "type" in schema and schema["type"] not in _TYPES:
        raise ValueError(f"schema at {path} has unsupported type {schema['type']!r}")
    if not isinstance(schema.get("additionalProperties", True), bool):
        raise ValueError(f"schema at {path}: additionalProperties must be true or false")
    for name, sub in schema.get("properties", {}).items():
        check_schema(sub, f"{path}.{name}")
    if "items" in schema:
        check_schema(schema["items"], f"{path}[]")


def _type_matches(value: Any, expected: str) -> bool:
    if expected == "object":
        return isinstance(value, Mapping)
    if expected == "array":
        return isinstance(value, list | tuple)
    if expected == "string":
        return isinstance(value, str)
    if expected == "boolean":
        return isinstance(value, bool)
    if expected == "null":
        return value is None
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False  # bool is an int in Python, not a number in JSON
    if isinstance(value, float) and not math.isfinite(value):
        return False
    return expected == "number" or float(value).is_integer()


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def validate(instance: Any, schema: Mapping[str, Any], path: str = "$") -> None:
    """Raise SchemaViolation for the first place `instance` (parsed JSON) breaks `schema`."""
    expected = schema.get("type")
    if expected is not None and not _type_matches(instance, expected):
        raise SchemaViolation(path, f"{_describe(instance)} where {expected} is required")
    if "enum" in schema and instance not in schema["enum"]:
        raise SchemaViolation(path, f"{_describe(instance)} outside the enum {list(schema['enum'])}")
    if isinstance(instance, str):
        if len(instance) < schema.get("minLength", 0):
            raise SchemaViolation(path, f"a string shorter than {schema['minLength']} characters")
        if "maxLength" in schema and len(instance) > schema["maxLength"]:
            raise SchemaViolation(path, f"a string longer than {schema['maxLength']} characters")
    if isinstance(instance, Mapping):
        for name in schema.get("required", ()):
            if name not in instance:
                raise SchemaViolation(path, f"the required field {name!r} missing")
        properties = schema.get("properties", {})
        for name, value in instance.items():
            if name in properties:
                validate(value, properties[name], f"{path}.{name}")
            elif not schema.get("additionalProperties", True):
                raise SchemaViolation(path, f"the unexpected field {name!r}")
    if isinstance(instance, list | tuple):
        if len(instance) < schema.get("minItems", 0):
            raise SchemaViolation(path, f"{len(instance)} items where at least {schema['minItems']} are required")
        if "maxItems" in schema and len(instance) > schema["maxItems"]:
            raise SchemaViolation(path, f"{len(instance)} items where at most {schema['maxItems']} are allowed")
        if "items" in schema:
            for i, item in enumerate(instance):
                validate(item, schema["items"], f"{path}[{i}]")
