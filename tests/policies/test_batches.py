"""The typed model batches: pytrees the trainer shards, with a `fake()` that the models accept."""

from __future__ import annotations

import jax
import numpy as np

from cast_jax.data.batches import VLABatch
from cast_jax.tasks.atomic import AtomicBatch
from tests.atomic.conftest import tiny_model_config


def test_vla_fake_is_a_well_formed_training_batch():
    batch = VLABatch.fake(3, prefix_len=6, horizon=4, action_dim=2)
    leaves = jax.tree.leaves(batch)
    assert len(leaves) == 9 and {x.shape[0] for x in leaves} == {3}  # absent fields carry no leaves
    assert (batch.tokens[:, 0] == 2).all() and (batch.tokens[:, -1] == 1).all()  # BOS ... EOS
    assert batch.loss_mask.sum(1).tolist() == [9, 9, 9]  # 8 action tokens + EOS
    assert not (batch.mask_ar & ~batch.loss_mask).any()
    rows = jax.tree.map(lambda x: x[1:], batch)
    assert isinstance(rows, VLABatch) and rows.tokens.shape == (2, 15) and rows.image_mask is None
    tagged = batch.with_metadata(np.array(["a", "b", "c"], object), np.arange(3))
    assert tagged.frame_index.dtype == np.int32 and len(jax.tree.leaves(tagged)) == 11
    assert jax.tree.structure(tagged.device_arrays()) == jax.tree.structure(batch)


def test_atomic_fake_takes_the_commands_in_turn():
    tiny_config = tiny_model_config()
    batch = AtomicBatch.fake(tiny_config, batch_size=7)
    assert batch.command_index.tolist() == [0, 1, 2, 3, 4, 5, 0]
    assert batch.image.shape == (7, tiny_config.context, *tiny_config.input_size, 3) and batch.image_mask.all()
    assert jax.tree.structure(jax.tree.map(np.asarray, batch)) == jax.tree.structure(batch)
