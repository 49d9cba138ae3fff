"""The aggregator: multi-head cross-attention from the current state to the k×D retrieved states.

    Q = QEncoder([s_t, skill]),  K = KEncoder(E) + T,  V = VEncoder(E) + T,  u = MHA(Q, K, V) ∈ R^U

with T a learnable embedding of each retrieved state's step index 0..D−1 within its trajectory.

With linear K/V encoders (the default) the attention never forms the k·D tokens of width U.
Per head h, with q_h the head's query and W_{k,h}, W_{v,h} its rows of the encoders:

    score_hj = q_h · (W_{k,h} s_j + b_{k,h} + T_{h,t(j)})
             = (W_{k,h}ᵀ q_h) · s_j + q_h · T_{h,t(j)} + c
    u_h      = Σ_j α_hj (W_{v,h} s_j + b_{v,h} + T_{h,t(j)})
             = W_{v,h} (Σ_j α_hj s_j) + b_{v,h} + T_hᵀ β_h

where c = q_h · b_{k,h} is the same for every token (softmax ignores it, so the linear K encoder
has no bias) and β_h sums the
attention each step index receives. So each token costs O(obs_dim) per head instead of O(U):
this is the same function as materialised attention (tests check it against
`F.scaled_dot_product_attention`), just computed in the order that is cheap for small states.
`encoder="mlp"` gives K/V encoders with a hidden layer, computed token by token.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ENCODERS = ("linear", "mlp")


class Aggregator(nn.Module):
    def __init__(
        self,
        in_dim: int,
        obs_dim: int,
        traj_len: int,
        ref_dim: int = 256,
        heads: int = 4,
        encoder: str = "linear",
        out_proj: bool = True,
    ) -> None:
        super().__init__()
        if ref_dim % heads:
            raise ValueError(f"sr.ref_dim={ref_dim} is not divisible by sr.heads={heads}")
        self.obs_dim, self.traj_len, self.ref_dim, self.heads = obs_dim, traj_len, ref_dim, heads
        self.head_dim = ref_dim // heads
        self.encoder = encoder
        self.q_enc = nn.Linear(in_dim, ref_dim)
        if encoder == "linear":
            # No bias: it adds the same score to every token of a head, which softmax ignores.
            self.k_enc: nn.Module = nn.Linear(obs_dim, ref_dim, bias=False)
            self.v_enc: nn.Module = nn.Linear(obs_dim, ref_dim)
        elif encoder == "mlp":
            self.k_enc = nn.Sequential(
                nn.Linear(obs_dim, ref_dim), nn.ReLU(), nn.Linear(ref_dim, ref_dim)
            )
            self.v_enc = nn.Sequential(
                nn.Linear(obs_dim, ref_dim), nn.ReLU(), nn.Linear(ref_dim, ref_dim)
            )
        else:
            raise ValueError(f"unknown sr.encoder {encoder!r}; valid choices: linear, mlp")
        self.time = nn.Parameter(torch.randn(traj_len, ref_dim) * 0.02)
        self.out: nn.Module = nn.Linear(ref_dim, ref_dim) if out_proj else nn.Identity()

    def forward(self, x: Tensor, refs: Tensor) -> Tensor:
        """x: (B, in_dim) attention-query input; refs: (B, k·D, obs_dim) → u: (B, U)."""
        if self.encoder == "linear":
            u = self._linear_attention(x, refs)
        else:
            u = self.token_attention(x, refs)
        return self.out(u)

    def _attend(self, x: Tensor, refs: Tensor) -> tuple[Tensor, Tensor]:
        """Linear path: per head, Σ_j α_hj s_j (B, H, obs) and β_h (B, H, D)."""
        b, n, _ = refs.shape
        h, dh, steps = self.heads, self.head_dim, self.traj_len
        k_enc: nn.Linear = self.k_enc  # type: ignore[assignment]
        wk = k_enc.weight.view(h, dh, self.obs_dim)
        t = self.time.view(steps, h, dh)
        q = self.q_enc(x).view(b, h, dh) * (1.0 / math.sqrt(dh))
        qk = torch.einsum("bhd,hdo->bho", q, wk)  # W_kᵀ q per head: (B, H, obs)
        scores = torch.bmm(qk, refs.transpose(1, 2))  # (B, H, N)
        time_scores = torch.einsum("bhd,thd->bht", q, t)  # (B, H, D)
        scores = (scores.view(b, h, -1, steps) + time_scores.unsqueeze(2)).view(b, h, n)
        alpha = torch.softmax(scores, dim=-1)
        mixed = torch.bmm(alpha, refs)  # Σ α s: (B, H, obs)
        per_step = alpha.view(b, h, -1, steps).sum(dim=2)  # β: (B, H, D)
        return mixed, per_step

    def _linear_attention(self, x: Tensor, refs: Tensor) -> Tensor:
        b = refs.shape[0]
        h, dh, steps = self.heads, self.head_dim, self.traj_len
        v_enc: nn.Linear = self.v_enc  # type: ignore[assignment]
        mixed, per_step = self._attend(x, refs)
        u = (
            torch.einsum("bho,hdo->bhd", mixed, v_enc.weight.view(h, dh, self.obs_dim))
            + v_enc.bias.view(h, dh)
            + torch.einsum("bht,thd->bhd", per_step, self.time.view(steps, h, dh))
        )
        return u.reshape(b, self.ref_dim)

    def project(self, x: Tensor, refs: Tensor, weight: Tensor) -> Tensor:
        """u @ weight, the reference vector's contribution to the layer that consumes it, for
        weight (U, out) → (B, out) or (n, U, out) → (n, B, out), without forming u.

        u is linear in [Σα s, β] (per head), so u @ W = [Σα s, β] @ (G W) + c, where G stacks
        the heads' value and time blocks (through the output projection): one (H·(obs+D))-wide
        GEMM per sample instead of two U-wide ones. Same function and parameters as
        `forward(x, refs) @ weight`, so the same gradients."""
        if self.encoder != "linear" or refs.shape[0] < 64:
            # Few rows (acting): assembling the combined matrix would cost more than forming u.
            return self.forward(x, refs) @ weight
        b = refs.shape[0]
        h, dh = self.heads, self.head_dim
        v_enc: nn.Linear = self.v_enc  # type: ignore[assignment]
        mixed, per_step = self._attend(x, refs)
        feats = torch.cat([mixed.reshape(b, -1), per_step.reshape(b, -1)], dim=1)
        wv = v_enc.weight.view(h, dh, self.obs_dim).transpose(1, 2)  # (H, obs, dh)
        t = self.time.view(self.traj_len, h, dh).transpose(0, 1)  # (H, D, dh)
        g = torch.cat([torch.block_diag(*wv.unbind(0)), torch.block_diag(*t.unbind(0))])
        bias: Tensor = v_enc.bias  # (U,): u = z W_oᵀ + b_o with z = feats G + b_v
        if isinstance(self.out, nn.Linear):
            g = g @ self.out.weight.T
            bias = bias @ self.out.weight.T + self.out.bias
        out = feats @ (g @ weight)
        return out + (bias @ weight).unsqueeze(-2)

    def token_attention(self, x: Tensor, refs: Tensor) -> Tensor:
        """Attention over materialised tokens (the textbook computation, before `out`)."""
        b, n, _ = refs.shape
        h, dh = self.heads, self.head_dim
        time = self.time.repeat(n // self.traj_len, 1)  # token j has step index j mod D
        keys = (self.k_enc(refs) + time).view(b, n, h, dh).transpose(1, 2)
        values = (self.v_enc(refs) + time).view(b, n, h, dh).transpose(1, 2)
        q = self.q_enc(x).view(b, h, 1, dh)
        u = F.scaled_dot_product_attention(q, keys, values)  # (B, H, 1, dh)
        return u.reshape(b, self.ref_dim)
