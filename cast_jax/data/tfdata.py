"""tf.data options shared by every dataset cast_jax iterates.

Autotuning is off unless a pipeline asks for it (`PipelineConfig.autotune`): the project's stages set their
parallelism and buffer depths explicitly, and destroying an autotuned iterator waits for its tuning thread
(0.05-0.5 s each, against about 0.01 s untuned). That adds up where a program makes and drops many datasets,
as the experiments do (an arm's statistics, training and validation streams, its evaluations): pipelines
caught in reference cycles are freed by Python's cyclic collector, and with autotuning one collection of
them took 20-70 s.
"""

from __future__ import annotations

import tensorflow as tf


def options(*, threads: int | None = None, autotune: bool = False, ram_budget_gb: float | None = None
            ) -> tf.data.Options:
    """Deterministic options; `threads` sizes a private thread pool, `ram_budget_gb` bounds the autotuner."""
    o = tf.data.Options()
    o.deterministic = True
    o.autotune.enabled = autotune
    if threads is not None:
        o.threading.private_threadpool_size = threads
    if ram_budget_gb is not None:
        o.autotune.ram_budget = int(ram_budget_gb * 2**30)
    return o


def untuned(ds: tf.data.Dataset) -> tf.data.Dataset:
    """`ds` with autotuning off, for datasets read once in order (record files, exports)."""
    return ds.with_options(options())
