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
has no bias) and β_h sums the attention each step index receives. So each token costs
O(obs_dim) per head instead of O(U): the same function as materialised attention (tests check
it against `F.scaled_dot_product_attention`), computed in the order that is cheap for small
states. Both ends are linear in the parameters, so they fold (`Folded`): the query side into
one (in_dim → H·(obs + D)) map, the value side, with the output projection and the consumer's
weight, into one (H·(obs + D) → out) map. `project_many` then evaluates several aggregators
that attend from the same input to the same states (the actor's and the target critic's, on
the next state; under `compile=true` also the actor's and the stepped critic's in the actor's
step) as one attention with their heads side by side.

`encoder="mlp"` gives K/V encoders with a hidden layer, computed token by token.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from selfref.agents.extra import ExtraModule
from selfref.agents.onednn import addmm
from selfref.schema import SR_ENCODERS

ENCODERS = SR_ENCODERS


@dataclass(frozen=True)
class Folded:
    """A linear aggregator with its consumer's weight folded in (see the module doc).

    `x @ query + query_bias` gives each head's [W_{k,h}ᵀ q_h, T_h q_h] / √dh, (B, H·(obs + D));
    `z @ value + value_bias`, with z each head's [Σ α s, β] side by side, is u @ weight."""

    query: Tensor  # (in_dim, H·(obs + D))
    query_bias: Tensor  # (H·(obs + D),)
    value: Tensor  # (…, H·(obs + D), out)
    value_bias: Tensor  # (…, 1, out)


class Aggregator(ExtraModule):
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
        #: Its own products through oneDNN (`cpu_matmul=onednn`, set by `use_onednn`).
        self.onednn = False

    def forward(self, x: Tensor, refs: Tensor) -> Tensor:
        """x: (B, in_dim) attention-query input; refs: (B, k·D, obs_dim) retrieved states, each
        key's D states in time order → u: (B, U)."""
        if self.encoder == "linear":
            query, query_bias = self._query_fold()
            return self._u(mix(x, refs, query, query_bias, self.traj_len, self.onednn))
        return self.out(self.token_attention(x, refs))

    def _u(self, z: Tensor) -> Tensor:
        """u from the attention's per-head [Σ α s, β], z: (B, H, obs + D)."""
        u = torch.einsum("bhe,hed->bhd", z, self._value_blocks()).flatten(1)
        return self.out(u + self.v_enc.bias)  # type: ignore[operator]

    def fold_pays(self, batch: int, out: int) -> bool:
        """Whether folding the value side with an (U, out) weight takes fewer multiply-adds
        than forming u for `batch` rows: it does for small states and large batches (walker's
        24-d states at batch 512), not for one row (acting)."""
        e, u = self.heads * (self.obs_dim + self.traj_len), self.ref_dim
        folded = e * self.head_dim * u * isinstance(self.out, nn.Linear) + e * u * out
        folded += batch * e * out
        formed = batch * (e * self.head_dim + u * u * isinstance(self.out, nn.Linear) + u * out)
        return folded < formed

    def _query_fold(self) -> tuple[Tensor, Tensor]:
        """Per head, x ↦ [W_{k,h}ᵀ q_h, T_h q_h] / √dh as one linear map: (in, H·(obs + D))."""
        h, dh = self.heads, self.head_dim
        q_enc: nn.Linear = self.q_enc
        k_enc: nn.Linear = self.k_enc  # type: ignore[assignment]
        keys = torch.cat(  # [W_{k,h} | T_hᵀ] per head: (H, dh, obs + D)
            [k_enc.weight.view(h, dh, self.obs_dim), self.time.view(-1, h, dh).permute(1, 2, 0)],
            dim=2,
        ) * (1.0 / math.sqrt(dh))
        query = torch.einsum("hdi,hde->ihe", q_enc.weight.view(h, dh, -1), keys).flatten(1)
        query_bias = torch.einsum("hd,hde->he", q_enc.bias.view(h, dh), keys).flatten()
        return query, query_bias

    def _value_blocks(self) -> Tensor:
        """[W_{v,h}ᵀ ; T_h] per head: (H, obs + D, dh), so that z_h @ block + b_{v,h} = u_h."""
        h, dh = self.heads, self.head_dim
        v_enc: nn.Linear = self.v_enc  # type: ignore[assignment]
        wv = v_enc.weight.view(h, dh, self.obs_dim).transpose(1, 2)  # (H, obs, dh)
        t = self.time.view(self.traj_len, h, dh).transpose(0, 1)  # (H, D, dh)
        return torch.cat([wv, t], dim=1)

    def fold(self, weight: Tensor) -> Folded:
        """This (linear) aggregator followed by `weight` (U, out) as two linear maps around the
        attention. The same function and parameters as `forward(x, refs) @ weight`, hence the
        same gradients."""
        h, dh = self.heads, self.head_dim
        query, query_bias = self._query_fold()
        blocks = self._value_blocks()  # (H, obs + D, dh)
        bias: Tensor = self.v_enc.bias  # type: ignore[assignment]
        if isinstance(self.out, nn.Linear):
            wo = self.out.weight.T.reshape(h, dh, self.ref_dim)  # W_oᵀ's rows per head
            per_head = (blocks @ wo).flatten(0, 1)
            value = addmm(None, per_head, weight, self.onednn)  # (H·(obs + D), out)
            value_bias = (bias @ self.out.weight.T + self.out.bias) @ weight
        else:
            value = (blocks @ weight.view(h, dh, -1)).flatten(0, 1)
            value_bias = bias @ weight
        return Folded(query, query_bias, value, value_bias)

    def project(self, x: Tensor, refs: Tensor, weight: Tensor) -> Tensor:
        """u @ weight, the reference vector's contribution to the layer that consumes it, for
        weight (U, out) → (B, out)."""
        return project_many(x, refs, [(self, weight)])[0]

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


def mix(
    x: Tensor, refs: Tensor, query: Tensor, query_bias: Tensor, traj_len: int, onednn: bool = False
) -> Tensor:
    """The attention itself, for G heads (of one aggregator or several side by side): per head
    [Σ_j α_j s_j, β] with β the attention mass of each step index, (B, G, obs + D).

    Token j's step index is j mod D (each key's D states in time order). Eagerly its time bias
    q·T_{t(j)} is read through a view with D innermost and β sums that view. Under
    `torch.compile` both go through `step_matrix` (a product with a one-hot (D, k·D) matrix)
    instead: the softmax is then one contiguous row per head, which the compiler vectorises
    (read at j mod D its kernels took ≈ 4 ns an element on a CPU, by inductor's kernel
    profiler). The two are the same function, but the product sums β in another order, so
    eager keeps the view: its floats are those the efficiency grid's frozen code computed
    (`docs/results.md`), and a committed run reruns from `main` cell for cell."""
    b, n, obs = refs.shape
    qk = addmm(query_bias, x, query, onednn).view(b, -1, obs + traj_len)  # (B, G, obs + D)
    g = qk.shape[1]
    scores = torch.bmm(qk[..., :obs], refs.transpose(1, 2))  # (B, G, n)
    if not torch.compiler.is_compiling():
        scores = scores.view(b, g, -1, traj_len) + qk[..., None, obs:]
        alpha = torch.softmax(scores.view(b, g, n), dim=-1)
        mixed = torch.bmm(alpha, refs)  # (B, G, obs)
        return torch.cat([mixed, alpha.view(b, g, -1, traj_len).sum(2)], dim=-1)
    steps = step_matrix(traj_len, n, refs)  # (D, n)
    time_bias = (qk[..., obs:].reshape(b * g, traj_len) @ steps).view(b, g, n)
    alpha = torch.softmax(scores + time_bias, dim=-1)
    mixed = torch.bmm(alpha, refs)  # (B, G, obs)
    beta = (alpha.view(b * g, n) @ steps.T).view(b, g, traj_len)
    return torch.cat([mixed, beta], dim=-1)


def step_matrix(traj_len: int, n: int, like: Tensor) -> Tensor:
    """(D, n) with a one at [t, j] where token j has step index t (j mod D: each key's D states
    in time order), zeros elsewhere: q_time @ it is each token's time bias, α @ its transpose β."""
    return torch.eye(traj_len, dtype=like.dtype, device=like.device).repeat(1, n // traj_len)


def project_many(
    x: Tensor, refs: Tensor, consumers: Sequence[tuple[Aggregator, Tensor]]
) -> list[Tensor]:
    """`agg.project(x, refs, weight)` for each (agg, weight (U, out)), with one attention for
    all the linear aggregators among them (their heads side by side): the actor's and the
    critics' aggregators attend from the same [s, skill] to the same retrieved states. Each
    value side is folded with its weight or goes through u, whichever is cheaper."""
    out: list[Tensor | None] = [None] * len(consumers)
    linear = []
    for i, (agg, weight) in enumerate(consumers):
        if agg.encoder == "linear":
            linear.append(i)
        else:  # token by token
            out[i] = addmm(None, agg(x, refs), weight, agg.onednn)
    if not linear:
        return out  # type: ignore[return-value]
    aggs = [consumers[i][0] for i in linear]
    if len({(agg.obs_dim, agg.traj_len) for agg in aggs}) > 1:
        raise ValueError("aggregators attending to the same states need the same obs_dim and D")
    b = x.shape[0]
    folds: list[Folded | None] = [
        agg.fold(consumers[i][1]) if agg.fold_pays(b, consumers[i][1].shape[-1]) else None
        for i, agg in zip(linear, aggs, strict=True)
    ]
    qf = [
        (f.query, f.query_bias) if f is not None else agg._query_fold()
        for f, agg in zip(folds, aggs, strict=True)
    ]
    query = torch.cat([q for q, _ in qf], dim=1)
    query_bias = torch.cat([c for _, c in qf])
    onednn = aggs[0].onednn
    z = mix(x, refs, query, query_bias, aggs[0].traj_len, onednn)  # (B, Σ heads, obs + D)
    start = 0
    for i, agg, f in zip(linear, aggs, folds, strict=True):
        part = z[:, start : start + agg.heads]
        start += agg.heads
        if f is None:
            out[i] = addmm(None, agg._u(part), consumers[i][1], onednn)
        else:
            out[i] = addmm(f.value_bias, part.flatten(1), f.value, onednn)
    return out  # type: ignore[return-value]
