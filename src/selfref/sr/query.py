"""The query module: a PPO agent whose action is a query in state space.

It follows CleanRL's `ppo_continuous_action.py` defaults (the paper uses CleanRL's code and
hyperparameters): 64-64 tanh actor and critic with orthogonal init, a state-independent
log-std, 2048-step rollouts, GAE(0.99, 0.95), 10 epochs of 32 minibatches, clipped surrogate and
value losses, advantage normalisation, Adam 3e-4 (eps 1e-5) annealed linearly, gradient norm 0.5,
and CleanRL's reward normalisation wrapper (rewards divided by the running std of the discounted
return, clipped to ±10). The observation-normalisation wrapper is not used: the query lives in
raw state space, where the identity loss ‖E[q] − s‖₂ (coefficient λ) compares it to the state.

The rollout holds only steps that were acted with the module; its reward for a step is the main
agent's reward for that step, supplied by `reward_fn` when the rollout is full (the intrinsic
reward is a function of a batch, so it is computed for the whole rollout in one call).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from selfref.replay import Batch
from selfref.schema import PPOConfig

LOG_2PI = math.log(2 * math.pi)


def _layer(in_dim: int, out_dim: int, std: float = math.sqrt(2)) -> nn.Linear:
    layer = nn.Linear(in_dim, out_dim)
    nn.init.orthogonal_(layer.weight, std)
    nn.init.zeros_(layer.bias)
    return layer


class QueryPolicy(nn.Module):
    """Gaussian policy over queries q ∈ R^obs_dim given x = [state, skill], and a value head."""

    def __init__(self, in_dim: int, obs_dim: int, hidden_dim: int = 64) -> None:
        super().__init__()
        self.mean = nn.Sequential(
            _layer(in_dim, hidden_dim),
            nn.Tanh(),
            _layer(hidden_dim, hidden_dim),
            nn.Tanh(),
            _layer(hidden_dim, obs_dim, std=0.01),
        )
        self.log_std = nn.Parameter(torch.zeros(obs_dim))
        self.value = nn.Sequential(
            _layer(in_dim, hidden_dim),
            nn.Tanh(),
            _layer(hidden_dim, hidden_dim),
            nn.Tanh(),
            _layer(hidden_dim, 1, std=1.0),
        )

    def dist(self, x: Tensor) -> torch.distributions.Normal:
        mean = self.mean(x)
        return torch.distributions.Normal(mean, self.log_std.expand_as(mean).exp())


class _RunningVar:
    """Running variance of a scalar stream (CleanRL's NormalizeReward statistics)."""

    def __init__(self) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x: np.ndarray) -> None:
        m, v, n = float(x.mean()), float(x.var()), len(x)
        total = self.count + n
        delta = m - self.mean
        self.mean += delta * n / total
        self.var = (self.var * self.count + v * n + delta**2 * self.count * n / total) / total
        self.count = total


class QueryModule:
    """Acting, rollout storage and PPO updates of the query policy."""

    def __init__(
        self,
        in_dim: int,
        obs_dim: int,
        device: torch.device,
        cfg: PPOConfig | None = None,
        num_iterations: int = 0,
    ) -> None:
        self.cfg = cfg or PPOConfig()
        self.in_dim, self.obs_dim, self.device = in_dim, obs_dim, device
        self.policy = QueryPolicy(in_dim, obs_dim, self.cfg.hidden_dim).to(device)
        self.opt = torch.optim.Adam(self.policy.parameters(), lr=self.cfg.lr, eps=1e-5)
        #: Planned PPO iterations, for the linear learning-rate anneal (0: no anneal).
        self.num_iterations = num_iterations
        self.iteration = 0
        self.reward_fn: Callable[[Batch], Tensor] | None = None
        n = self.cfg.num_steps
        self.buf: dict[str, np.ndarray] = {
            "x": np.zeros((n, in_dim), np.float32),
            "query": np.zeros((n, obs_dim), np.float32),
            "logp": np.zeros(n, np.float32),
            "value": np.zeros(n, np.float32),
            "end": np.zeros(n, np.float32),  # the episode ended after this step
            "obs": np.zeros((n, obs_dim), np.float32),
            "next_obs": np.zeros((n, obs_dim), np.float32),
            "reward": np.zeros(n, np.float32),  # the task reward (finetuning's PPO reward)
            "action": np.zeros((n, 0), np.float32),
            "skill": np.zeros((n, max(in_dim - obs_dim, 0)), np.float32),
        }
        self.filled = 0
        self._pending: dict[str, Any] | None = None
        self._return = 0.0  # running discounted return, for reward normalisation
        self._reward_var = _RunningVar()

    # ------------------------------------------------------------------------------- acting
    def update_if_full(self, x: np.ndarray) -> dict[str, float]:
        """Before recording the query for x: a rollout that filled mid-episode is learnt from
        now, with x's value as its bootstrap."""
        if self.filled < self.cfg.num_steps:
            return {}
        return self.update(bootstrap_x=x)

    def act(self, x: np.ndarray, explore: bool, record: bool) -> np.ndarray:
        """A query for input x: sampled when exploring (and kept for the rollout if `record`,
        after `update_if_full`), else the mean."""
        # The Gaussian by hand: torch.distributions' bookkeeping costs more than the MLP at
        # one row, and this runs at every env step. `QueryPolicy.dist` is the same density.
        with torch.no_grad():
            xt = torch.as_tensor(x, device=self.device).unsqueeze(0)
            mean = self.policy.mean(xt)
            q = mean
            if explore:
                q = mean + self.policy.log_std.exp() * torch.randn_like(mean)
            if record:
                log_std = self.policy.log_std
                z2 = float(((q - mean) / log_std.exp()).square().sum())
                logp = -0.5 * z2 - float(log_std.sum()) - 0.5 * len(log_std) * LOG_2PI
                self._pending = {
                    "x": x,
                    "query": q[0].cpu().numpy(),
                    "logp": logp,
                    "value": float(self.policy.value(xt)),
                }
        return q[0].cpu().numpy()

    def record(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        next_obs: np.ndarray,
        reward: float,
        end: bool,
    ) -> dict[str, float]:
        """Complete the step acted last with `record=True`; updates when the rollout is full
        at an episode end. Returns the update's metrics (empty if none)."""
        if self._pending is None:
            return {}
        i, p = self.filled, self._pending
        self._pending = None
        buf = self.buf
        if buf["action"].shape[1] != len(action):
            buf["action"] = np.zeros((self.cfg.num_steps, len(action)), np.float32)
        buf["x"][i], buf["query"][i] = p["x"], p["query"]
        buf["logp"][i], buf["value"][i] = p["logp"], p["value"]
        buf["obs"][i], buf["next_obs"][i], buf["action"][i] = obs, next_obs, action
        buf["reward"][i], buf["end"][i] = reward, float(end)
        if buf["skill"].shape[1]:
            buf["skill"][i] = p["x"][self.obs_dim :]
        self.filled += 1
        if self.filled == self.cfg.num_steps and end:
            return self.update(bootstrap_x=None)
        return {}

    # ------------------------------------------------------------------------------- learning
    def _rewards(self, n: int) -> np.ndarray:
        """The rollout's first n (the filled) steps' rewards: stored, or the method's."""
        b = {key: value[:n] for key, value in self.buf.items()}
        if self.reward_fn is None:
            return b["reward"].copy()

        def t(x: np.ndarray) -> Tensor:
            return torch.as_tensor(x, device=self.device)

        extras = {"skill": t(b["skill"])} if b["skill"].shape[1] else {}
        batch = Batch(
            obs=t(b["obs"]),
            action=t(b["action"]),
            reward=t(b["reward"][:, None]),
            discount=torch.ones(len(b["obs"]), 1, device=self.device),
            next_obs=t(b["next_obs"]),
            extras=extras,
            next_extras=extras,
        )
        with torch.no_grad():
            return self.reward_fn(batch).reshape(-1).float().cpu().numpy()

    def _normalise(self, rewards: np.ndarray) -> np.ndarray:
        """CleanRL's NormalizeReward (per-step running return statistics) + clip to ±10."""
        out = np.empty_like(rewards)
        returns = np.empty_like(rewards)
        for i, r in enumerate(rewards):
            self._return = self._return * self.cfg.gamma + float(r)
            returns[i] = self._return
            if self.buf["end"][i]:
                self._return = 0.0
        # The statistics are updated one step at a time in CleanRL; a rollout-at-once update of
        # the same stream differs only in the first steps' scaling.
        self._reward_var.update(returns)
        out[:] = rewards / math.sqrt(self._reward_var.var + 1e-8)
        return np.clip(out, -10.0, 10.0)

    def update(self, bootstrap_x: np.ndarray | None) -> dict[str, float]:
        cfg, b = self.cfg, self.buf
        n = self.filled
        raw = self._rewards(n)
        rewards = self._normalise(raw) if cfg.norm_reward else raw
        if cfg.anneal_lr and self.num_iterations > 0:
            frac = max(1.0 - self.iteration / self.num_iterations, 1.0 / self.num_iterations)
            for group in self.opt.param_groups:
                group["lr"] = frac * cfg.lr
        with torch.no_grad():
            last_value = (
                float(self.policy.value(torch.as_tensor(bootstrap_x, device=self.device)[None]))
                if bootstrap_x is not None
                else 0.0
            )
        # GAE over the rollout (CleanRL's loop, with "episode ended after step t" flags).
        adv = np.zeros(n, np.float32)
        last = 0.0
        for t in reversed(range(n)):
            nonterminal = 1.0 - b["end"][t]
            next_value = last_value if t == n - 1 else b["value"][t + 1]
            delta = rewards[t] + cfg.gamma * next_value * nonterminal - b["value"][t]
            last = delta + cfg.gamma * cfg.gae_lambda * nonterminal * last
            adv[t] = last
        returns = adv + b["value"][:n]

        def t_(x: np.ndarray) -> Tensor:
            return torch.as_tensor(x[:n], device=self.device)

        x, query, old_logp, old_value = t_(b["x"]), t_(b["query"]), t_(b["logp"]), t_(b["value"])
        state = t_(b["obs"])
        adv_t, ret_t = torch.as_tensor(adv, device=self.device), t_(returns)
        mb_size = max(n // cfg.num_minibatches, 1)
        stats: dict[str, list[float]] = {
            k: [] for k in ("pg_loss", "v_loss", "entropy", "identity", "approx_kl", "clipfrac")
        }
        for _ in range(cfg.update_epochs):
            perm = torch.randperm(n, device=self.device)
            for start in range(0, n, mb_size):
                mb = perm[start : start + mb_size]
                dist = self.policy.dist(x[mb])
                logp = dist.log_prob(query[mb]).sum(-1)
                entropy = dist.entropy().sum(-1).mean()
                value = self.policy.value(x[mb]).squeeze(-1)
                log_ratio = logp - old_logp[mb]
                ratio = log_ratio.exp()
                a = adv_t[mb]
                if cfg.norm_adv and len(mb) > 1:
                    a = (a - a.mean()) / (a.std() + 1e-8)
                pg_loss = torch.max(
                    -a * ratio, -a * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)
                ).mean()
                v_err = (value - ret_t[mb]).square()
                if cfg.clip_vloss:
                    clipped = old_value[mb] + (value - old_value[mb]).clamp(
                        -cfg.clip_coef, cfg.clip_coef
                    )
                    v_err = torch.max(v_err, (clipped - ret_t[mb]).square())
                v_loss = 0.5 * v_err.mean()
                identity = (dist.mean - state[mb]).norm(dim=-1).mean()
                loss = (
                    pg_loss
                    - cfg.ent_coef * entropy
                    + cfg.vf_coef * v_loss
                    + cfg.identity_coef * identity
                )
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
                self.opt.step()
                with torch.no_grad():
                    stats["approx_kl"].append(float(((ratio - 1) - log_ratio).mean()))
                    stats["clipfrac"].append(
                        float(((ratio - 1).abs() > cfg.clip_coef).float().mean())
                    )
                for k, v in (
                    ("pg_loss", pg_loss),
                    ("v_loss", v_loss),
                    ("entropy", entropy),
                    ("identity", identity),
                ):
                    stats[k].append(v.item())
        self.iteration += 1
        self.filled = 0
        metrics = {f"sr/ppo_{k}": float(np.mean(v)) for k, v in stats.items() if k != "identity"}
        metrics["sr/query_identity_loss"] = float(np.mean(stats["identity"]))
        metrics["sr/query_reward"] = float(raw[:n].mean())
        metrics["sr/ppo_lr"] = float(self.opt.param_groups[0]["lr"])
        return metrics

    # ---------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.state_dict(),
            "opt": self.opt.state_dict(),
            "iteration": self.iteration,
            "filled": self.filled,
            "buf": {k: torch.from_numpy(v.copy()) for k, v in self.buf.items()},
            "return": self._return,
            "reward_var": vars(self._reward_var).copy(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.opt.load_state_dict(state["opt"])
        self.iteration, self.filled = state["iteration"], state["filled"]
        self.buf = {k: v.numpy().copy() for k, v in state["buf"].items()}
        self._return = state["return"]
        vars(self._reward_var).update(state["reward_var"])
