"""A trained manipulation VLA as a tabletop-world policy (`cast_jax.tabletop.policies`' interface).

    act = VLAActFn.load(workdir)       # a run of --config=manip:tabletop (one 7-D action per step)
    action = act(image, "put the red block in the blue bowl")   # (7,) Bridge layout, gripper 0 or 1
"""

from __future__ import annotations

import numpy as np

from cast_jax.policies import load
from cast_jax.policies.vla import VLAPolicy
from cast_jax.tabletop.constants import ACTION_DIM, GRIPPER_CLOSED, GRIPPER_OPEN, GRIPPER_THRESHOLD


class VLAActFn:
    """A trained VLA (`cast_jax.policies.VLAPolicy`, horizon 1, 7-D Bridge actions) as a tabletop policy.

    Each call renders nothing itself: it hands the frame and the instruction to the VLA (which resizes the
    frame to its own resolution, as training did) and returns the chunk's one action, un-normalized by the
    run's action statistics; the gripper command is snapped to open (1) or closed (0) at GRIPPER_THRESHOLD.
    """

    def __init__(self, vla: VLAPolicy) -> None:
        tokenizer = vla.action_tokenizer
        if (tokenizer.horizon, tokenizer.action_dim) != (1, ACTION_DIM):
            raise ValueError(f"a tabletop policy gives one {ACTION_DIM}-D action per step; this VLA gives chunks of "
                             f"{tokenizer.horizon} x {tokenizer.action_dim} (train one with --config=manip:tabletop)")
        self.vla = vla

    @classmethod
    def load(cls, workdir: str, **kwargs) -> VLAActFn:
        """The latest checkpoint of the VLA run in `workdir`; kwargs go to VLAPolicy (dataset=, decoding=)."""
        vla = load(workdir, **kwargs)
        if not isinstance(vla, VLAPolicy):
            raise ValueError(f"{workdir}: not a VLA run (its checkpoint holds a {type(vla).__name__})")
        return cls(vla)

    def __call__(self, image: np.ndarray, instruction: str) -> np.ndarray:
        action = np.asarray(self.vla.act(image, instruction), np.float64).reshape(ACTION_DIM)
        action[6] = GRIPPER_OPEN if action[6] >= GRIPPER_THRESHOLD else GRIPPER_CLOSED
        return action
