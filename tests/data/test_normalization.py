"""The action-normalization map: statistics -> map -> normalize / unnormalize, and its stored form."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cast_jax.data import statistics
from cast_jax.data.config import Normalization
from cast_jax.data.normalization import ActionNormalization, maps_from_json, maps_to_json

finite = st.floats(-50, 50, allow_nan=False, width=32)


@settings(max_examples=60, deadline=None)
@given(values=hnp.arrays(np.float64, hnp.array_shapes(min_dims=3, max_dims=3, min_side=2, max_side=6), elements=finite),
       probe=hnp.arrays(np.float32, (5, 6), elements=finite), mode=st.sampled_from(list(Normalization)))
def test_unnormalize_inverts_normalize_within_float32_rounding(values, probe, mode):
    dim = values.shape[-1]
    chunks = [(0, values, np.ones(values.shape[:2], bool))]
    stats = statistics.compute_statistics(chunks, dim=dim, source_labels=["a"])
    norm = stats.normalization(mode)
    x = probe[:, :dim]
    back = norm.unnormalize(norm.normalize(x))
    # Two float32 operations each way: a few ulps of the larger of |x| and the map's own magnitudes.
    tolerance = 8 * np.finfo(np.float32).eps * (np.abs(x) + np.abs(norm.center) + norm.scale + 1)
    assert np.all(np.abs(back - x) <= tolerance)
    assert ActionNormalization.from_dict(norm.to_dict()) == norm


def test_stored_maps_keep_dataset_order_and_values():
    maps = {"b": ActionNormalization(Normalization.BOUNDS, [0.5, -1.0], [2.0, 0.25]),
            "a": ActionNormalization.identity(2)}
    back = maps_from_json(maps_to_json(maps))
    assert list(back) == ["b", "a"] and back == maps


def test_rejects_maps_that_cannot_be_inverted():
    with pytest.raises(ValueError, match="positive"):
        ActionNormalization(Normalization.NORMAL, [0.0], [0.0])
    with pytest.raises(ValueError, match=r"\[D\]"):
        ActionNormalization(Normalization.NORMAL, [0.0, 1.0], [1.0])
