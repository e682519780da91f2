"""Strict checking of checkpoint contents: every mismatch is an error that names the file and the keys."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from cast_jax.errors import InputError

Shape = tuple[int, ...]

# Listing every key of a 3B checkpoint helps nobody; show this many of each kind.
_MAX_LISTED = 40


class CheckpointError(InputError, ValueError):
    """A checkpoint, its config or its tokenizer does not fit what is being loaded (or is not readable)."""


def _listed(lines: Sequence[str]) -> list[str]:
    shown = [f"    {line}" for line in lines[:_MAX_LISTED]]
    if len(lines) > _MAX_LISTED:
        shown.append(f"    ... and {len(lines) - _MAX_LISTED} more")
    return shown


def check_keys_and_shapes(
    source: str,
    expected: Mapping[str, Shape],
    found: Mapping[str, Shape],
    *,
    allow_shape: Mapping[str, str] | None = None,
) -> None:
    """Raises CheckpointError listing missing, unexpected and wrongly shaped keys of `source`.

    Args:
      source: the file or directory, named in the message.
      expected: key -> shape the model needs.
      found: key -> shape stored in the checkpoint.
      allow_shape: keys whose shape is checked elsewhere (the embedding, whose row count may differ when
        action rows are added), with the reason; only their presence is checked here.
    """
    allow_shape = allow_shape or {}
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    wrong = sorted(
        k for k in set(expected) & set(found) if k not in allow_shape and tuple(expected[k]) != tuple(found[k])
    )
    if not (missing or unexpected or wrong):
        return
    lines = [f"{source}: the checkpoint does not match the model config"]
    if missing:
        lines += [f"  {len(missing)} missing key(s) (expected shape):"]
        lines += _listed([f"{k} {tuple(expected[k])}" for k in missing])
    if unexpected:
        lines += [f"  {len(unexpected)} unexpected key(s) (found shape):"]
        lines += _listed([f"{k} {tuple(found[k])}" for k in unexpected])
    if wrong:
        lines += [f"  {len(wrong)} key(s) with the wrong shape:"]
        lines += _listed([f"{k}: expected {tuple(expected[k])}, found {tuple(found[k])}" for k in wrong])
    raise CheckpointError("\n".join(lines))
