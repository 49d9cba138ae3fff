"""The DDPG backbone every URL method shares (states mode, as in URLB/DrQ-v2).

`DDPG.update` is the only place a critic or an actor is stepped. URL methods plug in through
`selfref.agents.base.URLMethod` (their reward and their own update); extra conditioning (a skill
vector, an add-on's input such as Self-Reference's: `selfref.agents.extra`) enters the networks
as optional inputs, so neither the networks nor the update change when a method or an add-on is
composed with them.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from selfref.agents.base import URLMethod
from selfref.agents.extra import ExtraInput, ExtraModule
from selfref.errors import ConfigError
from selfref.replay import Batch
from selfref.utils import make_adam, schedule, soft_update, weight_init

if TYPE_CHECKING:
    from selfref.agents.compiled import CompiledUpdate


def _cat(*parts: Tensor | None) -> Tensor:
    present = [p for p in parts if p is not None]
    return present[0] if len(present) == 1 else torch.cat(present, dim=-1)


def noisy_action(mu: Tensor, std: float, clip: float | None) -> Tensor:
    """DrQ-v2's clipped Gaussian: mu + clip(N(0, std²)), kept in [-1, 1] with a straight-through
    gradient so the clamp does not zero the actor's gradient at the bounds."""
    noise = torch.randn_like(mu) * std
    if clip is not None:
        noise = noise.clamp(-clip, clip)
    action = mu + noise
    return action - action.detach() + action.detach().clamp(-1.0, 1.0)


class Actor(nn.Module):
    """URLB's states actor: trunk Linear-LayerNorm-Tanh on [obs, skill] → Linear-ReLU on
    [feature, u] → Linear → tanh mean.

    With an add-on (`selfref.agents.extra`), u is its extra input: its term is computed by the
    actor's own `aggregator` module (Self-Reference: attention to the retrieved states), or u is
    given directly when there is no module (SR's `noise` ablation)."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int,
        skill_dim: int = 0,
        ref_dim: int = 0,
        aggregator: ExtraModule | None = None,
    ) -> None:
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Linear(obs_dim + skill_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.Tanh()
        )
        # URLB's states layout: one hidden layer after the trunk (its second one is for pixels).
        self.policy = nn.Sequential(
            nn.Linear(hidden_dim + ref_dim, hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, action_dim),
        )
        self.apply(weight_init)
        # policy[0] acts on [feature, u]; u's columns are kept as their own parameter (U, H), so
        # that the two parts are computed (and differentiated) separately, without slicing.
        self.ref_weight: nn.Parameter | None = None
        if ref_dim:
            first: nn.Linear = self.policy[0]  # type: ignore[assignment]
            full = first.weight.data
            first.weight = nn.Parameter(full[:, :hidden_dim].clone())
            first.in_features = hidden_dim
            self.ref_weight = nn.Parameter(full[:, hidden_dim:].T.clone())
        self.aggregator = aggregator  # after weight_init: it keeps its own initialisation

    def reference(self, obs: Tensor, skill: Tensor | None, refs: Tensor | None) -> Tensor | None:
        """The extra input's contribution to policy[0], u @ W: (B, hidden), computed by the
        module (SR's aggregator folds it without forming u where that pays), or refs is u."""
        if refs is None or self.ref_weight is None:
            return None
        if self.aggregator is None:
            return refs @ self.ref_weight
        return self.aggregator.project(_cat(obs, skill), refs, self.ref_weight)

    def forward(
        self,
        obs: Tensor,
        skill: Tensor | None = None,
        refs: Tensor | None = None,
        ref_term: Tensor | None = None,
    ) -> Tensor:
        """`ref_term`, when given, is `reference`'s output computed already."""
        feature = self.trunk(_cat(obs, skill))
        if ref_term is None:
            ref_term = self.reference(obs, skill, refs)
        if ref_term is None:
            return torch.tanh(self.policy(feature))
        return torch.tanh(self.policy[1:](self.policy[0](feature) + ref_term))


class TwinHeads(nn.Module):
    """URLB's two Q heads, Linear(H, H)-ReLU-Linear(H, 1) each, computed together: both first
    layers read the same feature, so they are one (H → 2H) matmul, and the two output layers
    are one multiply-and-sum. Same function, parameters and initialisation as two separate
    heads, in a fraction of the kernels (what a batch-512 update on a CPU is made of)."""

    def __init__(
        self, in_dim: int, hidden_dim: int, num: int = 2, ref_dim: int = 0, out_dim: int = 1
    ) -> None:
        super().__init__()
        self.num, self.hidden_dim, self.out_dim = num, hidden_dim, out_dim
        # Each head's first layer as nn.Linear(in_dim + ref_dim, hidden) with weight_init (an
        # orthogonal matrix, zero bias); the heads' rows stacked.
        first = torch.empty(num * hidden_dim, in_dim + ref_dim)
        for i in range(num):
            nn.init.orthogonal_(first[i * hidden_dim : (i + 1) * hidden_dim])
        self.first = nn.Linear(in_dim, num * hidden_dim)
        self.first.weight = nn.Parameter(first[:, :in_dim].clone())
        self.first.bias.data.zero_()
        # The first layer acts on [feature, u]; u's columns are a parameter of their own (as in
        # Actor), (U, num·hidden) with the heads side by side: u's term for both is one matmul.
        self.ref_weight: nn.Parameter | None = None
        if ref_dim:
            self.ref_weight = nn.Parameter(first[:, in_dim:].T.clone())
        # Each head's nn.Linear(hidden, out_dim) with weight_init (orthogonal, zero bias): for
        # one output a random unit row, kept as (num, hidden).
        out = torch.empty(num, out_dim, hidden_dim)
        for i in range(num):
            nn.init.orthogonal_(out[i])
        self.out_weight = nn.Parameter(out[:, 0].clone() if out_dim == 1 else out)
        self.out_bias = nn.Parameter(
            torch.zeros(num) if out_dim == 1 else torch.zeros(num, out_dim)
        )

    def forward(self, h: Tensor, ref_term: Tensor | None = None) -> Tensor:
        """h: (B, in_dim) → (num, B, out_dim). `ref_term` (B, num·hidden) is u's contribution
        to the first layer (`Critic.reference`), the heads side by side."""
        z = self.first(h)
        if ref_term is not None:
            z = z + ref_term
        z = F.relu(z).view(h.shape[0], self.num, self.hidden_dim)
        if self.out_dim > 1:
            return torch.einsum("bnh,noh->nbo", z, self.out_weight) + self.out_bias[:, None]
        q = (z * self.out_weight).sum(dim=-1) + self.out_bias  # (B, num)
        return q.T.unsqueeze(-1)


class Critic(nn.Module):
    """URLB's states critic: trunk Linear-LayerNorm-Tanh on [obs, skill, action] → twin Q heads,
    each Linear-ReLU on [feature, u] → Linear(1). With `sf_dim` (APS: URLB's CriticSF) each head
    ends in Linear(sf_dim), successor features ψ, and Q = skill·ψ.

    The critic's aggregator attends from [obs, skill], so its u does not depend on the action."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int,
        skill_dim: int = 0,
        ref_dim: int = 0,
        aggregator: ExtraModule | None = None,
        sf_dim: int = 0,
    ) -> None:
        super().__init__()
        if sf_dim and sf_dim != skill_dim:
            raise ValueError(f"successor features need sf_dim ({sf_dim}) = skill_dim ({skill_dim})")
        self.trunk = nn.Sequential(
            nn.Linear(obs_dim + skill_dim + action_dim, hidden_dim),
            nn.LayerNorm(hidden_dim),
            nn.Tanh(),
        )
        self.trunk.apply(weight_init)
        self.sf_dim = sf_dim
        self.heads = TwinHeads(hidden_dim, hidden_dim, ref_dim=ref_dim, out_dim=max(sf_dim, 1))
        self.hidden_dim = hidden_dim
        self.aggregator = aggregator

    def reference(self, obs: Tensor, skill: Tensor | None, refs: Tensor | None) -> Tensor | None:
        """The extra input's contribution to both heads' first layer: (B, 2·hidden)."""
        w = self.heads.ref_weight  # (U, 2·hidden)
        if refs is None or w is None:
            return None
        if self.aggregator is None:  # refs is u itself
            return refs @ w
        return self.aggregator.project(_cat(obs, skill), refs, w)

    def forward(
        self,
        obs: Tensor,
        action: Tensor,
        skill: Tensor | None = None,
        refs: Tensor | None = None,
        ref_term: Tensor | None = None,
    ) -> Tensor:
        """Returns both Q estimates stacked: (2, B, 1). `ref_term`, when given, is `reference`'s
        output computed already (it is the same for every action)."""
        feature = self.trunk(_cat(obs, skill, action))
        if ref_term is None:
            ref_term = self.reference(obs, skill, refs)
        q = self.heads(feature, ref_term)
        if self.sf_dim:  # Q = w·ψ per head
            assert skill is not None
            return (q * skill).sum(dim=-1, keepdim=True)
        return q


class DDPG:
    """DDPG with twin Q, n-step targets (computed by the replay buffer) and a target critic.

    With `method=None` it is plain DDPG on the task reward (the expert baseline). With a method,
    pretraining replaces the batch reward by the method's intrinsic reward and steps the method's
    own networks; finetuning trains on the task reward.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        device: torch.device,
        method: URLMethod | None = None,
        hidden_dim: int = 256,
        lr: float = 1e-4,
        critic_target_tau: float = 0.01,
        stddev_schedule: float | str = 0.2,
        stddev_clip: float = 0.3,
        num_expl_steps: int = 0,
        extra: ExtraInput | None = None,
    ) -> None:
        self.obs_dim, self.action_dim, self.hidden_dim = obs_dim, action_dim, hidden_dim
        self.extra = extra
        self.critic_aggregator_frozen = False
        self._critic_ref_term: Tensor | None = None
        self.device = device
        self.method = method.to(device) if method is not None else None
        self.skill_dim = method.skill_dim if method is not None else 0
        self.critic_target_tau = critic_target_tau
        self.stddev_schedule = stddev_schedule
        self.stddev_clip = stddev_clip
        self.num_expl_steps = num_expl_steps
        self.lr = lr

        ref_dim = extra.dim if extra is not None else 0
        self.actor = Actor(
            obs_dim, action_dim, hidden_dim, self.skill_dim, ref_dim, self._extra_module()
        ).to(device)
        self.critic = Critic(
            obs_dim,
            action_dim,
            hidden_dim,
            self.skill_dim,
            ref_dim,
            self._extra_module(),
            sf_dim=method.critic_features if method is not None else 0,
        ).to(device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = make_adam(self.actor.parameters(), lr)
        self.critic_opt = make_adam(self.critic.parameters(), lr)
        self.compiled: CompiledUpdate | None = None  # `compile_update`
        self.onednn = False  # `use_onednn`

    def compile_update(self) -> None:
        """Run `update` as one compiled graph from now on (`compile=true`,
        `selfref.agents.compiled`): the same step up to float rounding."""
        from selfref.agents.compiled import CompiledUpdate

        self.compiled = CompiledUpdate(self)

    def use_onednn(self) -> None:
        """Run the networks' fp32 CPU products through oneDNN from now on (`cpu_matmul=onednn`,
        `selfref.agents.onednn`): the same update up to float rounding, faster on AMD CPUs."""
        from selfref.agents.onednn import use_onednn

        if self.compiled is not None:
            raise RuntimeError("use_onednn() before compile_update(): the graph is built then")
        use_onednn(self.actor, self.critic, self.critic_target, self.method)
        self.onednn = True

    def _extra_module(self) -> ExtraModule | None:
        """A network's own module of the add-on, reading [obs, skill]."""
        return None if self.extra is None else self.extra.module(self.obs_dim + self.skill_dim)

    @property
    def name(self) -> str:
        return self.method.name if self.method is not None else "ddpg"

    # ----------------------------------------------------------------------------------- acting
    def act(
        self,
        obs: np.ndarray,
        meta: dict[str, np.ndarray],
        step: int,
        eval_mode: bool,
        extra_keys: np.ndarray | None = None,
    ) -> np.ndarray:
        """Uniform random during the first `num_expl_steps` (unless the method is searching
        skills by return in finetuning), then mean (+ noise unless eval). With an add-on,
        `extra_keys` is what the loop stored for the step (SR: the key ids retrieved for
        `obs`)."""
        if not eval_mode and not self.policy_acts(step):
            return np.random.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)
        with torch.inference_mode():
            obs_t = torch.as_tensor(obs, device=self.device).unsqueeze(0)
            skill = self._skill_tensor(meta)
            refs = None
            if self.extra is not None:
                refs = self.extra.act_inputs(extra_keys, evaluating=eval_mode)
            mu = self.actor(obs_t, skill, refs)
            action = mu if eval_mode else noisy_action(mu, self.stddev(step), None)
        return action[0].cpu().numpy()

    def policy_acts(self, step: int) -> bool:
        """Whether a training step's action comes from the policy (not the uniform seed
        actions)."""
        searching = self.method is not None and self.method.finetuning and self.method.searching
        return step >= self.num_expl_steps or searching

    def stddev(self, step: int) -> float:
        return schedule(self.stddev_schedule, step)

    def _skill_tensor(self, meta: dict[str, np.ndarray]) -> Tensor | None:
        if self.skill_dim == 0:
            return None
        return torch.as_tensor(meta["skill"], device=self.device).unsqueeze(0)

    # --------------------------------------------------------------------------------- learning
    def update(self, batch: Batch, step: int, reward_free: bool) -> dict[str, float]:
        """One backbone step. `reward_free` (pretraining) swaps in the intrinsic reward."""
        if self.compiled is not None:
            return self.compiled(batch, step, reward_free)
        metrics: dict[str, float] = {}
        reward = batch.reward
        if reward_free:
            if self.method is None:
                raise ConfigError("agent=ddpg has no intrinsic reward and cannot pretrain")
            reward, method_metrics = self.method.update_and_reward(batch, step)
            metrics.update(method_metrics)
            metrics["train/intr_reward"] = reward.mean().item()
        else:
            metrics["train/extr_reward"] = reward.mean().item()
        skill = batch.extras.get("skill")
        refs = next_refs = None
        if self.extra is not None:
            refs, next_refs = self.extra.batch_inputs(batch)
        metrics.update(self.update_critic(batch, reward, skill, step, refs, next_refs))
        metrics.update(self.update_actor(batch.obs, skill, step, refs))
        soft_update(self.critic_target, self.critic, self.critic_target_tau)
        return metrics

    def reference_terms(
        self, obs: Tensor, skill: Tensor | None, refs: Tensor | None, critic: Critic
    ) -> tuple[Tensor | None, Tensor | None]:
        """The actor's and `critic`'s extra-input terms at `obs` (the target critic's at the next
        state; the stepped critic's for the compiled actor's step). Both modules read [obs,
        skill] and the same inputs, so the add-on may compute them together (SR: one attention
        with their heads side by side, `ExtraInput.project_many`: the retrieved states are read
        once)."""
        actor_agg, critic_agg = self.actor.aggregator, critic.aggregator
        wa, wc = self.actor.ref_weight, critic.heads.ref_weight
        if refs is None or actor_agg is None or critic_agg is None or wa is None or wc is None:
            return self.actor.reference(obs, skill, refs), critic.reference(obs, skill, refs)
        assert self.extra is not None
        actor_term, critic_term = self.extra.project_many(
            _cat(obs, skill), refs, [(actor_agg, wa), (critic_agg, wc)]
        )
        return actor_term, critic_term

    def next_reference_terms(
        self, next_obs: Tensor, skill: Tensor | None, next_refs: Tensor | None
    ) -> tuple[Tensor | None, Tensor | None]:
        """The actor's and the target critic's extra-input terms for the next state."""
        return self.reference_terms(next_obs, skill, next_refs, self.critic_target)

    def update_critic(
        self,
        batch: Batch,
        reward: Tensor,
        skill: Tensor | None,
        step: int,
        refs: Tensor | None = None,
        next_refs: Tensor | None = None,
    ) -> dict[str, float]:
        std = self.stddev(step)
        with torch.no_grad():  # the next state is valued under the transition's skill (URLB)
            actor_term, target_term = self.next_reference_terms(batch.next_obs, skill, next_refs)
            next_mu = self.actor(batch.next_obs, skill, ref_term=actor_term)
            next_action = noisy_action(next_mu, std, self.stddev_clip)
            target_q = (
                self.critic_target(batch.next_obs, next_action, skill, ref_term=target_term)
                .min(dim=0)
                .values
            )
            target = reward + batch.discount * target_q
        ref_term = self.critic.reference(batch.obs, skill, refs)
        q = self.critic(batch.obs, batch.action, skill, ref_term=ref_term)
        if self.extra is not None and self.extra.reuse_critic_term and ref_term is not None:
            self._critic_ref_term = ref_term.detach()
        loss = F.mse_loss(q, target.unsqueeze(0).expand_as(q)) * q.shape[0]  # sum of the two
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        return {
            "train/critic_loss": loss.item(),
            "train/critic_q1": q[0].mean().item(),
            "train/critic_target_q": target_q.mean().item(),
        }

    def update_actor(
        self, obs: Tensor, skill: Tensor | None, step: int, refs: Tensor | None = None
    ) -> dict[str, float]:
        # The critic's u does not depend on the action, so no gradient reaches the actor through
        # it: its contribution is a constant here, the stepped critic's. `sr.reuse_critic_reference`
        # takes the one the critic update computed (before the critic's optimiser step) instead
        # of recomputing it. The compiled update computes it in one attention with the actor's
        # own (`reference_terms`); eagerly each is its own attention, whose gradient sums round
        # as the efficiency grid's frozen code did (docs/results.md), so committed runs rerun
        # from `main` cell for cell.
        ref_term, self._critic_ref_term = self._critic_ref_term, None
        if ref_term is None:
            with torch.no_grad():
                ref_term = self.critic.reference(obs, skill, refs)
        mu = self.actor(obs, skill, refs)
        action = noisy_action(mu, self.stddev(step), self.stddev_clip)
        q = self.critic(obs, action, skill, ref_term=ref_term).min(dim=0).values
        loss = -q.mean()
        # Gradients for the actor only: autograd skips the critic's weight gradients entirely.
        params = list(self.actor.parameters())
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        for p, g in zip(params, grads, strict=True):
            # In the parameter's layout, as backward() would leave it: autograd.grad may return
            # a strided view (SR's key encoder: a slice of the attention's folded query map),
            # and CPU fused Adam reads every gradient as if it were contiguous (torch 2.13).
            if g is not None and g.stride() != p.stride():
                g = torch.empty_like(p).copy_(g)
            p.grad = g
        self.actor_opt.step()
        return {"train/actor_loss": loss.item()}

    # -------------------------------------------------------------------------------- snapshots
    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
        }
        if self.method is not None:
            state["method"] = self.method.full_state_dict()
        if self.extra is not None:
            state[self.extra.state_key] = self.extra.state_dict()
            state["critic_aggregator_frozen"] = self.critic_aggregator_frozen
        return state

    def snapshot_state_dict(self) -> dict[str, Any]:
        """Networks only (what finetuning needs), without optimiser moments; with SR also the
        query policy and the retrievable reference memory (the add-on's snapshot state)."""
        state: dict[str, Any] = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
        }
        if self.method is not None:
            state["method"] = self.method.full_state_dict()
        if self.extra is not None:
            state[self.extra.state_key] = self.extra.snapshot_state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        if self.method is not None and "method" in state:
            self.method.load_full_state_dict(state["method"])
        if self.extra is not None:
            self.extra.load_state_dict(state[self.extra.state_key])
            if state.get("critic_aggregator_frozen"):
                self._freeze_critic_aggregator()

    def init_from_pretrained(
        self,
        state: dict[str, Any],
        critic: bool = True,
        critic_target: bool = False,
        method: bool = True,
        critic_heads: bool = False,
    ) -> None:
        """URLB's `init_from`: copy the actor (and its encoder: identity for states) and, with
        `critic` (URLB's `init_critic`), the critic's trunk — the whole critic for methods that
        say so (ProtoRL) — while the Q heads and the optimisers start fresh. URLB builds its
        target critic before the copy, so it keeps its fresh weights and reaches the copied
        trunk through the soft updates; `critic_target=True` synchronises it with the
        initialised critic instead. `method` loads the method's own networks (URLB copies only
        ProtoRL's; APS's task regression and the forgetting probes need them). `critic_heads`
        copies the whole critic for every method (the paper's Algorithm 1, φ ← φ_PT, read
        literally). With SR the critic's aggregator comes with its trunk (it is frozen for
        finetuning), and so do the query policy and the reference memory."""
        self.actor.load_state_dict(state["actor"])
        if critic:
            whole = critic_heads or (self.method is not None and self.method.init_whole_critic)
            keep = ("",) if whole else ("trunk.", "aggregator.")
            part = {k: v for k, v in state["critic"].items() if k.startswith(keep)}
            missing = [k for k in self.critic.state_dict() if k.startswith(keep) and k not in part]
            if missing:
                raise RuntimeError(f"the snapshot's critic lacks {', '.join(missing[:3])}")
            self.critic.load_state_dict(part, strict=False)
        if critic_target:
            self.critic_target.load_state_dict(self.critic.state_dict())
        if self.method is not None and method and "method" in state:
            self.method.load_full_state_dict(state["method"])
        if self.extra is not None:
            if self.extra.state_key not in state:
                raise RuntimeError(f"the snapshot was pretrained without {self.extra.display_name}")
            self.extra.load_snapshot(state[self.extra.state_key])
        # Only a copied aggregator is a pretrained one to keep (with `critic=False` the critic,
        # its aggregator included, starts fresh and learns).
        if critic and self.extra is not None and self.extra.freeze_pretrained_critic:
            self._freeze_critic_aggregator()

    def _freeze_critic_aggregator(self) -> None:
        """Finetuning from a snapshot freezes the critic's pretrained aggregator (paper,
        appendix); the actor's keeps learning. The target critic's aggregator is set to the
        frozen one (its soft update is then the identity), whether or not the target critic was
        synchronised with the rest of the initialised critic (`init.critic_target`)."""
        agg, target_agg = self.critic.aggregator, self.critic_target.aggregator
        if agg is not None and target_agg is not None:
            target_agg.load_state_dict(agg.state_dict())
        for net in (self.critic, self.critic_target):
            if net.aggregator is not None:
                net.aggregator.requires_grad_(False)
        self.critic_aggregator_frozen = True
