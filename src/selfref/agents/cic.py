"""CIC — Contrastive Intrinsic Control (Laskin et al., 2022, arXiv:2202.00161).

Skills z ~ U[0,1]^64, resampled every 50 steps. A state net φ, a skill net g and a predictor h
are trained with a contrastive (CPC) loss matching each transition's embedding h(φ(s), φ(s′)) to
its own skill g(z) against the batch's other skills; the reward, APT's particle entropy of φ(s′)
within the batch, spreads the transitions the skills produce. Deviations from CIC's code (see
docs/methods/cic.md): standard in-batch cross-entropy, kNN distances over their running mean,
reward from the pre-update features. Finetuning: CIC's fixed skill 0.5·1, or the paper's search
(`skill_search=grid`): constant skills tried one episode each, keeping the best return.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from selfref.agents.base import Meta, RunningMeanStd, URLMethod
from selfref.agents.knn import particle_entropy_reward
from selfref.errors import ConfigError
from selfref.replay import Batch
from selfref.utils import make_adam, mlp, weight_init

if TYPE_CHECKING:
    from selfref.envs import TimeStep


def cpc_loss(query: Tensor, key: Tensor, temperature: float) -> tuple[Tensor, Tensor]:
    """InfoNCE with in-batch negatives: (mean loss, logits). Row i's positive is column i."""
    logits = F.normalize(query, dim=-1) @ F.normalize(key, dim=-1).T / temperature
    targets = torch.arange(len(logits), device=logits.device)
    return F.cross_entropy(logits, targets), logits


class CIC(URLMethod):
    name = "cic"
    #: Finetuning skill choices: a fixed skill (the first entry) or a search over candidates.
    SEARCHES: ClassVar[tuple[str, ...]] = ("none", "grid")

    search_tried: Tensor
    best_return: Tensor
    best_skill: Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        skill_dim: int = 64,
        update_skill_every_step: int = 50,
        temperature: float = 0.5,
        lr: float = 1e-4,
        project_skill: bool = True,
        knn_k: int = 16,
        knn_avg: bool = True,
        knn_rms: bool = True,
        knn_clip: float = 5e-4,
        skill_search: str = "none",
        search_size: int = 4,
    ) -> None:
        super().__init__()
        if skill_search not in self.SEARCHES:
            raise ConfigError(
                f"unknown skill_search {skill_search!r}; valid choices: {', '.join(self.SEARCHES)}"
            )
        if search_size < 1:
            raise ConfigError(f"search_size must be >= 1, got {search_size}")
        self.skill_dim, self.temperature = skill_dim, temperature
        self.update_skill_every_step = update_skill_every_step
        self.knn_k, self.knn_avg, self.knn_clip = knn_k, knn_avg, knn_clip
        self.skill_search, self.search_size = skill_search, search_size
        self.state_net = mlp(obs_dim, hidden_dim, skill_dim)
        self.pred_net = mlp(2 * skill_dim, hidden_dim, skill_dim)
        self.skill_net = (
            mlp(skill_dim, hidden_dim, skill_dim) if project_skill else torch.nn.Identity()
        )
        self.apply(weight_init)
        self.rms: RunningMeanStd | None = RunningMeanStd((1,)) if knn_rms else None
        self.opt = make_adam(self.parameters(), lr)
        # Skill-search state (finetuning), as buffers so that a checkpoint restores it.
        self.register_buffer("search_tried", torch.tensor(0))
        self.register_buffer("best_return", torch.tensor(-float("inf")))
        self.register_buffer("best_skill", torch.zeros(skill_dim))

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"cic": self.opt}

    def entropy_reward(self, rep: Tensor, skill: Tensor) -> Tensor:
        """(B, 1) particle entropy of the batch's next-state features."""
        return particle_entropy_reward(rep, rep, self.knn_k, self.knn_avg, self.knn_clip, self.rms)

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        skill = batch.extras["skill"]
        rep, next_rep = self.state_net(batch.obs), self.state_net(batch.next_obs)
        key = self.pred_net(torch.cat([rep, next_rep], dim=-1))
        loss, logits = cpc_loss(self.skill_net(skill), key, self.temperature)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            reward = self.entropy_reward(next_rep.detach(), skill)
            accuracy = logits.argmax(dim=1) == torch.arange(len(logits), device=logits.device)
        return reward, {
            f"intr/{self.name}_loss": loss.item(),
            f"intr/{self.name}_accuracy": accuracy.float().mean().item(),
        }

    def update(self, batch: Batch, step: int) -> dict[str, float]:
        return self.update_and_reward(batch, step)[1]

    @torch.no_grad()
    def compute_reward(self, batch: Batch) -> Tensor:
        return self.entropy_reward(self.state_net(batch.next_obs), batch.extras["skill"])

    # ------------------------------------------------------------------------------ skills
    def sample_skill(self) -> np.ndarray:
        """A pretraining skill."""
        return np.random.uniform(0.0, 1.0, self.skill_dim).astype(np.float32)

    def fixed_skill(self) -> np.ndarray:
        return np.full(self.skill_dim, 0.5, np.float32)

    def candidate(self, index: int) -> np.ndarray:
        """The `index`-th skill a search tries: constant skills at the bin centres of [0, 1]."""
        return np.full(self.skill_dim, (index + 0.5) / self.search_size, np.float32)

    @property
    def searching(self) -> bool:
        return self.skill_search != self.SEARCHES[0] and int(self.search_tried) < self.search_size

    def init_meta(self) -> Meta:
        if not self.finetuning:
            return {"skill": self.sample_skill()}
        if self.skill_search == self.SEARCHES[0]:
            return {"skill": self.fixed_skill()}
        if self.searching:
            return {"skill": self.candidate(int(self.search_tried))}
        return {"skill": self.best_skill.cpu().numpy().copy()}

    def update_meta(self, meta: Meta, global_step: int, time_step: TimeStep) -> Meta:
        if not self.finetuning and global_step % self.update_skill_every_step == 0:
            return {"skill": self.sample_skill()}
        return meta  # finetuning: one skill per episode

    def observe_episode(self, meta: Meta, episode_return: float) -> None:
        """Scores the candidate the episode ran with; the search ends after `search_size`."""
        if not (self.finetuning and self.searching):
            return
        if episode_return > float(self.best_return):
            self.best_return.fill_(episode_return)
            self.best_skill.copy_(torch.as_tensor(meta["skill"]))
        self.search_tried += 1
