"""How much finetuning forgets of pretraining: the paper's policy-change measures.

Two numbers per finetuning run (paper, "Alleviation of Unlearning of PT Policy" and its table):

* **KL from the pretrained policy**, averaged over the finetuning steps where the policy acts
  (not the uniform seed actions, whose policy has not changed yet): both policies are
  DDPG's Gaussian N(μ(s), σ²) with the run's exploration σ, so KL = ‖μ_FT(s) − μ_PT(s)‖² / 2σ²,
  with μ_PT the actor frozen as the snapshot left it. With Self-Reference both actors read the
  references the finetuning agent retrieved for s (the frozen policy has no retrieval of its own).
* **Intrinsic return at 10k finetuning steps over the average pretraining intrinsic return**: the
  intrinsic return of an episode is the sum of the method's reward over its transitions, computed
  when it ends (by the reward model of that moment: the snapshot's, in finetuning). Pretraining
  averages it over the episodes that end after the seed frames and stores it in each snapshot.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from selfref.agents.ddpg import DDPG, Actor
from selfref.envs import Env
from selfref.replay import Batch
from selfref.sr.module import SelfReference


class IntrinsicReturn:
    """Collects an episode's transitions; at its end, sums the method's reward over them."""

    def __init__(self, reward_fn: Callable[[Batch], Tensor], device: torch.device) -> None:
        self.reward_fn, self.device = reward_fn, device
        self._steps: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = []
        #: Over the episodes counted with `end_episode(count=True)`.
        self.total, self.episodes = 0.0, 0

    def add(
        self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, skill: np.ndarray | None
    ) -> None:
        self._steps.append((obs, action, next_obs, skill))

    def end_episode(self, count: bool = True) -> float | None:
        """The finished episode's intrinsic return (None if it had no steps)."""
        steps, self._steps = self._steps, []
        if not steps:
            return None

        def t(i: int) -> Tensor:
            return torch.as_tensor(np.stack([np.asarray(s[i]) for s in steps]), device=self.device)

        n = len(steps)
        extras = {"skill": t(3)} if steps[0][3] is not None else {}
        batch = Batch(
            obs=t(0),
            action=t(1),
            reward=torch.zeros(n, 1, device=self.device),
            discount=torch.ones(n, 1, device=self.device),
            next_obs=t(2),
            extras=extras,
            next_extras=dict(extras),
        )
        with torch.no_grad():
            value = float(self.reward_fn(batch).sum())
        if count:
            self.total += value
            self.episodes += 1
        return value

    @property
    def mean(self) -> float | None:
        return self.total / self.episodes if self.episodes else None

    def state_dict(self) -> dict[str, Any]:
        # The episode so far travels too: a stop signal checkpoints mid-episode.
        return {"total": self.total, "episodes": self.episodes, "steps": list(self._steps)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.total, self.episodes = float(state["total"]), int(state["episodes"])
        self._steps = list(state.get("steps", []))


class PolicyDrift:
    """KL of the finetuning policy from the frozen pretrained one, step by step."""

    def __init__(self, actor: Actor) -> None:
        self.frozen = copy.deepcopy(actor).requires_grad_(False).eval()
        self.total, self.steps = 0.0, 0
        self.episode_total, self.episode_steps = 0.0, 0

    def step(
        self, actor: Actor, obs: Tensor, skill: Tensor | None, refs: Tensor | None, std: float
    ) -> float:
        with torch.inference_mode():
            gap = actor(obs, skill, refs) - self.frozen(obs, skill, refs)
            kl = float(gap.square().sum()) / (2.0 * std**2)
        self.total += kl
        self.steps += 1
        self.episode_total += kl
        self.episode_steps += 1
        return kl

    def end_episode(self) -> float | None:
        """The finished episode's mean KL."""
        if not self.episode_steps:
            return None
        mean = self.episode_total / self.episode_steps
        self.episode_total, self.episode_steps = 0.0, 0
        return mean

    @property
    def mean(self) -> float | None:
        return self.total / self.steps if self.steps else None

    def state_dict(self) -> dict[str, Any]:
        # The frozen actor is the snapshot's, which the run reloads; only the sums travel (the
        # episode's too: a stop signal checkpoints mid-episode).
        return {
            "total": self.total,
            "steps": self.steps,
            "episode_total": self.episode_total,
            "episode_steps": self.episode_steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.total, self.steps = float(state["total"]), int(state["steps"])
        self.episode_total = float(state.get("episode_total", 0.0))
        self.episode_steps = int(state.get("episode_steps", 0))


def policy_intrinsic_returns(
    agent: DDPG,
    sr: SelfReference | None,
    env: Env,
    reward_fn: Callable[[Batch], Tensor],
    episodes: int,
    step: int,
) -> list[float]:
    """The intrinsic returns of `episodes` episodes played by the agent's policy as it is, with
    its exploration noise at `step` (and with SR its retrieval from the memory as it is: nothing
    is stored, the query module is not trained), each scored by `reward_fn` when it ends, as
    `IntrinsicReturn` scores the finetuning episode at `forgetting_step`. Right after a
    finetuning run loads its snapshot this is the pretrained policy's own intrinsic return under
    the snapshot's reward model: the forgetting measure's second normaliser (docs/fidelity.md).
    A method's skill comes from its own hooks, as in the loop (`init_meta` at each episode's
    start, `update_meta` before each action): the caller puts the method in finetuning mode
    first (`start_finetune`) for the finetuning skill."""
    if not agent.policy_acts(step):
        raise ValueError(f"step {step} is in the uniform seed phase: the policy does not act")
    scorer = IntrinsicReturn(reward_fn, agent.device)
    returns: list[float] = []
    for _ in range(episodes):
        meta = agent.method.init_meta() if agent.method is not None else {}
        skill = meta.get("skill")
        time_step = env.reset()
        if sr is not None:
            sr.begin_episode()
        while not time_step.last():
            obs = time_step.observation
            if agent.method is not None:
                meta = agent.method.update_meta(meta, step, time_step)
                skill = meta.get("skill")
            keys = None
            if sr is not None:
                keys, _ = sr.retrieve(obs, skill, explore=True, store=False, record=False)
            action = agent.act(obs, meta, step, eval_mode=False, extra_keys=keys)
            time_step = env.step(action)
            scorer.add(obs, action, time_step.observation, skill)
        value = scorer.end_episode(count=False)
        assert value is not None
        returns.append(value)
    return returns
