"""A tabletop pick-and-place world: the manipulation counterpart of `cast_jax.sim`.

Library entry points:
  * `generate_scene(seed, ...)`, `Renderer(scene, image_size)`, `gripper.step(scene, state, action)`:
    scenes, frames and the arm under 7-D Bridge delta actions (conventions in `constants`).
  * `goals.parse(scene, instruction)` / `goals.describe(scene, goal)` and `planner.plan(scene, state, goal)`:
    the privileged oracle for any pick or put instruction, counterfactual ones included.
  * `evaluation.run_evaluation(policy, tasks=None, trials=10, seed=0)`: the 12 closed-loop tasks.
  * `dataset.write_dataset(out_dir, episodes, ...)`: scripted demonstrations in the Bridge RLDS layout.

The two command-line modules (`evaluation`, `dataset`) are not imported here, so `python -m` runs them cleanly.
"""

from cast_jax.tabletop.render import Renderer
from cast_jax.tabletop.scene import Scene, generate_scene
from cast_jax.tabletop.tasks import TASKS, build_trial

__all__ = ["TASKS", "Renderer", "Scene", "build_trial", "generate_scene"]
