"""MOSS — A Mixture of Surprises for Unsupervised RL (Zhao et al., 2022, arXiv:2210.06702).

CIC with two modes per episode. The episode is cut into `partitions` parts that alternate between
"explore" (maximise the particle entropy, i.e. surprise) and "control" (minimise it: the reward
is negated), so the agent learns both behaviours without assuming which one a domain rewards.
The mode is encoded in the skill, so actor and critic know it: `sign` flips the skill's sign in
control mode, `half` keeps the first half of the dimensions in explore mode and the second half
in control mode (the other half zeroed). The kNN distances are standardised by running
statistics before the clip and the log, as in MOSS's code (`minus_mean`).

Deviations from MOSS's code (docs/methods/moss.md): σ is the running std (its code: the
variance); the mode switches exactly at part boundaries, with a fresh skill; the episode length
is learnt from the first episode (all explore until then); the finetuning search scores whole
episodes, one candidate each, over both modes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from selfref.agents.base import Meta
from selfref.agents.cic import CIC
from selfref.agents.knn import knn_distances
from selfref.errors import ConfigError
from selfref.replay import Batch

if TYPE_CHECKING:
    from selfref.envs import TimeStep


class MOSS(CIC):
    name = "moss"
    SEARCHES: ClassVar[tuple[str, ...]] = ("constant", "grid", "random")

    episode_steps: Tensor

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
        skill_search: str = "grid",
        search_size: int = 4,
        skill_mode: str = "sign",
        partitions: float = 2.0,
    ) -> None:
        if skill_mode not in ("sign", "half"):
            raise ConfigError(f"unknown skill_mode {skill_mode!r}; valid choices: sign, half")
        super().__init__(
            obs_dim, action_dim, hidden_dim, skill_dim, update_skill_every_step, temperature, lr,
            project_skill, knn_k, knn_avg, knn_rms, knn_clip, skill_search, search_size,
        )  # fmt: skip
        self.skill_mode, self.partitions = skill_mode, partitions
        self.register_buffer("episode_steps", torch.tensor(0))  # learnt episode length
        self._t = 0  # step within the current training episode

    # -------------------------------------------------------------------------------- modes
    def control_at(self, t: int) -> bool:
        """Mode of episode step t: parts of length episode_steps / partitions alternate,
        starting with explore."""
        interval = int(int(self.episode_steps) // self.partitions)
        return interval > 0 and (t // interval) % 2 == 1

    def encode(self, u: np.ndarray, control: bool) -> np.ndarray:
        """The skill for base values u ∈ [0, 1]^d in a mode."""
        if self.skill_mode == "sign":
            return (-u if control else u).astype(np.float32)
        out, half = u.astype(np.float32).copy(), self.skill_dim // 2
        if control:
            out[:half] = 0.0
        else:
            out[half:] = 0.0
        return out

    def is_control(self, skill: Any) -> Any:
        """Decodes the mode from skills (tensor or array, (..., d) → (...) bool)."""
        if self.skill_mode == "sign":
            return skill.sum(-1) < 0
        half = self.skill_dim // 2
        return abs(skill[..., :half]).sum(-1) < abs(skill[..., half:]).sum(-1)

    # ------------------------------------------------------------------------------- reward
    def entropy_reward(self, rep: Tensor, skill: Tensor) -> Tensor:
        """log(1 + mean_k max(0, (d − μ)/σ − clip)), with μ, σ the running statistics of the
        kNN distances d; negated for transitions acted in control mode."""
        dist = knn_distances(rep, rep, self.knn_k)
        if not self.knn_avg:
            dist = dist[:, -1:]
        flat = dist.reshape(-1, 1)
        if self.rms is not None:
            self.rms.update(flat)
            flat = (flat - self.rms.mean) / (self.rms.var.sqrt() + 1e-8)
        flat = (flat - self.knn_clip).clamp_min(0.0)
        reward = torch.log1p(flat.reshape(dist.shape).mean(dim=1, keepdim=True))
        return torch.where(self.is_control(skill).unsqueeze(1), -reward, reward)

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        reward, metrics = super().update_and_reward(batch, step)
        control = self.is_control(batch.extras["skill"]).float().mean().item()
        return reward, {**metrics, "intr/moss_control_frac": control}

    # ------------------------------------------------------------------------------ skills
    def sample_skill(self) -> np.ndarray:
        """A pretraining skill in the mode of the current episode step."""
        return self.encode(super().sample_skill(), self.control_at(self._t))

    def fixed_skill(self) -> np.ndarray:
        return self.encode(super().fixed_skill(), control=False)

    def candidate(self, index: int) -> np.ndarray:
        """grid: constant levels at bin centres, alternating explore/control; random: a
        pretraining skill of a random mode."""
        if self.skill_search == "random":
            u = np.random.uniform(0.0, 1.0, self.skill_dim)
            return self.encode(u, control=bool(np.random.rand() < 0.5))
        levels = (self.search_size + 1) // 2
        u = np.full(self.skill_dim, (index // 2 + 0.5) / levels)
        return self.encode(u, control=index % 2 == 1)

    def init_meta(self) -> Meta:
        self._t = 0
        return super().init_meta()

    def update_meta(self, meta: Meta, global_step: int, time_step: TimeStep) -> Meta:
        """Pretraining: a new skill every `update_skill_every_step` steps and at each switch of
        mode. Finetuning: one skill per episode."""
        if self.finetuning:
            return meta
        switch = self.control_at(self._t) != bool(self.is_control(meta["skill"]))
        if switch or global_step % self.update_skill_every_step == 0:
            meta = {"skill": self.sample_skill()}
        self._t += 1
        return meta

    def observe_episode(self, meta: Meta, episode_return: float) -> None:
        if not self.finetuning:
            self.episode_steps.fill_(self._t)
        super().observe_episode(meta, episode_return)
