"""Experiments that run the whole CAST system from scratch and report statistics (entry points).

    python -m cast_jax.experiments.steerability --out=DIR [--seeds=3] [--scale=tiny|demo|sim] [--arms=...]

`scales` defines the sizes, `arms` what is compared, `statistics` the confidence intervals (pure) and
`report` the results files; `steerability` is the command.
"""
