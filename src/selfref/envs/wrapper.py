"""One environment interface for every domain, as URLB's `dmc.make` pipeline presents it.

The agent sees flat float32 observations, actions in [-1, 1]^action_dim and optional action
repeat, whatever the underlying dm_control environment (suite `control.Environment` or
manipulation `composer.Environment`) looks like.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import dm_env
import mujoco
import numpy as np
from dm_env import specs


class TimeStep(NamedTuple):
    """An immutable step: reward and discount are plain floats, never None."""

    step_type: dm_env.StepType
    reward: float
    discount: float
    observation: np.ndarray

    def first(self) -> bool:
        return self.step_type == dm_env.StepType.FIRST

    def mid(self) -> bool:
        return self.step_type == dm_env.StepType.MID

    def last(self) -> bool:
        return self.step_type == dm_env.StepType.LAST


def _flat_dim(spec: Any) -> int:
    """Size of a (possibly nested-dict) observation spec once flattened."""
    if isinstance(spec, dict):
        return sum(_flat_dim(s) for s in spec.values())
    return int(np.prod(spec.shape, dtype=np.int64))


def _flatten(observation: Any) -> np.ndarray:
    """Concatenate a dm_control observation dict, in its own order, into float32."""
    if isinstance(observation, dict):
        parts = [np.asarray(v, dtype=np.float32).ravel() for v in observation.values()]
        return np.concatenate(parts) if parts else np.zeros(0, np.float32)
    return np.asarray(observation, dtype=np.float32).ravel()


class Env:
    """A dm_control environment behind the interface the training loop is written against.

    Actions are clipped to [-1, 1] and mapped affinely onto the underlying action bounds (as
    dm_control's `action_scale` wrapper in URLB). With `action_repeat > 1` one `step` runs the
    action that many times: rewards are summed and discounts multiplied, stopping early at the
    episode's end, so an episode of T underlying steps takes ceil(T / action_repeat) steps.
    """

    def __init__(
        self,
        env: dm_env.Environment,
        task_name: str,
        action_repeat: int = 1,
        random_state: np.random.RandomState | None = None,
    ) -> None:
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        self._env = env
        self.task_name = task_name
        self.action_repeat = int(action_repeat)
        self._random = random_state if random_state is not None else _task_random(env)

        inner = env.action_spec()
        self._low = np.broadcast_to(np.asarray(inner.minimum, np.float64), inner.shape).copy()
        self._high = np.broadcast_to(np.asarray(inner.maximum, np.float64), inner.shape).copy()
        self.action_dim = int(np.prod(inner.shape))
        self.obs_dim = _flat_dim(env.observation_spec())
        self._observation_spec = specs.Array((self.obs_dim,), np.float32, "observation")
        self._action_spec = specs.BoundedArray(
            (self.action_dim,), np.float32, minimum=-1.0, maximum=1.0, name="action"
        )

    @property
    def max_episode_steps(self) -> int:
        """Steps of this wrapper in a full episode (the dm_control time limit; 1000 underlying
        steps when the limit is unknown)."""
        limit = getattr(self._env, "_step_limit", 1000)
        limit = 1000 if limit is None or not math.isfinite(limit) else limit
        return math.ceil(math.ceil(limit) / self.action_repeat)

    # --- dm_env-like verbs -------------------------------------------------------------------

    def reset(self) -> TimeStep:
        ts = self._env.reset()
        return TimeStep(dm_env.StepType.FIRST, 0.0, 1.0, _flatten(ts.observation))

    def step(self, action: np.ndarray) -> TimeStep:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(
                f"{self.task_name}: action shape {action.shape}, expected ({self.action_dim},)"
            )
        scaled = self._low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (self._high - self._low)
        reward, discount = 0.0, 1.0
        for _ in range(self.action_repeat):
            ts = self._env.step(scaled)
            if ts.first():  # stepped past the end: dm_env reset the episode itself
                return TimeStep(ts.step_type, 0.0, 1.0, _flatten(ts.observation))
            reward += float(ts.reward or 0.0)
            discount *= 1.0 if ts.discount is None else float(ts.discount)
            if ts.last():
                break
        return TimeStep(ts.step_type, reward, discount, _flatten(ts.observation))

    def observation_spec(self) -> specs.Array:
        return self._observation_spec

    def action_spec(self) -> specs.BoundedArray:
        return self._action_spec

    # --- access for tests, reward checks and resumption --------------------------------------

    @property
    def physics(self) -> Any:
        """The dm_control physics: read or set the state to check rewards against formulas."""
        return self._env.physics

    @property
    def task(self) -> Any:
        """The underlying dm_control task (its `get_reward(physics)` is the reward)."""
        return self._env.task

    @property
    def unwrapped(self) -> dm_env.Environment:
        """The wrapped dm_control environment: dict observations, unscaled actions."""
        return self._env

    def get_rng_state(self) -> dict[str, Any]:
        """The task RNG's state as JSON-able primitives, so a resumed run resets identically."""
        return random_state_to_dict(self._random)

    def set_rng_state(self, state: dict[str, Any]) -> None:
        """Restore in place: the task and the environment hold the same RandomState object."""
        random_state_from_dict(self._random, state)

    def get_state(self) -> dict[str, Any]:
        """The episode in progress, for a checkpoint taken mid-episode (on a stop signal):
        MuJoCo's full integration state (positions, velocities, actuators, controls, the
        solver's warm start, time) and the suite's step count."""
        physics = self._env.physics
        model, data = physics.model.ptr, physics.data.ptr
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(model, spec), np.float64)
        mujoco.mj_getState(model, data, state, spec)
        return {"physics": state, "step_count": getattr(self._env, "_step_count", None)}

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue the episode `get_state` saved. The reset sets up what an episode needs
        outside the physics (composer's observation buffers and hooks); it draws from the
        task RNG, so restore that (`set_rng_state`) afterwards."""
        self._env.reset()
        physics = self._env.physics
        model, data = physics.model.ptr, physics.data.ptr
        saved = np.asarray(state["physics"], np.float64)
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        if saved.shape != (mujoco.mj_stateSize(model, spec),):
            raise ValueError(f"{self.task_name}: saved physics state of shape {saved.shape}")
        mujoco.mj_setState(model, data, saved, spec)
        mujoco.mj_forward(model, data)  # the derived quantities the next step starts from
        if state.get("step_count") is not None:
            self._env._step_count = int(state["step_count"])

    def __repr__(self) -> str:
        return (
            f"Env({self.task_name!r}, obs_dim={self.obs_dim}, action_dim={self.action_dim}, "
            f"action_repeat={self.action_repeat})"
        )


def random_state_to_dict(random: np.random.RandomState) -> dict[str, Any]:
    """A RandomState's state as JSON-able primitives (for checkpoints)."""
    name, keys, pos, has_gauss, cached_gaussian = random.get_state(legacy=True)
    return {
        "name": str(name),
        "keys": [int(k) for k in keys],
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "cached_gaussian": float(cached_gaussian),
    }


def random_state_from_dict(random: np.random.RandomState, state: dict[str, Any]) -> None:
    """Restore `random_state_to_dict`'s state in place."""
    keys = np.asarray(state["keys"], dtype=np.uint32)
    random.set_state(
        (
            str(state["name"]),
            keys,
            int(state["pos"]),
            int(state["has_gauss"]),
            float(state["cached_gaussian"]),
        )
    )


def _task_random(env: dm_env.Environment) -> np.random.RandomState:
    """The RandomState that seeds episodes: composer keeps it on the env, the suite on the task."""
    random_state = getattr(env, "random_state", None)  # composer.Environment
    if isinstance(random_state, np.random.RandomState):
        return random_state
    return env.task.random  # suite base.Task
