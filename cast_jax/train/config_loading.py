"""Resolving ``--config=NAME[:VARIANT]`` and ``--config.a.b=value`` into one ml_collections config.

NAME is a file in the repository's configs/ folder (``nav`` -> configs/nav.py) or a path to any Python
file; that file's ``get_config(variant)`` builds the config (``get_config()`` without a variant). An
override must name an existing field and is parsed as a Python literal, falling back to a plain string,
then checked against the field's type by ml_collections (an int field takes "3", not "three").
"""

from __future__ import annotations

import ast
import importlib.util
import inspect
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
    config = module.get_config(variant or None) if takes_variant else module.get_config()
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
        raise ConfigError(
            f"--config.{dotted}={text}: expected {type(current).__name__}, got {type(value).__name__}"
        ) from e


def config_from_args(spec: str, overrides: Sequence[tuple[str, str]]) -> ml_collections.ConfigDict:
    """`load_config(spec)` with ``(dotted key, text)`` overrides applied in order; the result is locked."""
    config = load_config(spec)
    for dotted, text in overrides:
        apply_override(config, dotted, text)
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
