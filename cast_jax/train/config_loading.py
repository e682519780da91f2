"""Resolving ``--config=NAME[:VARIANT]`` and ``--config.a.b=value`` into one ml_collections config.

NAME is a file in the repository's configs/ folder (``nav`` -> configs/nav.py) or a path to any Python
file; that file's ``get_config(variant)`` builds the config (``get_config()`` without a variant). An
override must name an existing field and is parsed as a Python literal, falling back to a plain string,
then checked against the field's type by ml_collections (an int field takes "3", not "three"). A leading
``~`` in any string field is expanded to the home folder, so a path works the same wherever it is used.
"""

from __future__ import annotations

import ast
import importlib.util
import inspect
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import ml_collections

from cast_jax.errors import ConfigError

CONFIGS_DIR = Path(__file__).resolve().parents[2] / "configs"


def config_path(name: str) -> Path:
    """configs/NAME.py for a bare name, else NAME itself as a path."""
    path = Path(name) if name.endswith(".py") or "/" in name else CONFIGS_DIR / f"{name}.py"
    if not path.is_file():
        known = sorted(p.stem for p in CONFIGS_DIR.glob("*.py") if "def get_config" in p.read_text())
        raise ConfigError(f"unknown config {name!r}: no file {path}; known configs: {', '.join(known)}")
    return path


def load_config(spec: str) -> ml_collections.ConfigDict:
    """``NAME[:VARIANT]`` -> the ConfigDict returned by that file's get_config."""
    name, _, variant = spec.partition(":")
    path = config_path(name)
    module_spec = importlib.util.spec_from_file_location(f"_cast_jax_config_{path.stem}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{path} defines no get_config()")
    takes_variant = bool(inspect.signature(module.get_config).parameters)
    if variant and not takes_variant:
        raise ConfigError(f"{path}: get_config() takes no variant, but {spec!r} asks for {variant!r}")
    try:
        config = module.get_config(variant or None) if takes_variant else module.get_config()
    except ValueError as e:  # how a config file refuses what it was asked for (configs/*.py: an unknown variant)
        raise ConfigError(str(e)) from e
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"{path}: get_config must return an ml_collections.ConfigDict, got {type(config)}")
    return config


def parse_value(text: str) -> Any:
    """'3' -> 3, '1e-4' -> 0.0001, 'true' -> True, '(1, 2)' -> (1, 2), anything else -> the string."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def apply_override(config: ml_collections.ConfigDict, dotted: str, text: str) -> None:
    """Sets ``config.<dotted>`` from its command-line text, naming the key on any mismatch."""
    *parents, leaf = dotted.split(".")
    node = config
    for i, key in enumerate(parents):
        child = node.get(key) if isinstance(node, ml_collections.ConfigDict) else None
        if not isinstance(child, ml_collections.ConfigDict):
            raise ConfigError(f"--config.{dotted}: config has no section {'.'.join(parents[: i + 1])!r}")
        node = child
    if leaf not in node:
        raise ConfigError(
            f"--config.{dotted}: unknown field {leaf!r}; fields here: {', '.join(sorted(node.keys()))}"
        )
    value = parse_value(text)
    current = node[leaf]
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(current, str) and not isinstance(value, str):
        value = text  # a string field keeps the text as written (e.g. a path that looks like a number)
    try:
        node[leaf] = value
    except TypeError as e:
        # An unset field (a placeholder) has no value to take the type from, only its declared type.
        expected = node.get_ref(leaf).get_type() if current is None else type(current)
        raise ConfigError(
            f"--config.{dotted}={text}: expected {expected.__name__}, got {type(value).__name__}"
        ) from e


def expand_home(config: ml_collections.ConfigDict) -> None:
    """Expands a leading ``~`` (``~`` or ``~/...``) in every string field, in place, sections included.

    Not every consumer of a path expands it (orbax, tf.io.gfile, open() do not), so it is done once here.
    Assigning through a FieldReference sets the reference, so every field sharing it gets the same path.
    """
    for key, value in config.items():  # resolved values: a FieldReference's ConfigDict or string
        if isinstance(value, ml_collections.ConfigDict):
            expand_home(value)
        elif isinstance(value, str) and (value == "~" or value.startswith("~/")):
            config[key] = os.path.expanduser(value)


def config_from_args(spec: str, overrides: Sequence[tuple[str, str]]) -> ml_collections.ConfigDict:
    """`load_config(spec)` with ``(dotted key, text)`` overrides applied in order and ``~`` expanded; locked."""
    config = load_config(spec)
    for dotted, text in overrides:
        apply_override(config, dotted, text)
    expand_home(config)
    config.lock()
    return config


def split_config_args(argv: Sequence[str]) -> tuple[str | None, list[tuple[str, str]], list[str]]:
    """Separates ``--config=SPEC`` and ``--config.a.b=value`` (or ``--config.a.b value``) from other args."""
    spec, overrides, rest = None, [], []
    args = list(argv)
    while args:
        arg = args.pop(0)
        if arg.startswith("--config=") or arg == "--config":
            spec = arg.partition("=")[2] if "=" in arg else args.pop(0)
        elif arg.startswith("--config."):
            key, eq, value = arg[len("--config."):].partition("=")
            if not eq:
                if not args:
                    raise ConfigError(f"{arg} needs a value")
                value = args.pop(0)
            overrides.append((key, value))
        else:
            rest.append(arg)
    return spec, overrides, rest
