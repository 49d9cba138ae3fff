"""Jaco reach: URLB's four fixed-target variants of dm_control's manipulation `Reach`.

As in URLB (`custom_dmc_tasks/jaco.py`, `_reach(..., use_site=False)`), the target is a Duplo
brick, placed on the table at (±0.09, ±0.09) with a random rotation about z and left to settle,
and carrying the target site at its origin. The reward is dm_control's: tolerance(distance(hand
pinch site, target site), bounds (0, 0.05), margin 0.05). The brick is a free body, so the arm can
push it (and the target) around, as in URLB. The 55-d state observation is dm_control's
PERFECT_FEATURES set: arm joint pos (sin, cos) / vel / torque, hand joint pos / vel, pinch-site
position and rotation matrix, and the brick's position, orientation and linear/angular velocity.
Control timestep 0.04 s, 10 s episodes: 250 steps.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import dm_env
from dm_control import composer
from dm_control.entities import props
from dm_control.manipulation import reach as dm_reach
from dm_control.manipulation.shared import (
    arenas,
    constants,
    observations,
    robots,
    workspaces,
)

TASKS: tuple[str, ...] = (
    "reach_top_left",
    "reach_top_right",
    "reach_bottom_left",
    "reach_bottom_right",
)

_TIME_LIMIT = 10.0  # seconds
_PROP_Z_OFFSET = 0.001  # keeps the brick off the table before it settles (dm_control's value)
_TARGET_XY: dict[str, tuple[float, float]] = {
    "reach_top_left": (-0.09, 0.09),
    "reach_top_right": (0.09, 0.09),
    "reach_bottom_left": (-0.09, -0.09),
    "reach_bottom_right": (0.09, -0.09),
}
# Where the hand's tool centre point starts (dm_control's Duplo workspace, kept by URLB).
_TCP_BOX = workspaces.BoundingBox(lower=(-0.1, -0.1, 0.2), upper=(0.1, 0.1, 0.4))


class _Workspace(NamedTuple):
    """The fields dm_control's `Reach` reads from its workspace."""

    target_bbox: workspaces.BoundingBox
    tcp_bbox: workspaces.BoundingBox
    arm_offset: tuple[float, float, float]


class JacoReach(dm_reach.Reach):
    """dm_control's `Reach` with a degenerate target box, plus handles for tests."""

    @property
    def prop(self) -> Any:
        """The Duplo brick that carries the target."""
        return self._prop

    @property
    def target_site(self) -> Any:
        """The MJCF site whose position is the target."""
        return self._target


def make_task(task: str) -> JacoReach:
    x, y = _TARGET_XY[task]
    target = workspaces.BoundingBox(lower=(x, y, _PROP_Z_OFFSET), upper=(x, y, _PROP_Z_OFFSET))
    settings = observations.PERFECT_FEATURES
    brick = props.Duplo(
        observable_options=observations.make_options(settings, observations.FREEPROP_OBSERVABLES)
    )
    return JacoReach(
        arena=arenas.Standard(),
        arm=robots.make_arm(obs_settings=settings),
        hand=robots.make_hand(obs_settings=settings),
        prop=brick,
        obs_settings=settings,
        workspace=_Workspace(target, _TCP_BOX, robots.ARM_OFFSET),
        control_timestep=constants.CONTROL_TIMESTEP,
    )


def load(task: str, seed: int) -> dm_env.Environment:
    """A jaco reach environment whose episode RNG is seeded by `seed`."""
    if task not in _TARGET_XY:
        raise KeyError(task)
    return composer.Environment(
        make_task(task),
        time_limit=_TIME_LIMIT,
        random_state=seed,
        strip_singleton_obs_buffer_dim=True,
    )
