"""MOSS — A Mixture of Surprises for Unsupervised RL (Zhao et al., 2022, arXiv:2210.06702).

CIC with two modes per episode. The episode is cut into `partitions` parts that alternate between
"explore" (maximise the particle entropy, i.e. surprise) and "control" (minimise it: the reward
is negated), so the agent learns both behaviours without assuming which one a domain rewards.
The mode is encoded in the skill, so actor and critic know it: `sign` flips the skill's sign in
control mode, `half` keeps the first half of the dimensions in explore mode and the second half
in control mode (the other half zeroed).

The reward, as MOSS's code (`core/intrinsic/multimodal_cic.py`, `particle_based_entropy` in
`core/calculations/losses.py`): with the state net *before* this step's update, the distances
from φ(s_i) to every φ(s′_j) of the batch (both modes together), the k = 16 smallest, each
standardised as (d − μ)/v with μ, v the running mean and (population) variance of those distances
(updated with this batch first; MOSS's code calls v `std`), minus 5e-4, floored at 0, averaged,
log(1 + ·), negated for control-mode rows.

Deviations from MOSS's code (docs/methods/moss.md): the mode switches exactly at part boundaries,
with a fresh skill; the episode length is learnt from the first episode (all explore until then);
the `grid`/`random` finetuning searches score whole episodes, one candidate each.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from selfref.agents.base import Meta, settings
from selfref.agents.cic import CIC
from selfref.replay import Batch
from selfref.schema import MOSS_SEARCHES, MOSSConfig

if TYPE_CHECKING:
    from selfref.envs import TimeStep


class MOSS(CIC):
    name = "moss"
    SEARCHES: ClassVar[tuple[str, ...]] = MOSS_SEARCHES
    #: MOSS's `running_stats` uses `jnp.var` (population variance) for a batch.
    RMS_UNBIASED: ClassVar[bool] = False

    episode_steps: Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: MOSSConfig | None = None,
        **overrides: Any,
    ) -> None:
        cfg = settings(MOSSConfig, cfg, overrides)
        super().__init__(obs_dim, action_dim, hidden_dim, cfg)
        self.cfg: MOSSConfig = cfg
        self.minus_mean, self.knn_source = cfg.minus_mean, cfg.knn_source
        self.skill_mode, self.partitions = cfg.skill_mode, cfg.partitions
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
    def clip(self, x: Tensor) -> Tensor:
        """As MOSS's `particle_based_entropy`: with `knn_avg` the clip (and the floor at 0) only
        applies when knn_clip ≥ 0; the k-th-neighbour branch always applies it."""
        if self.knn_avg and self.knn_clip < 0.0:
            return x
        return (x - self.knn_clip).clamp_min(0.0)

    def entropy_reward(
        self,
        source: Tensor,
        target: Tensor,
        skill: Tensor,
        reference: Tensor | None = None,
        update: bool = True,
    ) -> Tensor:
        """CIC's kNN entropy with MOSS's standardisation, negated for transitions acted in
        control mode (decoded from their skill)."""
        reward = super().entropy_reward(source, target, skill, reference, update)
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
        """MOSS's `constant_fixed_skill`: 0.5 in every dimension, whatever the `skill_mode` (for
        `sign` the explore skill u = 0.5·1)."""
        return super().fixed_skill()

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
