"""Metric waypoint spacing (metres per step) of known navigation datasets.

Navigation targets are per-step displacements divided by this spacing, so that datasets recorded at
different speeds and rates share one action scale. The table is the single source of truth; a user
adds a dataset with `overrides` (e.g. a JSON file next to the raw data, see the GNM builder) rather
than by editing code.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from cast_jax.errors import InputError

WAYPOINT_SPACING: Mapping[str, float] = {
    # GNM datasets (REFERENCE section 4).
    "recon": 0.25,
    "scand": 0.38,
    "tartan_drive": 0.72,
    "go_stanford": 0.12,
    "cory_hall": 0.06,
    "seattle": 0.35,
    # One of the authors' repositories says 0.12; override per deployment if yours was recorded so.
    "sacson": 0.255,
    # cast_jax's synthetic world (4 Hz).
    "sim_office": 0.2,
    "sim_kitchen": 0.2,
    "sim_park": 0.2,
}


class UnknownDatasetError(KeyError, InputError):
    """A dataset has no waypoint spacing: the caller must add one rather than have it guessed."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


def load_overrides(path: str | Path) -> dict[str, float]:
    """Reads a {dataset_name: spacing_in_metres} JSON file, validating every value."""
    raw = json.loads(Path(path).read_text())
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object {{dataset_name: metres_per_step}}")
    out = {}
    for name, value in raw.items():
        if not isinstance(value, int | float) or not value > 0:
            raise ValueError(f"{path}: waypoint spacing of {name!r} must be a positive number, got {value!r}")
        out[str(name)] = float(value)
    return out


def waypoint_spacing(dataset_name: str, overrides: Mapping[str, float] | None = None) -> float:
    """Metres per step of `dataset_name`; `overrides` win over the built-in table."""
    table = {**WAYPOINT_SPACING, **(overrides or {})}
    if dataset_name not in table:
        raise UnknownDatasetError(
            f"unknown dataset {dataset_name!r}: no waypoint spacing is known for it. Add it to the overrides "
            f"(known: {', '.join(sorted(table))})"
        )
    return table[dataset_name]
