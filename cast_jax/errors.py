"""The errors a person running cast_jax can cause and fix: the bottom of the import graph.

Every command-line entry point reports an `InputError` as one ``error: ...`` line and a non-zero exit
(cast_jax/cli.py); anything else is a bug and keeps its traceback. Subclasses keep the built-in type a
caller would expect (a missing dataset is also a FileNotFoundError), so `except ValueError` still works.
"""

from __future__ import annotations


class InputError(Exception):
    """Bad input (a config field, a file, a dataset, an episode) named in the message with what was expected."""


class ConfigError(InputError, ValueError):
    """A config that cannot be built as asked; raised before any compute is spent."""
