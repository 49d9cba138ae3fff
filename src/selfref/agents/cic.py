"""CIC — Contrastive Intrinsic Control (Laskin et al., 2022, arXiv:2202.00161).

Skills z ~ U[0,1]^64, resampled every 50 steps. A state net φ, a skill net g and a predictor h
are trained with a contrastive (CPC) loss matching each transition's embedding h(φ(s), φ(s′)) to
its own skill g(z) against the batch's other skills; the reward, APT's particle entropy of φ(s′)
within the batch, spreads the transitions the skills produce. As CIC's code (`agent/cic.py`,
`compute_apt_reward`): φ after this step's update, the k = 16 nearest (the row itself at 0), each
distance divided by the running *variance* of the kNN distances (updated with this batch first;
CIC's `RMS` calls it `moving_std`), minus 5e-4, floored at 0, averaged, log(1 + ·). The CPC loss
is CIC's code's form (`cpc_loss=infonce`: the standard in-batch cross-entropy instead).
Finetuning: CIC's fixed skill 0.5·1, or the paper's search (`skill_search=grid`): constant skills
tried one episode each, keeping the best return.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from selfref.agents.base import Meta, RunningMeanStd, URLMethod, settings
from selfref.agents.knn import knn_distances
from selfref.replay import Batch
from selfref.schema import CIC_SEARCHES, CICConfig
from selfref.utils import make_adam, mlp, weight_init

if TYPE_CHECKING:
    from selfref.envs import TimeStep


def cpc_loss(query: Tensor, key: Tensor, temperature: float) -> tuple[Tensor, Tensor]:
    """InfoNCE with in-batch negatives: (mean loss, logits). Row i's positive is column i."""
    logits = F.normalize(query, dim=-1) @ F.normalize(key, dim=-1).T / temperature
    targets = torch.arange(len(logits), device=logits.device)
    return F.cross_entropy(logits, targets), logits


def cic_cpc_loss(query: Tensor, key: Tensor, temperature: float) -> tuple[Tensor, Tensor]:
    """CIC's code's form (also MOSS's `cpc_loss`): −log(pos_i / (max(Σ_j e^{l_ij} − e^{1/T}, 1e−6)
    + 1e−6)), with pos_i = e^{l_ii}; subtracting e^{1/T} stands in for removing the positive from
    the denominator (exact only when q̂_i·k̂_i = 1). Returns (mean loss, logits l)."""
    logits = F.normalize(query, dim=-1) @ F.normalize(key, dim=-1).T / temperature
    neg = (logits.exp().sum(dim=-1) - math.exp(1.0 / temperature)).clamp_min(1e-6)
    loss = -torch.log(logits.diagonal().exp() / (neg + 1e-6))
    return loss.mean(), logits


class CIC(URLMethod):
    name = "cic"
    needs_reference = True
    #: Finetuning skill choices: a fixed skill (the first entry) or a search over candidates.
    SEARCHES: ClassVar[tuple[str, ...]] = CIC_SEARCHES
    #: CIC's `RMS` uses `torch.var` (Bessel-corrected) for a batch's variance; MOSS's
    #: `running_stats` uses `jnp.var` (population).
    RMS_UNBIASED: ClassVar[bool] = True

    search_tried: Tensor
    best_return: Tensor
    best_skill: Tensor

    #: Which state's φ is measured against the batch's φ(s′) (MOSS can use φ(s)); whether the
    #: running mean is subtracted before the division (MOSS's `minus_mean`).
    knn_source: str = "next_obs"
    minus_mean: bool = False

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: CICConfig | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        cfg = settings(CICConfig, cfg, overrides)
        self.cfg: CICConfig = cfg
        self.skill_dim, self.temperature = cfg.skill_dim, cfg.temperature
        self.update_skill_every_step = cfg.update_skill_every_step
        self.knn_k, self.knn_avg, self.knn_clip = cfg.knn_k, cfg.knn_avg, cfg.knn_clip
        self.knn_rms_stat, self.reward_after_update = cfg.knn_rms_stat, cfg.reward_after_update
        self.cpc_form = cfg.cpc_loss
        self.skill_search, self.search_size = cfg.skill_search, cfg.search_size
        self.state_net = mlp(obs_dim, hidden_dim, cfg.skill_dim)
        self.pred_net = mlp(2 * cfg.skill_dim, hidden_dim, cfg.skill_dim)
        self.skill_net = (
            mlp(cfg.skill_dim, hidden_dim, cfg.skill_dim)
            if cfg.project_skill
            else torch.nn.Identity()
        )
        self.apply(weight_init)
        self.rms: RunningMeanStd | None = (
            RunningMeanStd((1,), unbiased=self.RMS_UNBIASED) if cfg.knn_rms else None
        )
        self.opt = make_adam(self.parameters(), cfg.lr)
        # Skill-search state (finetuning), as buffers so that a checkpoint restores it.
        self.register_buffer("search_tried", torch.tensor(0))
        self.register_buffer("best_return", torch.tensor(-float("inf")))
        self.register_buffer("best_skill", torch.zeros(cfg.skill_dim))

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"cic": self.opt}

    # ------------------------------------------------------------------------------- reward
    def particles(self, rep: Tensor, next_rep: Tensor) -> tuple[Tensor, Tensor]:
        """(source, target) of the kNN from φ(s), φ(s′): each source row is measured against the
        target rows. CIC: φ(s′) against φ(s′)."""
        return (rep if self.knn_source == "obs" else next_rep), next_rep

    def encode_particles(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """`particles` with the current state net (φ(s) only computed when used)."""
        next_rep = self.state_net(batch.next_obs)
        rep = self.state_net(batch.obs) if self.knn_source == "obs" else next_rep
        return self.particles(rep, next_rep)

    def neighbour_distances(
        self, source: Tensor, target: Tensor, reference: Tensor | None = None
    ) -> Tensor:
        """(B, k) ascending distances of each source row to its k nearest target rows (in a
        batch: its own target row among them). With `reference` (another set's targets) the
        row's own target, ‖source_i − target_i‖ (0 for CIC), is kept as one of the k and the
        other k − 1 come from `reference`, so the scale matches the in-batch reward."""
        if reference is None:
            return knn_distances(source, target, self.knn_k)
        own = (source - target).norm(dim=-1, keepdim=True)
        nearest = knn_distances(source, reference, self.knn_k - 1)
        return torch.cat([own, nearest], dim=1).sort(dim=1).values

    def normaliser(self) -> Tensor:
        """The running statistic the distances are divided by (`knn_rms_stat`)."""
        assert self.rms is not None
        if self.knn_rms_stat == "var":
            return self.rms.var
        if self.knn_rms_stat == "std":
            return self.rms.var.sqrt() + 1e-8
        return self.rms.mean

    def clip(self, x: Tensor) -> Tensor:
        """max(x − knn_clip, 0), as CIC's `compute_apt_reward` (both branches)."""
        return (x - self.knn_clip).clamp_min(0.0)

    def knn_entropy(self, dist: Tensor, update: bool = True) -> Tensor:
        """(B, 1) log(1 + mean_k clip(normalised d)) from (B, k) distances; the running
        statistics are updated with the batch's distances first when `update`."""
        if not self.knn_avg:
            dist = dist[:, -1:]
        flat = dist.reshape(-1, 1)
        if self.rms is not None:
            if update:
                self.rms.update(flat)
            if self.minus_mean:
                flat = flat - self.rms.mean
            flat = flat / self.normaliser()
        flat = self.clip(flat)
        return torch.log(flat.reshape(dist.shape).mean(dim=1, keepdim=True) + 1.0)

    def entropy_reward(
        self,
        source: Tensor,
        target: Tensor,
        skill: Tensor,
        reference: Tensor | None = None,
        update: bool = True,
    ) -> Tensor:
        """(B, 1) particle entropy of the batch's transitions (see `neighbour_distances`)."""
        return self.knn_entropy(self.neighbour_distances(source, target, reference), update)

    def contrastive_loss(self, query: Tensor, key: Tensor) -> tuple[Tensor, Tensor]:
        form = cic_cpc_loss if self.cpc_form == "cic" else cpc_loss
        return form(query, key, self.temperature)

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        skill = batch.extras["skill"]
        rep, next_rep = self.state_net(batch.obs), self.state_net(batch.next_obs)
        key = self.pred_net(torch.cat([rep, next_rep], dim=-1))
        loss, logits = self.contrastive_loss(self.skill_net(skill), key)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            if self.reward_after_update:  # CIC's code: the reward re-encodes after the step
                source, target = self.encode_particles(batch)
            else:  # the loss's forward pass (MOSS's code: the pre-update parameters)
                source, target = self.particles(rep.detach(), next_rep.detach())
            reward = self.entropy_reward(source, target, skill)
            accuracy = logits.argmax(dim=1) == torch.arange(len(logits), device=logits.device)
        return reward, {
            f"intr/{self.name}_loss": loss.item(),
            f"intr/{self.name}_accuracy": accuracy.float().mean().item(),
        }

    @torch.no_grad()
    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        """Pure: the running statistics are read, not updated. With `reference`, each row's
        neighbours are `reference`'s φ(s′) (plus the row's own, see `neighbour_distances`)."""
        source, target = self.encode_particles(batch)
        ref = None if reference is None else self.state_net(reference.next_obs)
        return self.entropy_reward(source, target, batch.extras["skill"], ref, update=False)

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
