"""ExORL's point-mass maze: reach one of four targets in a four-room arena.

The model (`assets/point_mass_maze.xml`) is dm_control's planar point mass in a ±0.3 arena with a
cross-shaped wall; the mass starts in the top-left room and must go round the wall's arms to
reach the other rooms. Differences from ExORL's code, both deliberate: the start position is
drawn with the task's RNG (ExORL used the global numpy RNG, so its seed did not control it), and
one model file serves all four tasks, the target geom being moved per task.
"""

from __future__ import annotations

import collections
from importlib import resources

import dm_env
import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from dm_control.suite import base, common
from dm_control.utils import rewards

TASKS: tuple[str, ...] = (
    "reach_top_left",
    "reach_top_right",
    "reach_bottom_left",
    "reach_bottom_right",
)

TARGETS: dict[str, tuple[float, float]] = {
    "reach_top_left": (-0.15, 0.15),
    "reach_top_right": (0.15, 0.15),
    "reach_bottom_left": (-0.15, -0.15),
    "reach_bottom_right": (0.15, -0.15),
}
# Start box: uniform in the top-left room, away from the walls.
START_LOW = (-0.29, 0.15)
START_HIGH = (-0.15, 0.29)

_TIME_LIMIT = 20.0  # seconds; 1000 steps at the physics timestep of 0.02 s


def model_xml() -> str:
    return resources.files("selfref.envs").joinpath("assets/point_mass_maze.xml").read_text()


class PointMassMaze(base.Task):
    """reward = tolerance(distance to target, (0, r), margin r) · (control_reward + 4) / 5.

    r is the target's radius (0.015) and control_reward the mean over the two actuators of
    tolerance(control, margin 1, value 0 at the margin, quadratic), as in dm_control point_mass.
    """

    def initialize_episode(self, physics: mujoco.Physics) -> None:
        physics.named.data.qpos[["root_x", "root_y"]] = self.random.uniform(START_LOW, START_HIGH)
        super().initialize_episode(physics)

    def get_observation(self, physics: mujoco.Physics) -> collections.OrderedDict:
        obs = collections.OrderedDict()
        obs["position"] = physics.position()
        obs["velocity"] = physics.velocity()
        return obs

    def get_reward(self, physics: mujoco.Physics) -> float:
        radius = physics.named.model.geom_size["target", 0]
        offset = physics.named.data.geom_xpos["target"] - physics.named.data.geom_xpos["pointmass"]
        near_target = rewards.tolerance(np.linalg.norm(offset), bounds=(0.0, radius), margin=radius)
        control_reward = rewards.tolerance(
            physics.control(), margin=1, value_at_margin=0, sigmoid="quadratic"
        ).mean()
        return float(near_target * (control_reward + 4) / 5)


def load(task: str, seed: int) -> dm_env.Environment:
    """A maze environment whose start position is drawn from the task's RNG, seeded by `seed`."""
    if task not in TARGETS:
        raise KeyError(task)
    physics = mujoco.Physics.from_xml_string(model_xml(), common.ASSETS)
    physics.named.model.geom_pos["target"][:2] = TARGETS[task]  # a model constant per task
    return control.Environment(physics, PointMassMaze(random=seed), time_limit=_TIME_LIMIT)
