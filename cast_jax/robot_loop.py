"""The robot side of serving: camera frame -> policy server -> action chunk -> the 4 Hz PD controller -> velocity.

    python -m cast_jax.robot_loop --server=ws://127.0.0.1:8000 [--task=office/garbage_bin] [--instruction=...]
        [--steps=40]

`RobotLoop` is what runs on the robot's computer: it needs only the light client (`cast_jax.client`) and the PD
controller the synthetic world's benchmark drives with (`cast_jax.sim.controller.PDController`), so a chunk
moves the real robot as it moves the simulated one. Plug in your camera and base as two callables. Run as a
module, it drives a simulated robot in one of the benchmark's worlds (the camera is the world's renderer, the
base integrates the unicycle), which checks the whole chain without hardware.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable

import numpy as np

from cast_jax import cli
from cast_jax.client import PolicyClient
from cast_jax.sim.constants import FRAME_RATE, WAYPOINT_SPACING
from cast_jax.sim.controller import ControllerConfig, PDController, integrate_unicycle

Camera = Callable[[], np.ndarray]  # () -> uint8 [H, W, 3], the current frame
Base = Callable[[float, float], None]  # (linear m/s, angular rad/s) -> None, held until the next command


@dataclasses.dataclass(frozen=True)
class Step:
    """One control period: the chunk [H, D] the server returned, the velocities sent, and the round trip."""

    chunk: np.ndarray
    speed: float
    turn_rate: float
    latency_s: float


class RobotLoop:
    """At `rate_hz`: frame -> `client.act` -> chunk -> `PDController.command` -> base velocities.

    spacing: metres per action unit (waypoint spacing); default the server's `metres_per_unit`, else the
    synthetic world's. A period whose round trip overruns is not made up: the next frame is taken at once.
    """

    def __init__(self, client: PolicyClient, camera: Camera, base: Base, controller: ControllerConfig | None = None,
                 spacing: float | None = None, rate_hz: float = FRAME_RATE):
        self.client, self.camera, self.base = client, camera, base
        self.pd = PDController(controller)
        self.spacing = spacing or client.metadata.get("metres_per_unit") or WAYPOINT_SPACING
        self.period = 1.0 / rate_hz

    def step(self, instruction: str) -> Step:
        start = time.perf_counter()
        chunk = self.client.act(self.camera(), instruction)
        speed, turn = self.pd.command(chunk, self.spacing)
        self.base(speed, turn)
        return Step(chunk, speed, turn, time.perf_counter() - start)

    def run(self, instruction: str, steps: int, realtime: bool = True) -> list[Step]:
        """`steps` control periods (then the base is told to stop); realtime=False skips the waiting."""
        self.pd.reset()
        log = []
        try:
            for _ in range(steps):
                start = time.perf_counter()
                log.append(self.step(instruction))
                if realtime:
                    time.sleep(max(0.0, self.period - (time.perf_counter() - start)))
        finally:
            self.base(0.0, 0.0)
        return log


class SimulatedRobot:
    """A camera and a base in a benchmark world: renders the pose, integrates the commanded velocities over
    one control period (the benchmark's kinematics)."""

    def __init__(self, task_name: str = "office/garbage_bin", seed: int = 0, image_size: int = 128,
                 controller: ControllerConfig | None = None):
        from cast_jax.sim.render import Renderer  # deferred: only the simulated robot draws worlds
        from cast_jax.sim.tasks import build_benchmark_task

        self.task = build_benchmark_task(task_name, seed)
        self.renderer = Renderer(self.task.world, image_size)
        self.config = controller or ControllerConfig()
        self.pose = np.array(self.task.world.start, np.float64)

    def camera(self) -> np.ndarray:
        return self.renderer.render(self.pose)

    def base(self, speed: float, turn_rate: float) -> None:
        self.pose = integrate_unicycle(self.pose, speed, turn_rate, self.config.dt, self.config.substeps)[-1]


def main(argv: list[str] | None = None) -> list[Step]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--server", default="ws://127.0.0.1:8000")
    parser.add_argument("--task", default="office/garbage_bin", help="the simulated robot's benchmark task")
    parser.add_argument("--instruction", default=None, help="default: the task's instruction")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--api_key_env", default="CAST_JAX_SERVE_TOKEN", help="environment variable of the token")
    args = parser.parse_args(argv)

    robot = SimulatedRobot(args.task)
    with PolicyClient.from_url(args.server, api_key=os.environ.get(args.api_key_env) or None) as client:
        loop = RobotLoop(client, robot.camera, robot.base)
        steps = loop.run(args.instruction or robot.task.instruction, args.steps)
    for i, s in enumerate(steps):
        print(f"step {i:3d}  v {s.speed:5.2f} m/s  w {s.turn_rate:+5.2f} rad/s  round trip {1e3 * s.latency_s:6.1f} ms")
    print(f"final pose x {robot.pose[0]:.2f} y {robot.pose[1]:.2f} yaw {robot.pose[2]:.2f}")
    return steps


if __name__ == "__main__":
    sys.exit(cli.run(main))
