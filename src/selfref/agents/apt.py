"""APT — Behavior From the Void: Unsupervised Active Pre-Training (Liu & Abbeel, 2021,
arXiv:2103.04551), in URLB's states form (`icm_apt`, or `ind_apt` with the raw state).

The reward is a particle-based entropy estimate (URLB's `utils.PBE`): the log of 1 + the mean
distance from a state to its k nearest neighbours among the batch's states (itself included, at
distance 0), optionally divided by the running mean of those distances (`knn_rms`; off in URLB's
`icm_apt`). The space the distances are taken in is `representation`:

* `icm` (URLB's `icm_apt`): φ(s) = tanh(LayerNorm(W s)) of size `rep_dim`, learned with ICM's
  losses (a forward model f(φ(s), a) → φ(s′) and an inverse model g(φ(s), φ(s′)) → a; both losses
  train φ, the forward target φ(s′) included, as in URLB: the inverse loss keeps φ from collapsing);
* `state` (URLB's `ind_apt`): the raw state, nothing learned.

As in URLB, the particle is the current state s (φ(s) by the ICM trunk just updated), the
defaults are `icm_apt`'s (k 12, average, clip 0, no running mean).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from selfref.agents.base import RunningMeanStd, URLMethod, settings
from selfref.agents.knn import particle_entropy_reward
from selfref.replay import Batch
from selfref.schema import APTConfig
from selfref.utils import make_adam, weight_init


class APT(URLMethod):
    name = "apt"
    needs_reference = True

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: APTConfig | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        cfg = settings(APTConfig, cfg, overrides)
        self.cfg: APTConfig = cfg
        self.representation = cfg.representation
        self.knn_k, self.knn_avg, self.knn_clip = cfg.knn_k, cfg.knn_avg, cfg.knn_clip
        self.knn_rms: RunningMeanStd | None = RunningMeanStd((1,)) if cfg.knn_rms else None
        self.opt: torch.optim.Optimizer | None = None
        if cfg.representation == "icm":
            self.trunk = nn.Sequential(
                nn.Linear(obs_dim, cfg.rep_dim), nn.LayerNorm(cfg.rep_dim), nn.Tanh()
            )
            self.forward_net = nn.Sequential(
                nn.Linear(cfg.rep_dim + action_dim, hidden_dim),
                nn.ReLU(),
                nn.Linear(hidden_dim, cfg.rep_dim),
            )
            self.inverse_net = nn.Sequential(
                nn.Linear(2 * cfg.rep_dim, hidden_dim),
                nn.ReLU(),
                nn.Linear(hidden_dim, action_dim),
                nn.Tanh(),
            )
            self.apply(weight_init)
            self.opt = make_adam(self.parameters(), cfg.lr)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"icm": self.opt} if self.opt is not None else {}

    def rep(self, obs: Tensor) -> Tensor:
        """The space the particles live in: φ(obs), or obs itself."""
        return self.trunk(obs) if self.representation == "icm" else obs

    def entropy_reward(self, rep: Tensor) -> Tensor:
        """kNN particle entropy of each row among the batch's rows (updates the running mean)."""
        return particle_entropy_reward(
            rep, k=self.knn_k, average=self.knn_avg, clip=self.knn_clip, rms=self.knn_rms
        )

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """One ICM step on φ, then the reward on φ(s) of the updated trunk (URLB's order)."""
        metrics: dict[str, float] = {}
        if self.opt is not None:
            rep, next_rep = self.trunk(batch.obs), self.trunk(batch.next_obs)
            pred_next = self.forward_net(torch.cat([rep, batch.action], dim=-1))
            pred_action = self.inverse_net(torch.cat([rep, next_rep], dim=-1))
            forward_error = (pred_next - next_rep).norm(dim=-1).mean()
            inverse_error = (pred_action - batch.action).norm(dim=-1).mean()
            loss = forward_error + inverse_error
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            metrics = {
                "intr/apt_loss": loss.item(),
                "intr/apt_forward_error": forward_error.item(),
                "intr/apt_inverse_error": inverse_error.item(),
            }
        with torch.no_grad():
            reward = self.entropy_reward(self.rep(batch.obs))
        if self.knn_rms is not None:
            metrics["intr/apt_knn_mean"] = self.knn_rms.mean.item()
        return reward, metrics

    @torch.no_grad()
    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        target = None if reference is None else self.rep(reference.obs)
        return particle_entropy_reward(
            self.rep(batch.obs),
            target,
            k=self.knn_k,
            average=self.knn_avg,
            clip=self.knn_clip,
            rms=self.knn_rms,
            update_rms=False,
        )
