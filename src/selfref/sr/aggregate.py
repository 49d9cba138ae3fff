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
        """x: (B, in_dim) attention-query input; refs: (B, k·D, obs_dim) retrieved states (or
        `with_steps` tokens) → u: (B, U)."""
        if self.encoder == "linear":
            mixed = self._attend(x, refs)
            u = torch.einsum("bhe,hed->bhd", mixed, self._value_blocks()).flatten(1)
            u = u + self.v_enc.bias  # type: ignore[operator]
        else:
            u = self.token_attention(x, refs[..., : self.obs_dim])
        return self.out(u)

    def _tokens(self, refs: Tensor) -> Tensor:
        if refs.shape[-1] == self.obs_dim + self.traj_len:
            return refs
        return with_steps(refs, self.traj_len)

    def _attend(self, x: Tensor, refs: Tensor) -> Tensor:
        """Linear path: per head, Σ_j α_hj [s_j, onehot(t_j)] = [Σ α s, β]: (B, H, obs + D).

        Scores are q_h · (W_{k,h} s_j + T_{h,t_j}) = (W_{k,h}ᵀ q_h, T_h q_h) · [s_j, onehot(t_j)],
        so one batched matmul over the step-augmented tokens gives them, and one more gives
        the attention-weighted states and the attention mass of each step index."""
        tokens = self._tokens(refs)
        b = tokens.shape[0]
        h, dh = self.heads, self.head_dim
        k_enc: nn.Linear = self.k_enc  # type: ignore[assignment]
        # [W_{k,h}ᵀ | T_hᵀ] per head: (H, dh, obs + D)
        keys = torch.cat(
            [k_enc.weight.view(h, dh, self.obs_dim), self.time.view(-1, h, dh).permute(1, 2, 0)],
            dim=2,
        )
        q = self.q_enc(x).view(b, h, dh) * (1.0 / math.sqrt(dh))
        qk = torch.einsum("bhd,hde->bhe", q, keys)  # (B, H, obs + D)
        alpha = torch.softmax(torch.bmm(qk, tokens.transpose(1, 2)), dim=-1)  # (B, H, N)
        return torch.bmm(alpha, tokens)

    def _value_blocks(self) -> Tensor:
        """[W_{v,h}ᵀ ; T_h] per head: (H, obs + D, dh), so that z_h = [Σ α s, β]_h @ block + b_v."""
        h, dh = self.heads, self.head_dim
        v_enc: nn.Linear = self.v_enc  # type: ignore[assignment]
        wv = v_enc.weight.view(h, dh, self.obs_dim).transpose(1, 2)  # (H, obs, dh)
        t = self.time.view(self.traj_len, h, dh).transpose(0, 1)  # (H, D, dh)
        return torch.cat([wv, t], dim=1)

    def project(self, x: Tensor, refs: Tensor, weight: Tensor) -> Tensor:
        """u @ weight, the reference vector's contribution to the layer that consumes it, for
        weight (U, out) → (B, out) or (n, U, out) → (n, B, out), without forming u.

        u is linear in [Σα s, β] (per head), so u @ W = [Σα s, β] @ A + c with A assembled
        from the value encoder, the time embedding, the output projection and W: one
        (H·(obs+D))-wide matmul per sample instead of two U-wide ones. Same function and
        parameters as `forward(x, refs) @ weight`, hence the same gradients."""
        if self.encoder != "linear" or refs.shape[0] < 64:
            # Few rows (acting): assembling A would cost more than forming u.
            return self.forward(x, refs) @ weight
        h, dh = self.heads, self.head_dim
        mixed = self._attend(x, refs)
        blocks = self._value_blocks()  # (H, obs + D, dh)
        bias: Tensor = self.v_enc.bias  # type: ignore[assignment]
        if isinstance(self.out, nn.Linear):
            wo = self.out.weight.T.reshape(h, dh, self.ref_dim)  # W_oᵀ's rows per head
            a = (blocks @ wo).flatten(0, 1) @ weight  # (…, H·(obs + D), out)
            const = (bias @ self.out.weight.T + self.out.bias) @ weight
        else:
            a = (blocks @ weight.unflatten(-2, (h, dh))).flatten(-3, -2)
            const = bias @ weight
        return mixed.flatten(1) @ a + const.unsqueeze(-2)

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


def with_steps(refs: Tensor, traj_len: int) -> Tensor:
    """(B, k·D, obs) retrieved states → tokens [s_j, onehot(t_j)]: (B, k·D, obs + D), with t_j the
    state's step index within its trajectory. Built once per batch and shared by the actor's,
    the critic's and the target critic's aggregators."""
    b, n, _ = refs.shape
    steps = torch.eye(traj_len, dtype=refs.dtype, device=refs.device)
    steps = steps.repeat(n // traj_len, 1).expand(b, -1, -1)
    return torch.cat([refs, steps], dim=-1)
