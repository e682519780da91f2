"""Example sweep: three learning rates x two seeds (6 runs), e.g.

    python launch/sweep.py --config=nav:tiny --sweep=configs/sweeps/lr_seed.py --root=runs/lr_seed
"""

from cast_jax.train.sweeps import product, sweep


def get_sweep():
    return product(sweep("optimizer.lr", [1e-3, 3e-3, 1e-2]), sweep("seed", [0, 1]))
