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
    """KL of the finetuning policy from the frozen pretrained one, step by step.

    With `own_refs` (the diagnostic `forgetting_own_retrieval`, SR only) two more, on the same
    steps: `own`, from the pretrained agent as a whole (the frozen actor on the references the
    snapshot's own query policy retrieves from the snapshot's memory), and `refs`, the frozen
    actor on the finetuning agent's references against its own: how far the references alone
    move it. The reported KL (both actors on the finetuning agent's references) counts neither
    a change of retrieval nor the frozen actor's response to references it never saw."""

    PARTS = ("kl", "own", "refs")

    def __init__(self, actor: Actor) -> None:
        self.frozen = copy.deepcopy(actor).requires_grad_(False).eval()
        self.totals = dict.fromkeys(self.PARTS, 0.0)
        self.episode_totals = dict.fromkeys(self.PARTS, 0.0)
        self.steps = self.episode_steps = 0
        self.own_steps = self.episode_own_steps = 0

    def step(
        self,
        actor: Actor,
        obs: Tensor,
        skill: Tensor | None,
        refs: Tensor | None,
        std: float,
        own_refs: Tensor | None = None,
    ) -> float:
        with torch.inference_mode():
            mu = actor(obs, skill, refs)
            frozen = self.frozen(obs, skill, refs)
            kls = {"kl": float((mu - frozen).square().sum()) / (2.0 * std**2)}
            if own_refs is not None:
                own = self.frozen(obs, skill, own_refs)
                kls["own"] = float((mu - own).square().sum()) / (2.0 * std**2)
                kls["refs"] = float((frozen - own).square().sum()) / (2.0 * std**2)
                self.own_steps += 1
                self.episode_own_steps += 1
        for part, value in kls.items():
            self.totals[part] += value
            self.episode_totals[part] += value
        self.steps += 1
        self.episode_steps += 1
        return kls["kl"]

    def end_episode(self) -> dict[str, float]:
        """The finished episode's mean KL (`kl`; with own references also `own`, `refs`)."""
        means: dict[str, float] = {}
        if self.episode_steps:
            means["kl"] = self.episode_totals["kl"] / self.episode_steps
        if self.episode_own_steps:
            for part in ("own", "refs"):
                means[part] = self.episode_totals[part] / self.episode_own_steps
        self.episode_totals = dict.fromkeys(self.PARTS, 0.0)
        self.episode_steps = self.episode_own_steps = 0
        return means

    @property
    def mean(self) -> float | None:
        return self.totals["kl"] / self.steps if self.steps else None

    def part_mean(self, part: str) -> float | None:
        """`own` or `refs` over the steps they were measured on (None without them)."""
        return self.totals[part] / self.own_steps if self.own_steps else None

    def state_dict(self) -> dict[str, Any]:
        # The frozen actor is the snapshot's, which the run reloads; only the sums travel (the
        # episode's too: a stop signal checkpoints mid-episode).
        state: dict[str, Any] = {
            "total": self.totals["kl"],
            "steps": self.steps,
            "episode_total": self.episode_totals["kl"],
            "episode_steps": self.episode_steps,
        }
        if self.own_steps or self.episode_own_steps:
            state["own"] = {
                "totals": dict(self.totals),
                "episode_totals": dict(self.episode_totals),
                "steps": self.own_steps,
                "episode_steps": self.episode_own_steps,
            }
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.totals["kl"], self.steps = float(state["total"]), int(state["steps"])
        self.episode_totals["kl"] = float(state.get("episode_total", 0.0))
        self.episode_steps = int(state.get("episode_steps", 0))
        own = state.get("own")
        if own:
            for part in ("own", "refs"):
                self.totals[part] = float(own["totals"][part])
                self.episode_totals[part] = float(own["episode_totals"][part])
            self.own_steps, self.episode_own_steps = int(own["steps"]), int(own["episode_steps"])


#: SR modes whose retrieval `forgetting_own_retrieval` can repeat for the pretrained agent: a
#: search with the learned query or the state (`random` draws keys, `noise` has none).
OWN_RETRIEVAL_MODES = ("query", "nn")


def frozen_retrieval(sr: SelfReference) -> SelfReference:
    """The pretrained agent's own retrieval for `PolicyDrift`'s `own` parts: a second
    Self-Reference holding the snapshot's query policy and memory, which nothing updates (call
    it right after the snapshot is loaded, before finetuning adds to the memory)."""
    cfg = sr.cfg
    devices = [sr.device.index or 0] if sr.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):  # its query network's initial draw
        own = SelfReference(cfg, sr.obs_dim, sr.skill_dim, sr.device, cfg.window + cfg.D - 1)
    own.load_snapshot(sr.snapshot_state_dict())
    return own


def own_references(own: SelfReference, obs: np.ndarray, skill: np.ndarray | None) -> Tensor:
    """What the pretrained agent would attend to at `obs`: its query policy's sampled query (as
    finetuning queries) searched in its own memory; nothing is stored or recorded. The sample's
    noise is drawn apart from the live query's, so `kl_refs` (and `kl_own`) include what two
    independent draws of one query policy would differ by: an upper bound on the references'
    own effect."""
    ids, _ = own.retrieve(obs, skill, explore=True, store=False, record=False)
    return own.act_inputs(ids, evaluating=False)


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
