"""Plug-in estimate of the paper's bound I(a; l | o) >= H(l^a | o) - H(l^a | l, o) (paper section "How
counterfactuals enable language following"), from labeled samples (o, l, l^a, weight).

l^a is the atomic command, l the instruction, o the observation. The report (cast_jax.augment.report)
makes the samples from the stage rows:

- o is the observation's identity at a decision point: (trajectory id, frame) of a segment start. Two
  samples share o only when they are the same frame of the same trajectory, so H(l^a | o) measures how
  many different commands the data executes from one frame, which is what counterfactual branches add.
- l is the instruction under `instruction_key` (case-folded, punctuation dropped, spaces collapsed).
- Every episode is one sample at each decision point where it is observed and acts, its weight split
  evenly over its K instructions (the loader draws one of them per example).

The entropies are plug-in (maximum-likelihood) estimates in bits over the weighted empirical distribution:
H(Y | X) = sum_xy p(x, y) log2(p(x) / p(x, y)). Their difference is the conditional mutual information of
that empirical distribution, so it is >= 0 and 0 where the command is a function of the observation.
Limits: plug-in entropies are biased low when each o has few samples (a handful per decision point here),
and an instruction seen once at an o trivially determines its command, so H(l^a | l, o) is near 0 largely
by construction (it is above 0 where one text labels two commands at one frame, e.g. a counterfactual's
prefix carries its instruction with the executed command and the same text branches there). Identity
observations never pool similar frames of different trajectories, so data with one executed action per
frame scores exactly 0. The value depends on the sample weighting above, and it bounds I(a; l | o) only
under the paper's assumption that l^a is a function of a.
"""

from __future__ import annotations

import collections
import math
import re
from collections.abc import Hashable, Iterable, Sequence
from typing import Any, NamedTuple


class Sample(NamedTuple):
    """One weighted (o, l, l^a) label of the data."""

    observation: Hashable  # e.g. (trajectory id, frame)
    instruction: str  # an `instruction_key`
    command: str  # an atomic command
    weight: float = 1.0  # > 0


def instruction_key(text: str) -> str:
    """The grouping key of an instruction: case-folded words, punctuation dropped ("Go  left." -> "go left")."""
    return " ".join(re.sub(r"[^\w]+", " ", text.casefold()).split())


def episode_samples(observations: Sequence[tuple[Hashable, str]], instructions: Sequence[str]) -> list[Sample]:
    """One episode's samples: each (observation, command) it acts from, once per instruction, weight 1/K."""
    weight = 1.0 / max(len(instructions), 1)
    return [Sample(o, instruction_key(text), command, weight) for o, command in observations for text in instructions]


def conditional_entropy(pairs: Iterable[tuple[Hashable, Hashable, float]]) -> float:
    """Plug-in H(Y | X) in bits of weighted (x, y, weight) samples; 0 for none.

    math.fsum makes the value independent of the sample order (exactly, not up to rounding).
    """
    weights: dict[tuple[Hashable, Hashable], list[float]] = collections.defaultdict(list)
    for x, y, w in pairs:
        if not w > 0:
            raise ValueError(f"sample ({x!r}, {y!r}): weight {w!r}, expected > 0")
        weights[x, y].append(w)
    joint = {xy: math.fsum(ws) for xy, ws in weights.items()}
    by_x: dict[Hashable, list[float]] = collections.defaultdict(list)
    for (x, _), w in joint.items():
        by_x[x].append(w)
    marginal = {x: math.fsum(ws) for x, ws in by_x.items()}
    total = math.fsum(marginal.values())
    if total == 0:
        return 0.0
    return math.fsum(w * math.log2(marginal[x] / w) for (x, _), w in joint.items()) / total


def bound(samples: Sequence[Sample]) -> dict[str, Any]:
    """H(l^a | o), H(l^a | l, o) and their difference (bits), with the counts behind them."""
    given_o = conditional_entropy((s.observation, s.command, s.weight) for s in samples)
    given_lo = conditional_entropy(((s.observation, s.instruction), s.command, s.weight) for s in samples)
    commands: dict[Hashable, set[str]] = collections.defaultdict(set)
    for s in samples:
        commands[s.observation].add(s.command)
    return {
        "h_command_given_observation": round(given_o, 6),
        "h_command_given_instruction_observation": round(given_lo, 6),
        # Exactly >= 0 (a conditional mutual information); max() only drops a float rounding below 0.
        "lower_bound": round(max(given_o - given_lo, 0.0), 6),
        "samples": len(samples),
        "observations": len(commands),
        "observations_with_several_commands": sum(len(c) > 1 for c in commands.values()),
        "mean_commands_per_observation": round(sum(map(len, commands.values())) / max(len(commands), 1), 4),
    }
