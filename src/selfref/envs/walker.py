"""Walker: stand, walk and run are stock dm_control; flip is URLB's custom task.

URLB's `custom_dmc_tasks/walker.xml` is the stock dm_control walker model (only its include
paths differ), so every task here uses the stock model and the stock `PlanarWalker` task.
"""

from __future__ import annotations

import dm_env
import mujoco
from dm_control.rl import control
from dm_control.suite import walker as dm_walker
from dm_control.utils import rewards

TASKS: tuple[str, ...] = ("stand", "walk", "run", "flip")

# URLB's walker.py: spin (angular momentum about the torso) above which the move reward is 1.
_SPIN_SPEED = 5.0
_TIME_LIMIT = 25.0  # seconds; 1000 steps at the stock control timestep of 0.025 s
_CONTROL_TIMESTEP = 0.025


class Flip(dm_walker.PlanarWalker):
    """URLB's walker_flip: stay standing while spinning forward about the torso.

    reward = standing · (5 · move + 1) / 6 with standing the stock stand reward and
    move = tolerance(L_y, bounds (5, inf), margin 5, linear, 0 at the margin), where L_y is the
    y component (the walker's rotation axis; + is a forward flip) of the angular momentum of the
    torso's subtree about its centre of mass.
    """

    def __init__(self, random: int | None = None) -> None:
        super().__init__(move_speed=0, random=random)  # move_speed 0: the parent gives standing

    def get_reward(self, physics: dm_walker.Physics) -> float:
        standing = super().get_reward(physics)
        move = rewards.tolerance(
            angular_momentum(physics),
            bounds=(_SPIN_SPEED, float("inf")),
            margin=_SPIN_SPEED,
            value_at_margin=0,
            sigmoid="linear",
        )
        return float(standing * (5 * move + 1) / 6)


def angular_momentum(physics: dm_walker.Physics) -> float:
    """Torso-subtree angular momentum about y, recomputed so it never reads a stale buffer."""
    mujoco.mj_subtreeVel(physics.model.ptr, physics.data.ptr)
    return float(physics.named.data.subtree_angmom["torso"][1])


def load(task: str, seed: int) -> dm_env.Environment:
    """A walker environment with the task's RNG seeded by `seed`."""
    if task == "flip":
        physics = dm_walker.Physics.from_xml_string(*dm_walker.get_model_and_assets())
        return control.Environment(
            physics, Flip(random=seed), time_limit=_TIME_LIMIT, control_timestep=_CONTROL_TIMESTEP
        )
    if task not in TASKS:
        raise KeyError(task)
    return dm_walker.SUITE[task](random=seed)
