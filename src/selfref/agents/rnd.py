"""RND — Exploration by Random Network Distillation (Burda et al., 2018, arXiv:1810.12894).

Reward: the squared error of a trained predictor against a frozen random target on the
normalised next state, divided by the running standard deviation of that error.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from selfref.agents.base import RunningMeanStd, URLMethod
from selfref.replay import Batch
from selfref.utils import make_adam, mlp, weight_init


class RND(URLMethod):
    name = "rnd"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        rep_dim: int = 512,
        lr: float = 1e-4,
        scale: float = 1.0,
        clip_val: float = 5.0,
    ) -> None:
        super().__init__()
        self.scale, self.clip_val = scale, clip_val
        # Input normalisation by batch statistics, as in URLB: BatchNorm without affine terms.
        self.normalize = nn.BatchNorm1d(obs_dim, affine=False)
        self.predictor: nn.Sequential = mlp(obs_dim, hidden_dim, rep_dim)
        self.target: nn.Sequential = copy.deepcopy(self.predictor)
        self.predictor.apply(weight_init)
        self.target.apply(weight_init)
        self.target.requires_grad_(False)
        self.error_rms: RunningMeanStd = RunningMeanStd((1,))
        self.opt = make_adam(self.predictor.parameters(), lr)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"predictor": self.opt}

    def prediction_error(self, obs: Tensor) -> Tensor:
        x = self.normalize(obs).clamp(-self.clip_val, self.clip_val)
        with torch.no_grad():
            target = self.target(x)
        return (self.predictor(x) - target).square().mean(dim=-1, keepdim=True)

    def _reward(self, error: Tensor) -> Tensor:
        self.error_rms.update(error)
        return self.scale * error / (self.error_rms.var.sqrt() + 1e-8)

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """One forward serves both: the predictor is trained on the states the reward is given
        for (next states), and the reward is their error before this step's update. URLB trains
        on `obs` and scores `next_obs` with a second forward pass; the two sets are the same
        distribution, so we save that pass (≈15% of an update)."""
        error = self.prediction_error(batch.next_obs)
        loss = error.mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        reward = self._reward(error.detach())
        return reward, {
            "intr/rnd_loss": loss.item(),
            "intr/rnd_error_std": self.error_rms.var.sqrt().item(),
        }

    def update(self, batch: Batch, step: int) -> dict[str, float]:
        return self.update_and_reward(batch, step)[1]

    def compute_reward(self, batch: Batch) -> Tensor:
        with torch.no_grad():
            return self._reward(self.prediction_error(batch.next_obs))
