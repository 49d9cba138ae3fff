"""APS — Active Pretraining with Successor Features (Liu & Abbeel, 2021, arXiv:2108.13956).

Features φ(s) (L2-normalised, dim `sf_dim`) are trained to align with a task vector w, a random
unit vector resampled every `update_task_every_step` steps and fed to the agent as its skill. The
reward adds APT's particle entropy of φ(s′) (exploration) to w·φ(s′)/‖φ(s′)‖ (exploitation of w),
as URLB (`agent/aps.py`, `compute_intr_reward`; `utils.py`, `PBE`): φ after this step's update,
raw (unnormalised) features, the k = 12 nearest within the batch (the row itself at 0), divided by
the running mean of the kNN distances (updated with this batch first), minus 1e-4, floored at 0,
averaged, log(1 + ·). The critic is URLB's CriticSF: each Q head outputs successor features ψ
and Q = w·ψ (`agent.critic=task_input`: a scalar Q with w an input only). Finetuning regresses
the task reward on φ(s′) over the first `num_init_steps` transitions after the seed frames and
keeps that w fixed; `agent.task_fit=urlb` does what URLB's finetune.py does instead: every
`update_task_every_step` steps once the step counter passes `num_init_steps`, w from a replay
sample of `lstsq_batch_size` rows, n-step rewards on φ(s), by `lstsq(reward, φ)` — its arguments
swapped, so w ∝ Φᵀr rather than the least-squares solution (docs/methods/aps.md).
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from selfref.agents.base import Meta, RunningMeanStd, URLMethod, settings
from selfref.agents.knn import particle_entropy_reward
from selfref.replay import Batch, ReplayBuffer
from selfref.schema import APSConfig
from selfref.utils import make_adam, mlp, weight_init

if TYPE_CHECKING:
    from selfref.envs import TimeStep


def random_unit_vector(dim: int) -> np.ndarray:
    w = np.random.randn(dim).astype(np.float32)
    return w / np.linalg.norm(w)


#: How the finetuning task vector is solved for (`APS.fit_task`).


class APS(URLMethod):
    name = "aps"
    needs_reference = True

    task: Tensor
    fitted: Tensor
    start_row: Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: APSConfig | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        cfg = settings(APSConfig, cfg, overrides)
        self.cfg: APSConfig = cfg
        self.task_solver = cfg.task_solver
        self.skill_dim, self.update_task_every_step = cfg.sf_dim, cfg.update_task_every_step
        self.knn_k, self.knn_avg, self.knn_clip = cfg.knn_k, cfg.knn_avg, cfg.knn_clip
        self.reward_after_update = cfg.reward_after_update
        self.num_init_steps, self.num_seed_steps = cfg.num_init_steps, 0
        self.critic_features = cfg.sf_dim if cfg.critic == "sf" else 0
        self.phi = mlp(obs_dim, hidden_dim, cfg.sf_dim).apply(weight_init)
        self.rms: RunningMeanStd | None = RunningMeanStd((1,)) if cfg.knn_rms else None
        self.opt = make_adam(self.phi.parameters(), cfg.lr)
        # Finetuning state, as buffers so that a checkpoint restores it.
        self.register_buffer("task", torch.zeros(cfg.sf_dim))  # the regressed w
        self.register_buffer("fitted", torch.tensor(False))
        self.register_buffer("start_row", torch.tensor(-1))  # first post-seed transition's row

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"phi": self.opt}

    def features(self, obs: Tensor) -> Tensor:
        return F.normalize(self.phi(obs), dim=-1)

    def _reward(
        self, rep: Tensor, task: Tensor, reference: Tensor | None = None, update: bool = True
    ) -> tuple[Tensor, Tensor]:
        """(entropy reward on the raw features, w·φ/‖φ‖), each (B, 1). The entropy is measured
        within `rep` or, given `reference` (another set's raw features), against it; the running
        mean is updated only when `update`. URLB's `PBE` skips the clip when knn_clip < 0, which
        (distances being ≥ 0) equals a clip of 0."""
        ent = particle_entropy_reward(
            rep,
            reference,
            k=self.knn_k,
            average=self.knn_avg,
            clip=max(self.knn_clip, 0.0),
            rms=self.rms,
            update_rms=update,
        )
        sf = (task * F.normalize(rep, dim=-1)).sum(dim=-1, keepdim=True)
        return ent, sf

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """One step of φ on −w·φ̂(s′), then the reward on φ(s′) re-encoded after the step (URLB);
        `reward_after_update=false` reuses the loss's pre-update forward pass instead."""
        task = batch.extras["skill"]
        rep = self.phi(batch.next_obs)
        loss = -(task * F.normalize(rep, dim=-1)).sum(dim=-1).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            if self.reward_after_update:
                rep = self.phi(batch.next_obs)
            ent, sf = self._reward(rep.detach(), task)
        return ent + sf, {
            "intr/aps_loss": loss.item(),
            "intr/aps_ent_reward": ent.mean().item(),
            "intr/aps_sf_reward": sf.mean().item(),
        }

    @torch.no_grad()
    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        """Pure: the running mean is read, not updated. With `reference`, the entropy's
        neighbours are `reference`'s φ(s′) (k − 1 of them, plus the row itself at 0)."""
        ref = None if reference is None else self.phi(reference.next_obs)
        ent, sf = self._reward(self.phi(batch.next_obs), batch.extras["skill"], ref, update=False)
        return ent + sf

    # ------------------------------------------------------------------------------ skills
    def init_meta(self) -> Meta:
        if bool(self.fitted):
            return {"skill": self.task.cpu().numpy().copy()}
        return {"skill": random_unit_vector(self.skill_dim)}

    def update_meta(self, meta: Meta, global_step: int, time_step: TimeStep) -> Meta:
        if bool(self.fitted) or global_step % self.update_task_every_step == 0:
            return self.init_meta()
        return meta

    # ------------------------------------------------------------------------- finetuning
    def start_finetune(self, num_seed_steps: int) -> None:
        super().start_finetune(num_seed_steps)
        self.num_seed_steps = num_seed_steps

    def finetune_step(self, replay: ReplayBuffer, global_step: int) -> None:
        """Called after each stored transition. The transition acted at step `num_seed_steps`
        (the first after the seed frames) is the newest row when `global_step` is one more; the
        fit runs as soon as `num_init_steps` transitions from there on are complete."""
        if self.cfg.task_fit == "urlb":
            self._urlb_refit(replay, global_step)
            return
        if bool(self.fitted) or global_step <= self.num_seed_steps:
            return
        if int(self.start_row) < 0:
            self.start_row.fill_(replay.newest_row())
        if global_step - self.num_seed_steps <= self.num_init_steps:
            return  # fewer than num_init_steps complete transitions since the seed frames
        rows = replay.complete_since(int(self.start_row))
        if len(rows) < self.num_init_steps:
            return
        next_obs, reward = replay.one_step(rows[: self.num_init_steps])
        # Copies, not views of numpy's memory: LAPACK's least squares rounds differently with
        # the data's alignment, and torch's own buffers are always 64-byte aligned (a view
        # made seeded runs differ in the 9th digit).
        device = self.task.device
        self.fit_task(
            torch.tensor(next_obs, device=device), torch.tensor(reward, device=device)[:, None]
        )

    @torch.no_grad()
    def _urlb_refit(self, replay: ReplayBuffer, global_step: int) -> None:
        """URLB's `regress_meta`, at the steps its finetune.py calls it: `global_step` is the
        step counter the next action is taken at (seed frames included), so the refit precedes
        that action as in URLB. Its `torch.linalg.lstsq(reward, rep)` solves min ‖r·x − Φ‖ for
        a 1 × sf_dim row x = rᵀΦ / rᵀr: normalised, w = Φᵀr / ‖Φᵀr‖, computed here in that
        closed form (in float64: the same direction, the same in every process)."""
        every = self.update_task_every_step
        if global_step <= self.num_init_steps or global_step % every:
            return
        batch = replay.sample(self.cfg.lstsq_batch_size)
        phi = self.features(batch.obs).double()
        w = (phi * batch.reward.double()).sum(dim=0)
        norm = w.norm()
        if not torch.isfinite(norm) or norm < 1e-12:  # URLB: 0/0; no task reward seen yet
            return
        self.task.copy_((w / norm).float())
        self.fitted.fill_(True)

    @torch.no_grad()
    def fit_task(self, next_obs: Tensor, reward: Tensor) -> None:
        """w = argmin ‖Φw − r‖² (Φ: N × sf_dim features, r: N × 1), normalised to unit length
        as URLB; a zero solution (no task reward seen yet) falls back to a random unit w.
        `normal`: the normal equations ΦᵀΦ w = Φᵀr in float64, the same minimiser, computed
        the same way in every process (`lstsq`, URLB's call, rounds differently from one
        process to the next on MKL, so seeded runs would not repeat)."""
        phi = self.features(next_obs)
        w = None
        if self.task_solver == "normal":
            phi64, r64 = phi.double(), reward.double()
            w64, info = torch.linalg.solve_ex(phi64.T @ phi64, phi64.T @ r64)
            if int(info) == 0:  # else a singular ΦᵀΦ: lstsq's minimum-norm solution below
                w = w64[:, 0].float()
        if w is None:
            w = torch.linalg.lstsq(phi, reward).solution[:, 0]
        norm = w.norm()
        if not torch.isfinite(norm) or norm < 1e-8:
            warnings.warn("APS: degenerate task regression; keeping a random w", stacklevel=3)
            w, norm = torch.as_tensor(random_unit_vector(self.skill_dim)), torch.tensor(1.0)
        self.task.copy_(w / norm)
        self.fitted.fill_(True)
