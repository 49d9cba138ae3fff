"""Quadruped: walk and run are stock dm_control; stand and jump are URLB's custom tasks.

URLB's `custom_dmc_tasks/quadruped.xml` is identical to dm_control's stock quadruped model
(already with the `center_of_mass` subtreecom sensor that jump reads), so all four tasks build
the stock model through `dm_control.suite.quadruped.make_model`. URLB sizes the floor of stand
and jump as for walk (time limit × walk speed = 10 m); run keeps the stock 100 m floor. All four
share the stock 78-d observation and the random initial orientation of the stock `Move` task.
"""

from __future__ import annotations

import dm_env
from dm_control.rl import control
from dm_control.suite import common
from dm_control.suite import quadruped as dm_quadruped
from dm_control.utils import rewards

TASKS: tuple[str, ...] = ("walk", "run", "stand", "jump")

_TIME_LIMIT = 20.0  # seconds; 1000 steps at the control timestep of 0.02 s
_CONTROL_TIMESTEP = 0.02
_WALK_SPEED = 0.5
_RUN_SPEED = 5.0
_JUMP_HEIGHT = 1.0  # centre-of-mass height above which the jump term is 1


def upright_reward(physics: dm_quadruped.Physics) -> float:
    """1 when the torso's z axis points up, falling linearly to 0 when upside down."""
    return float(
        rewards.tolerance(
            physics.torso_upright(),
            bounds=(1.0, float("inf")),
            sigmoid="linear",
            margin=2.0,
            value_at_margin=0,
        )
    )


def com_height(physics: dm_quadruped.Physics) -> float:
    """Height of the whole body's centre of mass (the torso subtree's `subtreecom` sensor)."""
    return float(physics.named.data.sensordata["center_of_mass"][2])


class Stand(dm_quadruped.Move):
    """URLB's quadruped_stand: the upright reward only."""

    def __init__(self, random: int | None = None) -> None:
        super().__init__(desired_speed=0.0, random=random)

    def get_reward(self, physics: dm_quadruped.Physics) -> float:
        return upright_reward(physics)


class Jump(dm_quadruped.Move):
    """URLB's quadruped_jump: upright · tolerance(com height, ≥ 1, margin 1, 0.5 at the margin)."""

    def __init__(self, random: int | None = None) -> None:
        super().__init__(desired_speed=0.0, random=random)

    def get_reward(self, physics: dm_quadruped.Physics) -> float:
        jump_up = rewards.tolerance(
            com_height(physics),
            bounds=(_JUMP_HEIGHT, float("inf")),
            margin=_JUMP_HEIGHT,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return upright_reward(physics) * float(jump_up)


def load(task: str, seed: int) -> dm_env.Environment:
    """A quadruped environment with the task's RNG seeded by `seed`."""
    if task == "walk":
        return dm_quadruped.SUITE["walk"](random=seed)
    if task == "run":
        return dm_quadruped.SUITE["run"](random=seed)
    factories = {"stand": Stand, "jump": Jump}
    if task not in factories:
        raise KeyError(task)
    xml = dm_quadruped.make_model(floor_size=_TIME_LIMIT * _WALK_SPEED)
    physics = dm_quadruped.Physics.from_xml_string(xml, common.ASSETS)
    return control.Environment(
        physics,
        factories[task](random=seed),
        time_limit=_TIME_LIMIT,
        control_timestep=_CONTROL_TIMESTEP,
    )
