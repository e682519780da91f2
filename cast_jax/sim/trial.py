"""The outcome of one closed-loop trial (its own module: the runner and the report both read it)."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Trial:
    """One rollout: poses (T, 3) at 4 Hz from the start, what it touched, and the verdict."""

    poses: np.ndarray
    collided_with: str | None
    success: bool
    stopped: bool

    def summary(self) -> dict:
        return {
            "success": self.success,
            "steps": len(self.poses) - 1,
            "collided_with": self.collided_with,
            "stopped": self.stopped,
            "start": [round(float(v), 4) for v in self.poses[0]],
            "end": [round(float(v), 4) for v in self.poses[-1]],
        }
