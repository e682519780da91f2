"""Unicycle kinematics and the PD controller that turns action chunks into velocities (4 Hz)."""

from __future__ import annotations

import dataclasses

import numpy as np

from cast_jax.sim.constants import FRAME_RATE, WAYPOINT_SPACING


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """PD gains and limits. `lookahead` is the chunk step (0-based) the controller steers to."""

    max_speed: float = 1.0  # m/s
    max_turn_rate: float = 2.0  # rad/s
    kp_speed: float = 1.0
    kp_turn: float = 1.5
    kd_turn: float = 0.1
    lookahead: int = 1
    stop_distance: float = 0.05  # metres: a nearer target means "stop"
    dt: float = 1.0 / FRAME_RATE
    substeps: int = 10  # integration (and collision-check) steps per control period

    def __post_init__(self) -> None:
        if self.max_speed <= 0 or self.max_turn_rate <= 0:
            raise ValueError("max_speed and max_turn_rate must be positive")
        if self.lookahead < 0 or self.substeps < 1:
            raise ValueError("lookahead must be >= 0 and substeps >= 1")


def chunk_waypoints(chunk: np.ndarray, spacing: float = WAYPOINT_SPACING) -> np.ndarray:
    """Robot-frame waypoints (H, 2) in metres from per-step deltas (H, 2) in spacing units."""
    return np.cumsum(np.asarray(chunk, dtype=np.float64) * spacing, axis=0)


class PDController:
    """Steers toward one waypoint of each chunk; keeps the previous heading error for the D term."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        self._previous_error = 0.0

    def reset(self) -> None:
        self._previous_error = 0.0

    def command(self, chunk: np.ndarray, spacing: float = WAYPOINT_SPACING) -> tuple[float, float]:
        """Linear and angular velocity (m/s, rad/s) for an action chunk (H, 2)."""
        cfg = self.config
        waypoints = chunk_waypoints(chunk, spacing)
        k = min(cfg.lookahead, len(waypoints) - 1)
        x, y = waypoints[k]
        horizon = (k + 1) * cfg.dt  # the time the policy meant the robot to take to get there
        if np.hypot(x, y) < cfg.stop_distance:
            self._previous_error = 0.0
            return 0.0, 0.0
        error = float(np.arctan2(y, x))
        derivative = (error - self._previous_error) / cfg.dt
        self._previous_error = error
        turn = cfg.kp_turn * error / horizon + cfg.kd_turn * derivative
        speed = cfg.kp_speed * x / horizon if abs(error) < np.pi / 2 else 0.0
        return (float(np.clip(speed, 0.0, cfg.max_speed)),
                float(np.clip(turn, -cfg.max_turn_rate, cfg.max_turn_rate)))


def integrate_unicycle(pose: np.ndarray, speed: float, turn_rate: float, dt: float,
                       substeps: int) -> np.ndarray:
    """Poses (substeps, 3) after each of `substeps` equal steps of constant (v, w) for `dt` s.

    Exact arcs, so the result does not depend on the step count except for where it is sampled.
    """
    t = dt * np.arange(1, substeps + 1) / substeps
    x, y, yaw = pose
    yaws = yaw + turn_rate * t
    if abs(turn_rate) < 1e-9:
        xs, ys = x + speed * t * np.cos(yaw), y + speed * t * np.sin(yaw)
    else:
        r = speed / turn_rate
        xs = x + r * (np.sin(yaws) - np.sin(yaw))
        ys = y - r * (np.cos(yaws) - np.cos(yaw))
    return np.stack([xs, ys, yaws], axis=-1)
