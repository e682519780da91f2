"""RLDS datasets and the tf.data input pipeline (see cast_jax.data.pipeline for the stage order)."""
