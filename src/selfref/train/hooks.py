"""What the training loop calls at its named points: everything beyond act, step, store, update.

`Workspace._train` is the loop; a `Hook` adds behaviour at the points below without editing it.
Three ship with selfref, and run in this order at each point:

- `MethodSkills`: a URL method's skill logic (the episode's skill, its resampling, the
  finetuning skill choice by search or regression);
- `SelfReferenceHook`: SR's act-time retrieval and its memory of finished episodes;
- `ForgettingProbes`: the intrinsic return of the policy's episodes and its KL drift from the
  pretrained policy (`selfref.train.forgetting`), measured on forked generators.

One frame, with the points (▸) in order (`start` comes once, before the first)::

    ▸ episode_start      (after a reset)
    ▸ before_act         skills resample; SR retrieves key ids for the state
      act, env step, store the transition, count the step
    ▸ after_step         SR's PPO bookkeeping; the probes see the transition; finetune skills
      update (every update_every_steps after the seed frames)
      at the episode's last step:
    ▸ final_state        SR's key ids for the final state (n-step targets), memory append
      store the final state
    ▸ episode_end        skill search by return; the probes' episode values
      log, check, snapshot, checkpoint, reset

Evaluation episodes call only `before_eval_act`, before each action: evaluation stores nothing.
Results depend on the order of random draws, so a hook draws from the run's streams only where
the reference loop does (the probes fork theirs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from selfref.agents import DDPG
from selfref.agents.base import Meta, URLMethod
from selfref.envs.wrapper import TimeStep
from selfref.replay import Batch, ReplayBuffer
from selfref.sr import SelfReference
from selfref.sr.module import ppo_iterations
from selfref.train.forgetting import IntrinsicReturn, PolicyDrift, own_references

Metrics = dict[str, float]


@dataclass
class Episode:
    """The loop's state within an episode, shared with the hooks."""

    time_step: TimeStep  # the state the agent acts in next
    meta: Meta = field(default_factory=dict)  # the skill (competence-based methods)
    reward: float = 0.0
    steps: int = 0
    #: Stored with the step's transition (and with the final state): SR's key ids.
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    #: What the agent's extra input reads when it acts (`DDPG.act`'s `extra_keys`).
    keys: np.ndarray | None = None

    def advance(self, next_step: TimeStep) -> None:
        self.time_step = next_step
        self.reward += next_step.reward
        self.steps += 1


class Hook:
    """Behaviour at the loop's named points; every default does nothing. Points that return
    metrics return {} or a dict the loop checks for non-finite values and logs."""

    def start(self, step: int) -> None:
        """Before the first step of this process: at the run's start and on every resume."""

    def episode_start(self, ep: Episode) -> None:
        """After a reset (not for an episode a checkpoint resumes)."""

    def before_act(self, ep: Episode, step: int) -> Metrics:
        """Before the agent acts in `ep.time_step` at `step`."""
        return {}

    def after_step(
        self, ep: Episode, action: np.ndarray, next_step: TimeStep, step: int
    ) -> Metrics:
        """After the transition from `ep.time_step` is stored; `step` counts it."""
        return {}

    def final_state(self, ep: Episode) -> Metrics:
        """At the episode's last step, before its final state is stored with `ep.extras`."""
        return {}

    def episode_end(self, ep: Episode, step: int) -> Metrics:
        """After the final state is stored, before the episode's row is logged."""
        return {}

    def before_eval_act(self, ep: Episode) -> None:
        """Before the agent acts in an evaluation episode (which stores nothing)."""


class MethodSkills(Hook):
    """A URL method's skill hooks (`URLMethod.init_meta` … `finetune_step`)."""

    def __init__(
        self, method: URLMethod, replay: ReplayBuffer, finetune: bool, seed_steps: int
    ) -> None:
        self.method, self.replay = method, replay
        self.finetune, self.seed_steps = finetune, seed_steps

    def start(self, step: int) -> None:
        if self.finetune:
            self.method.start_finetune(self.seed_steps)

    def episode_start(self, ep: Episode) -> None:
        ep.meta = self.method.init_meta()

    def before_act(self, ep: Episode, step: int) -> Metrics:
        ep.meta = self.method.update_meta(ep.meta, step, ep.time_step)
        return {}

    def after_step(
        self, ep: Episode, action: np.ndarray, next_step: TimeStep, step: int
    ) -> Metrics:
        if self.finetune:
            self.method.finetune_step(self.replay, step)
        return {}

    def episode_end(self, ep: Episode, step: int) -> Metrics:
        self.method.observe_episode(ep.meta, ep.reward)
        return {}


class SelfReferenceHook(Hook):
    """SR's part of the loop: key ids retrieved for each state the agent acts in (stored with
    the transition), the query module's PPO steps, and each finished episode appended to the
    memory. Evaluation retrieves without storing or training."""

    def __init__(
        self,
        sr: SelfReference,
        pretrain: bool,
        train_steps: int,
        ppo_num_steps: int,
        reward_fn: Callable[[Batch], torch.Tensor],
    ) -> None:
        """The query module's PPO learning rate anneals over the run's query steps: half of
        pretraining's (with the method's reward, `reward_fn`), all of finetuning's."""
        self.sr = sr
        if pretrain:
            sr.set_reward_fn(reward_fn)
            if sr.query is not None:
                sr.query.num_iterations = ppo_iterations(train_steps // 2, ppo_num_steps)
        else:
            sr.start_finetune(ppo_iterations(train_steps, ppo_num_steps))

    def episode_start(self, ep: Episode) -> None:
        self.sr.begin_episode()

    def before_act(self, ep: Episode, step: int) -> Metrics:
        ids, metrics = self.sr.retrieve(ep.time_step.observation, ep.meta.get("skill"))
        self._set_keys(ep, ids)
        return metrics

    def after_step(
        self, ep: Episode, action: np.ndarray, next_step: TimeStep, step: int
    ) -> Metrics:
        obs, reward = ep.time_step.observation, next_step.reward
        return self.sr.record(obs, action, next_step.observation, reward, next_step.last())

    def final_state(self, ep: Episode) -> Metrics:
        # The final state's references, for the n-step targets; it is not a query step.
        ids, _ = self.sr.retrieve(ep.time_step.observation, ep.meta.get("skill"), record=False)
        self._set_keys(ep, ids)
        return self.sr.end_episode()

    def before_eval_act(self, ep: Episode) -> None:
        ep.keys, _ = self.sr.retrieve(
            ep.time_step.observation, ep.meta.get("skill"), explore=False, store=False
        )

    def _set_keys(self, ep: Episode, ids: np.ndarray | None) -> None:
        ep.extras = self.sr.transition_extras(ids)
        ep.keys = ep.extras.get("sr_keys")


class ForgettingProbes(Hook):
    """The forgetting measures (`selfref.train.forgetting`) fed from the loop: pretraining
    tracks the mean intrinsic return of its episodes (snapshots carry it); finetuning with
    `forgetting=true` also measures each acting step's KL from the pretrained policy, and keeps
    the intrinsic return of the episode at `forgetting_step`. Everything runs on forked
    generators: measuring does not change the run."""

    def __init__(
        self,
        agent: DDPG,
        reward_fn: Callable[[Batch], torch.Tensor],
        pretrain: bool,
        forgetting: bool,
        forgetting_step: int,
        seed_steps: int,
        own: SelfReference | None = None,
    ) -> None:
        self.agent = agent
        #: The snapshot's own retrieval (the diagnostic `forgetting_own_retrieval`).
        self.own = own
        self.pretrain, self.forgetting = pretrain, forgetting
        self.forgetting_step, self.seed_steps = forgetting_step, seed_steps
        self.intrinsic = IntrinsicReturn(reward_fn, agent.device)
        #: The KL probe holds the actor as the snapshot left it (finetuning only).
        self.drift = PolicyDrift(agent.actor) if forgetting else None
        self.at: dict[str, Any] | None = None  # the episode at forgetting_step

    def before_act(self, ep: Episode, step: int) -> Metrics:
        agent = self.agent
        if self.drift is None or not agent.policy_acts(step):
            return {}
        with self._forked_rng():  # the `noise` ablation draws its reference vector anew
            obs = torch.as_tensor(ep.time_step.observation, device=agent.device).unsqueeze(0)
            refs = agent.extra.act_inputs(ep.keys, evaluating=False) if agent.extra else None
            own_refs = None
            if self.own is not None:
                own_refs = own_references(self.own, ep.time_step.observation, ep.meta.get("skill"))
            std = agent.stddev(step)
            self.drift.step(agent.actor, obs, agent._skill_tensor(ep.meta), refs, std, own_refs)
        return {}

    def after_step(
        self, ep: Episode, action: np.ndarray, next_step: TimeStep, step: int
    ) -> Metrics:
        obs, skill = ep.time_step.observation, ep.meta.get("skill")
        self.intrinsic.add(obs, action, next_step.observation, skill)
        return {}

    def episode_end(self, ep: Episode, step: int) -> Metrics:
        metrics: Metrics = {}
        with self._forked_rng():
            value = self.intrinsic.end_episode(count=self.pretrain and step > self.seed_steps)
        if value is not None:
            metrics["train/intr_return"] = value
            due = self.forgetting and step >= self.forgetting_step
            if due and self.at is None:
                self.at = {"step": step, "intr_return": value}
        if self.drift is not None:
            for part, value in self.drift.end_episode().items():
                metrics["forget/kl" if part == "kl" else f"forget/kl_{part}"] = value
        return metrics

    def result(self, pretrain_mean: float | None) -> dict[str, Any]:
        """The paper's policy-change pair: mean KL over finetuning, and the intrinsic return of
        the episode at `forgetting_step` over the snapshot's mean pretraining one."""
        assert self.drift is not None
        at = self.at or {}
        value = at.get("intr_return")
        own = {}
        if self.own is not None:  # the diagnostic's two parts
            own = {f"kl_mean_{part}": self.drift.part_mean(part) for part in ("own", "refs")}
        return {
            "kl_mean": self.drift.mean,
            "kl_steps": self.drift.steps,  # the steps where the policy acted
            **own,
            "intr_return_step": at.get("step"),
            "intr_return": value,
            "pretrain_intr_return": pretrain_mean,
            "intr_return_norm": (
                value / pretrain_mean if value is not None and pretrain_mean else None
            ),
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "intrinsic": self.intrinsic.state_dict(),
            "drift": self.drift.state_dict() if self.drift else None,
            "at": self.at,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("intrinsic"):
            self.intrinsic.load_state_dict(state["intrinsic"])
        if self.drift is not None and state.get("drift"):
            self.drift.load_state_dict(state["drift"])
        self.at = state.get("at")

    def _forked_rng(self) -> Any:
        device = self.agent.device
        return torch.random.fork_rng(devices=[device.index or 0] if device.type == "cuda" else [])
