"""ProtoRL — RL with Prototypical Representations (Yarats et al., 2021, arXiv:2102.11271).

A SwAV-style clustering objective shapes a 128-d embedding of the state: the online branch
(predictor → projector) predicts the Sinkhorn–Knopp cluster assignment over 512 prototypes that
an EMA target predictor gives the next state. Exploration comes from a particle entropy estimate in
that embedding: each update enqueues one candidate per prototype into a FIFO queue, and the reward
is the distance from the embedded next state to its k-th nearest candidate.

Module names follow URLB's states version (`predictor`: Linear obs → 128, `projector`: MLP on
top); the paper calls them projection and predictor. The "encoder" is the identity for states, so
nothing of ProtoRL touches the critic. Deviation from URLB: the k-NN sees only queue rows that
hold a candidate (URLB also measures against the still-zero rows during its first three updates).
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from selfref.agents.base import URLMethod, settings
from selfref.agents.knn import knn_distances
from selfref.replay import Batch
from selfref.schema import ProtoConfig
from selfref.utils import make_adam, soft_update, weight_init


def sinkhorn_knopp(scores: Tensor, num_iters: int = 3) -> Tensor:
    """Equipartitioned soft assignment of B samples to K prototypes, (B, K) → (B, K).

    Alternately rescales exp(scores) so every prototype gets mass 1/K and every sample 1/B;
    the result is then normalised per sample (rows sum to 1). `scores` already include the
    temperature (URLB passes scores / tau)."""
    q = torch.exp(scores - scores.max())
    q = q / q.sum()
    num_samples, num_protos = q.shape
    for _ in range(num_iters):
        q = q / (q.sum(dim=0, keepdim=True) * num_protos)
        q = q / (q.sum(dim=1, keepdim=True) * num_samples)
    return q / q.sum(dim=1, keepdim=True)


class ProtoRL(URLMethod):
    name = "proto"
    init_whole_critic = True  # URLB's ProtoRL `init_from` copies the critic, heads included

    queue: Tensor
    num_enqueued: Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: ProtoConfig | None = None,
        **overrides: Any,
    ) -> None:
        """`hidden_dim` is accepted for the common interface but unused: URLB sizes ProtoRL's
        networks by `pred_dim` and `proj_dim` only."""
        super().__init__()
        cfg = settings(ProtoConfig, cfg, overrides)
        self.cfg: ProtoConfig = cfg
        self.tau, self.topk, self.sinkhorn_iters = cfg.tau, cfg.topk, cfg.sinkhorn_iters
        self.predictor_target_tau = cfg.predictor_target_tau
        self.predictor = nn.Linear(obs_dim, cfg.pred_dim)
        self.projector = nn.Sequential(
            nn.Linear(cfg.pred_dim, cfg.proj_dim),
            nn.ReLU(),
            nn.Linear(cfg.proj_dim, cfg.pred_dim),
        )
        self.protos = nn.Linear(cfg.pred_dim, cfg.num_protos, bias=False)
        self.apply(weight_init)
        self.predictor_target = copy.deepcopy(self.predictor).requires_grad_(False)
        self.normalize_protos()
        # FIFO of candidate embeddings; buffers, so that checkpoints carry the queue.
        self.register_buffer("queue", torch.zeros(cfg.queue_size, cfg.pred_dim))
        self.register_buffer("num_enqueued", torch.zeros((), dtype=torch.long))
        self.opt = make_adam(
            [*self.predictor.parameters(), *self.projector.parameters(), *self.protos.parameters()],
            cfg.lr,
        )

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"proto": self.opt}

    @torch.no_grad()
    def normalize_protos(self) -> None:
        self.protos.weight.copy_(F.normalize(self.protos.weight, dim=1))

    def embed(self, obs: Tensor) -> Tensor:
        """Unit-norm embedding the queue and the reward live in, (B, pred_dim)."""
        return F.normalize(self.predictor(obs), dim=1)

    def _learn(self, batch: Batch, step: int) -> dict[str, float]:
        """Cross-entropy between the online prediction for s and the target's Sinkhorn
        assignment for s' (n steps later), then re-normalise the prototypes and step the EMA."""
        s = F.normalize(self.projector(self.predictor(batch.obs)), dim=1)
        log_p = F.log_softmax(self.protos(s) / self.tau, dim=1)
        with torch.no_grad():
            t = F.normalize(self.predictor_target(batch.next_obs), dim=1)
            q = sinkhorn_knopp(self.protos(t) / self.tau, self.sinkhorn_iters)
        loss = -(q * log_p).sum(dim=1).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.normalize_protos()
        soft_update(self.predictor_target, self.predictor, self.predictor_target_tau)
        return {
            "intr/proto_loss": loss.item(),
            "intr/proto_protos_used": float(q.argmax(dim=1).unique().numel()),
        }

    @torch.no_grad()
    def enqueue(self, z: Tensor) -> None:
        """One candidate per prototype, sampled from a softmax over the batch of its (untempered,
        as in URLB) cosine similarities, written FIFO over the oldest rows."""
        prob = F.softmax(self.protos(z).T, dim=1)  # (K, B)
        candidates = z[torch.multinomial(prob, 1).squeeze(1)]
        size = self.queue.shape[0]
        rows = (self.num_enqueued + torch.arange(len(candidates), device=z.device)) % size
        self.queue[rows] = candidates
        self.num_enqueued += len(candidates)

    def _reward(self, z: Tensor) -> Tensor:
        filled = self.queue[: int(self.num_enqueued.clamp(max=self.queue.shape[0]))]
        if len(filled) < self.topk:  # before the first update: nothing to measure against
            return z.new_zeros(z.shape[0], 1)
        return knn_distances(z, filled, self.topk)[:, -1:]

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """The update, then the reward: distance from each embedded next state to its
        `topk`-th nearest candidate in the queue, after enqueuing this batch's candidates
        (URLB's order)."""
        metrics = self._learn(batch, step)
        with torch.no_grad():
            z = self.embed(batch.next_obs)
            self.enqueue(z)
            return self._reward(z), metrics

    @torch.no_grad()
    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        """Against the queue as it is (its candidates come from replay batches): nothing is
        enqueued."""
        return self._reward(self.embed(batch.next_obs))
