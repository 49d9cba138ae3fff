"""A tiny stand-in for `selfref.envs.Env`: loop tests exercise the loop, not MuJoCo.

A point in the plane with velocity (the shape of point_mass_maze: 4-d observation, 2-d action)
whose episodes are `length` underlying steps. The reward is 1 inside a goal disc, else 0, so
returns differ between policies. It has everything the loop uses: action repeat, a seeded
reset, and the RNG and episode state a checkpoint saves.
"""

from __future__ import annotations

import math
from typing import Any

import dm_env
import numpy as np
import pytest

from selfref.envs import TimeStep
from selfref.envs.wrapper import random_state_from_dict, random_state_to_dict

GOAL = np.array([0.5, 0.5])


class FakeEnv:
    obs_dim = 4
    action_dim = 2

    def __init__(self, task: str, seed: int, action_repeat: int = 1, length: int = 100) -> None:
        self.task_name, self.action_repeat, self.length = task, int(action_repeat), length
        self._random = np.random.RandomState(seed)
        self._pos, self._vel, self._t = np.zeros(2), np.zeros(2), 0

    @property
    def max_episode_steps(self) -> int:
        return math.ceil(self.length / self.action_repeat)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._pos, self._vel]).astype(np.float32)

    def reset(self) -> TimeStep:
        self._pos = self._random.uniform(-0.3, 0.3, 2)
        self._vel, self._t = np.zeros(2), 0
        return TimeStep(dm_env.StepType.FIRST, 0.0, 1.0, self._obs())

    def step(self, action: np.ndarray) -> TimeStep:
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        assert action.shape == (self.action_dim,)
        reward = 0.0
        for _ in range(self.action_repeat):
            self._vel = 0.9 * self._vel + 0.05 * action
            self._pos = np.clip(self._pos + self._vel, -1.0, 1.0)
            self._t += 1
            reward += float(np.linalg.norm(self._pos - GOAL) < 0.2)
            if self._t >= self.length:
                return TimeStep(dm_env.StepType.LAST, reward, 1.0, self._obs())
        return TimeStep(dm_env.StepType.MID, reward, 1.0, self._obs())

    def get_rng_state(self) -> dict[str, Any]:
        return random_state_to_dict(self._random)

    def set_rng_state(self, state: dict[str, Any]) -> None:
        random_state_from_dict(self._random, state)

    def get_state(self) -> dict[str, Any]:
        return {"pos": self._pos.tolist(), "vel": self._vel.tolist(), "t": self._t}

    def set_state(self, state: dict[str, Any]) -> None:
        self._pos, self._vel = np.array(state["pos"]), np.array(state["vel"])
        self._t = int(state["t"])


@pytest.fixture
def fake_env(monkeypatch: pytest.MonkeyPatch) -> type[FakeEnv]:
    """Every `envs.make` in this test builds a `FakeEnv` (100-step episodes) instead."""
    monkeypatch.setattr(
        "selfref.envs.make", lambda task, seed, action_repeat=1: FakeEnv(task, seed, action_repeat)
    )
    return FakeEnv
