"""Experiments that run the whole CAST system from scratch and report statistics (entry points).

    python -m cast_jax.experiments.steerability --out=DIR [--seeds=3] [--scale=tiny|demo|sim] [--arms=...]
    python -m cast_jax.experiments.manipulation --out=DIR [--seeds=1] [--scale=tiny|cpu] [--arms=...]

`scales` defines the sizes, `arms` what is compared, `statistics` the confidence intervals (pure) and
`report` the results files; `steerability` is the navigation command, `manipulation` the tabletop one (its
own scales and arms, the same stages, folder guard and report).
"""
