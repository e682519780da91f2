"""The instructions an augmentation run put into its dataset, one per line: a corpus for a small tokenizer.

    texts = instruction_corpus(out)   # out: a finished ``python -m cast_jax.augment`` folder

Read from the stage rows (the kept hindsight instructions and the kept counterfactual pairs), in row
order, so the corpus of a run is deterministic and costs no pass over the images.
"""

from __future__ import annotations

import json
from pathlib import Path

from cast_jax.errors import InputError


def instruction_corpus(out: str | Path) -> list[str]:
    """Every instruction of the dataset written under `out` (repeats kept: their counts weigh the pieces)."""
    rows = Path(out) / "rows"
    texts: list[str] = []
    for stage, pick in (("filter", lambda r: r["kept"] if r["status"] == "kept" else []),
                        ("actions", lambda r: [r["instruction"]] if r["status"] == "kept" else [])):
        path = rows / f"{stage}.jsonl"
        if not path.is_file():
            raise InputError(f"{path}: missing; {out} is not a finished augmentation run")
        for line in path.read_text().splitlines():
            if line.strip():
                texts += pick(json.loads(line))
    return texts
