"""``python -m cast_jax.augment.score --out=DIR``: a finished run's labels on synthetic-world data, scored against
the oracle's, per stage: how to judge a VLM on generated data before paying for a large run.

  summarize       share of the windows' instructions that are among the oracle's hindsight instructions;
  filter          the same for the instructions the filter kept;
  counterfactual  share of proposed (command, instruction) pairs that are among the oracle's feasible
                  counterfactuals at the decision point (the executed command left out);
  describe        free text: not scored.
Instructions are compared case-folded, punctuation and repeated spaces removed: a real VLM must name the
same objects, sides and motions as the oracle's templates (the paper reports about 60% hindsight and 70%
counterfactual accuracy for Gemini on real data).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

from cast_jax import cli
from cast_jax.augment.pipeline import MANIFEST, ROWS_DIR
from cast_jax.augment.rows import RowLog
from cast_jax.augment.vlm.oracle import OracleBackend
from cast_jax.errors import InputError

_PUNCTUATION = re.compile(r"[^\w\s]")


def normalize(text: str) -> str:
    return " ".join(_PUNCTUATION.sub(" ", text.casefold()).split())


def _share(flags: list[bool]) -> dict[str, Any]:
    return {"labels": len(flags), "correct": sum(flags),
            "accuracy": round(sum(flags) / len(flags), 4) if flags else None}


def score(out: Path) -> dict[str, dict[str, Any]]:
    """Per stage {"labels", "correct", "accuracy"} of the run in `out` (module docstring)."""
    manifest = out / MANIFEST
    if not manifest.is_file():
        raise InputError(f"--out={out}: no {MANIFEST}; expected the output folder of python -m cast_jax.augment")
    src = Path(json.loads(manifest.read_text())["src"])
    oracle = OracleBackend(root=src)
    logs = {stage: RowLog(out / ROWS_DIR / f"{stage}.jsonl") for stage in ("summarize", "filter", "counterfactual")}

    def hindsight(row: dict[str, Any]) -> set[str]:
        return {normalize(t) for t in oracle.true_hindsight(row["trajectory"], row["start"], row["end"])}

    summarize = [normalize(t) in truth for row in logs["summarize"].rows() for truth in [hindsight(row)]
                 for t in row["instructions"]]
    filtered = [normalize(t) in truth for row in logs["filter"].rows() if row["status"] == "kept"
                for truth in [hindsight(row)] for t in row["kept"]]
    counterfactual = []
    for row in logs["counterfactual"].rows():
        truth = {(c, normalize(i)) for c, i in oracle.true_counterfactuals(row["trajectory"], row["frame"],
                                                                           row["executed"])}
        counterfactual += [(p["command"], normalize(p["instruction"])) in truth for p in row["pairs"]]
    return {"describe": {"labels": 0, "correct": 0, "accuracy": None, "note": "free text, not scored"},
            "summarize": _share(summarize), "filter": _share(filtered), "counterfactual": _share(counterfactual)}


def main(argv: list[str]) -> int:
    outs = [a.removeprefix("--out=") for a in argv if a.startswith("--out=")]
    if len(outs) != 1 or len(argv) != 1:
        raise cli.UsageError(f"expected --out=DIR (an augmentation run's output folder), got {argv}")
    for stage, result in score(Path(outs[0])).items():
        if result["accuracy"] is None:
            print(f"{stage}: {result.get('note', 'no labels')}")
        else:
            print(f"{stage}: {result['correct']}/{result['labels']} = {result['accuracy']:.1%} label accuracy")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
