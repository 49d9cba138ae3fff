"""DIAYN — Diversity Is All You Need (Eysenbach et al., 2018, arXiv:1802.06070).

A discriminator q(z | s') learns to tell which of `skill_dim` one-hot skills produced a state; the
agent is rewarded for states that identify its skill: r = scale · (log q(z | s') − log p(z)), with
p(z) uniform. Skills are resampled every `update_skill_every_step` steps, in pretraining and (as
in URLB's code) in finetuning too; evaluation uses one random skill per evaluation round.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from selfref.agents.base import Meta, URLMethod, settings
from selfref.replay import Batch
from selfref.schema import DIAYNConfig
from selfref.utils import make_adam, mlp, weight_init

if TYPE_CHECKING:
    from selfref.envs import TimeStep


def one_hot_skill(skill_dim: int) -> Meta:
    """A uniformly drawn one-hot skill (numpy's global RNG: the loop seeds and checkpoints it)."""
    skill = np.zeros(skill_dim, np.float32)
    skill[np.random.randint(skill_dim)] = 1.0
    return {"skill": skill}


class DIAYN(URLMethod):
    name = "diayn"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: DIAYNConfig | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        cfg = settings(DIAYNConfig, cfg, overrides)
        self.cfg: DIAYNConfig = cfg
        self.reward_after_update = cfg.reward_after_update
        self.skill_dim = cfg.skill_dim
        self.update_skill_every_step = cfg.update_skill_every_step
        self.diayn_scale = cfg.diayn_scale
        self.discriminator = mlp(obs_dim, hidden_dim, cfg.skill_dim)
        self.discriminator.apply(weight_init)
        self.opt = make_adam(self.discriminator.parameters(), cfg.lr)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"discriminator": self.opt}

    # ------------------------------------------------------------------------------- skills
    def init_meta(self) -> Meta:
        return one_hot_skill(self.skill_dim)

    def update_meta(self, meta: Meta, global_step: int, time_step: TimeStep) -> Meta:
        if global_step % self.update_skill_every_step == 0:
            return self.init_meta()
        return meta

    # ------------------------------------------------------------------------------- reward
    def _reward(self, log_q: Tensor, z: Tensor) -> Tensor:
        log_q_z = log_q.gather(1, z.unsqueeze(1))
        return self.diayn_scale * (log_q_z + math.log(self.skill_dim))

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """One discriminator forward on s' serves the cross-entropy step and the reward (its
        pre-step log-probabilities). URLB scores with a second pass after the step
        (`reward_after_update`); one Adam step barely moves q, and the pass is saved. The skill
        is the one acted on at `obs`."""
        z = batch.extras["skill"].argmax(dim=1)
        logits = self.discriminator(batch.next_obs)
        log_q = F.log_softmax(logits, dim=1)
        loss = F.nll_loss(log_q, z)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        log_q = log_q.detach()
        accuracy = (log_q.argmax(dim=1) == z).float().mean()
        reward = self.compute_reward(batch) if self.reward_after_update else self._reward(log_q, z)
        return reward, {
            "intr/diayn_loss": loss.item(),
            "intr/diayn_acc": accuracy.item(),
        }

    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        with torch.no_grad():
            log_q = F.log_softmax(self.discriminator(batch.next_obs), dim=1)
            return self._reward(log_q, batch.extras["skill"].argmax(dim=1))
