"""Disagreement — Self-Supervised Exploration via Disagreement (Pathak, Gandhi & Gupta, 2019,
arXiv:1906.04161), in URLB's states form.

An ensemble of forward models (s, a) → s′, each trained on its own prediction error; where they
agree the dynamics are known, where they disagree the state is novel. The reward is the variance
across the ensemble of the predicted next state, averaged over its dimensions. As in URLB, `s′` is
the batch's `next_obs` (n = 3 steps later) and the variance is the unbiased one (÷ (M − 1)).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from selfref.agents.base import URLMethod, settings
from selfref.replay import Batch
from selfref.schema import DisagreementConfig
from selfref.utils import make_adam


class ForwardEnsemble(nn.Module):
    """`num` MLPs in → hidden → out (one ReLU layer, URLB's shape) run as one batched matmul chain.
    Each member is initialised like a default `nn.Linear` (uniform ±1/√fan_in, biases included), as
    URLB's ensemble is: its members' diversity at the start is what the first rewards measure."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, num: int) -> None:
        super().__init__()
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in ((in_dim, hidden_dim), (hidden_dim, out_dim)):
            bound = 1.0 / math.sqrt(a)
            self.weights.append(nn.Parameter(torch.empty(num, a, b).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(num, 1, b).uniform_(-bound, bound)))

    def forward(self, x: Tensor) -> Tensor:
        """x: (B, in) → (num, B, out)."""
        h = x.unsqueeze(0).expand(self.weights[0].shape[0], -1, -1)
        h = F.relu(torch.baddbmm(self.biases[0], h, self.weights[0]))
        return torch.baddbmm(self.biases[1], h, self.weights[1])


class Disagreement(URLMethod):
    name = "disagreement"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: DisagreementConfig | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        cfg = settings(DisagreementConfig, cfg, overrides)
        self.cfg: DisagreementConfig = cfg
        self.reward_after_update = cfg.reward_after_update
        self.ensemble = ForwardEnsemble(obs_dim + action_dim, hidden_dim, obs_dim, cfg.num_models)
        self.opt = make_adam(self.ensemble.parameters(), cfg.lr)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"ensemble": self.opt}

    def predict(self, batch: Batch) -> Tensor:
        """Every member's predicted next state, (M, B, obs_dim)."""
        return self.ensemble(torch.cat([batch.obs, batch.action], dim=-1))

    @staticmethod
    def _reward(preds: Tensor) -> Tensor:
        return preds.var(dim=0).mean(dim=-1, keepdim=True)

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """One forward pass serves loss and reward (the reward is the pre-update disagreement;
        URLB recomputes it after the step: `reward_after_update`). URLB's loss: the mean over
        members and samples of each member's L2 error norm (not the squared error)."""
        preds = self.predict(batch)
        loss = (preds - batch.next_obs).norm(dim=-1).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        reward = self.compute_reward(batch) if self.reward_after_update else self._reward(preds)
        return reward.detach(), {"intr/disagreement_loss": loss.item()}

    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        with torch.no_grad():
            return self._reward(self.predict(batch))
