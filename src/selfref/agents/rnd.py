"""RND — Exploration by Random Network Distillation (Burda et al., 2018, arXiv:1810.12894).

Reward (URLB's `agent/rnd.py`): the mean squared error of a trained predictor against a frozen
random target on the state s, standardised (BatchNorm without affine terms, the batch's own
statistics) and clipped at ±5, divided by the running standard deviation of that error. Rewards
of states outside a replay batch (`compute_reward`) use the running statistics of both.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from selfref.agents.base import RunningMeanStd, URLMethod, settings
from selfref.replay import Batch
from selfref.schema import RNDConfig
from selfref.utils import make_adam, mlp, weight_init


class RND(URLMethod):
    name = "rnd"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: RNDConfig | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        cfg = settings(RNDConfig, cfg, overrides)
        self.cfg: RNDConfig = cfg
        self.scale, self.clip_val = cfg.scale, cfg.clip_val
        self.reward_after_update = cfg.reward_after_update
        # Input normalisation by batch statistics, as in URLB: BatchNorm without affine terms.
        # Its running statistics standardise the states that are not a replay batch.
        self.normalize = nn.BatchNorm1d(obs_dim, affine=False)
        self.predictor: nn.Sequential = mlp(obs_dim, hidden_dim, cfg.rep_dim)
        self.target: nn.Sequential = copy.deepcopy(self.predictor)
        self.predictor.apply(weight_init)
        self.target.apply(weight_init)
        self.target.requires_grad_(False)
        self.error_rms: RunningMeanStd = RunningMeanStd((1,))
        self.opt = make_adam(self.predictor.parameters(), cfg.lr)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"predictor": self.opt}

    def _embed(self, obs: Tensor, running: bool) -> tuple[Tensor, Tensor]:
        """The predictor's and the frozen target's outputs on the standardised, clipped states:
        standardised by the batch's own statistics (a replay batch, URLB), or by the running
        ones."""
        bn = self.normalize
        if running:
            assert bn.running_mean is not None and bn.running_var is not None
            x = F.batch_norm(obs, bn.running_mean, bn.running_var, training=False, eps=bn.eps)
        else:
            x = bn(obs)
        x = x.clamp(-self.clip_val, self.clip_val)
        with torch.no_grad():
            target = self.target(x)
        return self.predictor(x), target

    def prediction_error(self, obs: Tensor, running: bool = False) -> Tensor:
        """Mean squared error of the predictor per state, (B, 1)."""
        prediction, target = self._embed(obs, running)
        return (prediction - target).square().mean(dim=-1, keepdim=True)

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """As URLB: the predictor is trained on the batch's states s, and the reward is their
        error over its running standard deviation (updated with this batch). By default one
        forward serves both, so the reward is the error just before this step's update; URLB
        scores with a second pass after it (`reward_after_update=true`), one Adam step later.
        The loss, the mean of the per-state errors (all have rep_dim terms), is `F.mse_loss`,
        whose backward is one kernel instead of four."""
        prediction, target = self._embed(batch.obs, running=False)
        loss = F.mse_loss(prediction, target)
        with torch.no_grad():
            error = (prediction - target).square_().mean(dim=-1, keepdim=True)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        if self.reward_after_update:
            with torch.no_grad():
                error = self.prediction_error(batch.obs)
        self.error_rms.update(error)
        reward = self.scale * error / (self.error_rms.var.sqrt() + 1e-8)
        return reward, {
            "intr/rnd_loss": loss.item(),
            "intr/rnd_error_std": self.error_rms.var.sqrt().item(),
        }

    @torch.no_grad()
    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        error = self.prediction_error(batch.obs, running=True)
        return self.scale * error / (self.error_rms.var.sqrt() + 1e-8)
