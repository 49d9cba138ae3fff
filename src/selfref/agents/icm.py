"""ICM — Curiosity-driven Exploration by Self-supervised Prediction (Pathak et al., 2017,
arXiv:1705.05363), in URLB's states form (representation = the raw state).

A forward model f(s, a) → s′ and an inverse model g(s, s′) → a are trained together; the reward is
the forward model's surprise, r = log(1 + scale · ‖f(s, a) − s′‖₂). As in URLB, `s′` is the batch's
`next_obs`, the state n = 3 steps later, so f predicts three steps ahead from the first action.
With the identity representation the inverse model shapes no features (with pixels it trains URLB's
encoder); it is kept, as URLB trains it, and its error is logged as a diagnostic.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from selfref.agents.base import URLMethod, settings
from selfref.replay import Batch
from selfref.schema import ICMConfig
from selfref.utils import make_adam, weight_init


class ICM(URLMethod):
    name = "icm"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: ICMConfig | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        cfg = settings(ICMConfig, cfg, overrides)
        self.cfg: ICMConfig = cfg
        self.reward_after_update = cfg.reward_after_update
        self.icm_scale = cfg.icm_scale
        # URLB's shapes: one hidden ReLU layer each; the inverse model ends in tanh (actions in ±1).
        self.forward_net = nn.Sequential(
            nn.Linear(obs_dim + action_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, obs_dim)
        )
        self.inverse_net = nn.Sequential(
            nn.Linear(2 * obs_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, action_dim),
            nn.Tanh(),
        )
        self.apply(weight_init)
        self.opt = make_adam(self.parameters(), cfg.lr)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"icm": self.opt}

    def forward_error(self, batch: Batch) -> Tensor:
        """‖f(s, a) − s′‖₂ per sample, (B, 1)."""
        pred_next = self.forward_net(torch.cat([batch.obs, batch.action], dim=-1))
        return (pred_next - batch.next_obs).norm(dim=-1, keepdim=True)

    def inverse_error(self, batch: Batch) -> Tensor:
        """‖g(s, s′) − a‖₂ per sample, (B, 1)."""
        pred_action = self.inverse_net(torch.cat([batch.obs, batch.next_obs], dim=-1))
        return (pred_action - batch.action).norm(dim=-1, keepdim=True)

    def _reward(self, forward_error: Tensor) -> Tensor:
        return torch.log1p(self.icm_scale * forward_error)

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """One forward pass serves loss and reward (the reward is the pre-update error; URLB
        recomputes it after the step: `reward_after_update`). The loss is URLB's: mean L2 norms,
        not squared errors."""
        forward_error, inverse_error = self.forward_error(batch), self.inverse_error(batch)
        loss = forward_error.mean() + inverse_error.mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        if self.reward_after_update:  # URLB's second pass, after the step
            with torch.no_grad():
                forward_error = self.forward_error(batch)
        return self._reward(forward_error.detach()), {
            "intr/icm_loss": loss.item(),
            "intr/icm_forward_error": forward_error.mean().item(),
            "intr/icm_inverse_error": inverse_error.mean().item(),
        }

    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        with torch.no_grad():
            return self._reward(self.forward_error(batch))
