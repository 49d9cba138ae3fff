"""In-memory ring replay buffer with n-step sampling that never crosses an episode boundary.

Storage is preallocated, one row per time step: row i holds `obs_i` and the transition taken from
it (`action_i`, `reward_i`, `discount_i`) plus per-step extra fields that belong to `obs_i` (the
skill it was acted on, later the Self-Reference key ids retrieved for it). An episode of T steps
takes T + 1 rows: its final observation has a row of its own with no transition. Each row carries
the id of its episode, so a transition starting at row i is valid when row i + 1 belongs to the
same episode, and its n-step horizon is the run of same-episode rows that follow (truncated at the
episode's end, where dm_control's time limit still bootstraps). No files, no loader processes:
sampling is a handful of numpy gathers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from selfref.errors import ConfigError


@dataclass(frozen=True)
class Batch:
    """An n-step minibatch. `reward` is the discounted n-step sum, `discount` the product of
    γ·d over the same steps (0 after a termination), `next_obs` the state n steps later."""

    obs: Tensor
    action: Tensor
    reward: Tensor
    discount: Tensor
    next_obs: Tensor
    extras: dict[str, Tensor] = field(default_factory=dict)
    next_extras: dict[str, Tensor] = field(default_factory=dict)


class ReplayBuffer:
    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        capacity: int = 1_000_000,
        nstep: int = 3,
        discount: float = 0.99,
        extra_specs: dict[str, tuple[tuple[int, ...], Any]] | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
        urlb_sampling: bool = False,
    ) -> None:
        if capacity < nstep + 2:
            raise ValueError(f"replay capacity {capacity} is smaller than nstep + 2 = {nstep + 2}")
        self.capacity, self.nstep, self.gamma = capacity, nstep, discount
        #: URLB's sampling: only finished episodes (its loader reads episodes saved at their
        #: end) and only starts with a whole n-step horizon (it never samples an episode's last
        #: n − 1 transitions). Off: every transition, the current episode's included, with the
        #: horizon truncated at the episode's end.
        self.urlb_sampling = urlb_sampling
        self.device = torch.device(device)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.discount = np.zeros(capacity, np.float32)
        self.episode = np.full(capacity, -1, np.int64)  # -1: never written
        self.extra_specs = dict(extra_specs or {})
        self.extras = {
            k: np.zeros((capacity, *shape), dtype) for k, (shape, dtype) in self.extra_specs.items()
        }
        self.rng = np.random.default_rng(seed)
        self.cursor = 0  # next row to write
        self.size = 0  # rows written, up to capacity
        self.num_episodes = 0  # id of the episode being written
        self.num_transitions = 0  # transitions ever added (for logging)
        self._gammas = discount ** np.arange(nstep, dtype=np.float32)

    def __len__(self) -> int:
        return self.size

    # ------------------------------------------------------------------------------- writing
    def _write(self, obs: np.ndarray, extras: dict[str, Any]) -> int:
        i = self.cursor
        self.obs[i] = obs
        self.episode[i] = self.num_episodes
        for k, arr in self.extras.items():
            arr[i] = extras.get(k, 0)
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return i

    def add(
        self, obs: np.ndarray, action: np.ndarray, reward: float, discount: float, **extras: Any
    ) -> int:
        """Record the transition taken from `obs`; returns its row."""
        i = self._write(obs, extras)
        self.action[i] = action
        self.reward[i] = reward
        self.discount[i] = discount
        self.num_transitions += 1
        return i

    def end_episode(self, final_obs: np.ndarray, **extras: Any) -> int:
        """Store the episode's final observation (it has no transition) and close the episode."""
        i = self._write(final_obs, extras)
        self.action[i] = 0.0
        self.reward[i] = 0.0
        self.discount[i] = 0.0
        self.num_episodes += 1
        return i

    # ------------------------------------------------------------------- the recent rows
    def newest_row(self) -> int:
        """The row of the newest transition (or final observation) written."""
        return (self.cursor - 1) % self.capacity

    def complete_since(self, row: int) -> np.ndarray:
        """Rows from `row` to the newest, in the order written, that start a complete
        transition (their next observation is stored): what a method fits on the transitions
        since a moment it marked with `newest_row` (APS's task regression)."""
        count = (self.cursor - row) % self.capacity
        rows = (row + np.arange(count)) % self.capacity
        return rows[self.episode[rows] == self.episode[(rows + 1) % self.capacity]]

    def one_step(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(next observations, rewards) of the one-step transitions starting at `rows`."""
        return self.obs[(rows + 1) % self.capacity], self.reward[rows]

    # ------------------------------------------------------------------------------ sampling
    def num_valid(self) -> int:
        rows = np.arange(self.size)
        return int((self.episode[rows] == self.episode[(rows + 1) % self.capacity]).sum())

    def sample_indices(self, batch_size: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """Uniform over valid transition starts, by rejection: a start is invalid only on an
        episode's last row or the newest row, a small fraction of the buffer. `rng` (default:
        the buffer's own stream) lets a probe sample without moving the training stream."""
        rng = self.rng if rng is None else rng
        if self.size < 2:
            raise RuntimeError("cannot sample: the replay buffer holds no transition yet")
        out = np.empty(batch_size, np.int64)
        filled = 0
        for _ in range(1000):
            idx = rng.integers(0, self.size, size=batch_size - filled)
            if self.urlb_sampling:
                ahead = self.episode[(idx + self.nstep) % self.capacity]
                ok = (self.episode[idx] == ahead) & (self.episode[idx] < self.num_episodes)
            else:
                ok = self.episode[idx] == self.episode[(idx + 1) % self.capacity]
            good = idx[ok]
            out[filled : filled + len(good)] = good
            filled += len(good)
            if filled == batch_size:
                return out
        raise RuntimeError("cannot sample: no valid transition in the replay buffer")

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """n-step quantities for transitions starting at rows `idx`, as numpy arrays."""
        n = self.nstep
        rows = (idx[:, None] + np.arange(n + 1)) % self.capacity  # (B, n+1)
        same = np.cumprod(self.episode[rows] == self.episode[idx][:, None], axis=1, dtype=bool)
        steps = same[:, 1:]  # step k (0-based) is inside the horizon iff row i+k+1 is same-episode
        horizon = steps.sum(axis=1)  # m ∈ [1, n]
        r = self.reward[rows[:, :n]] * steps
        d = np.where(steps, self.discount[rows[:, :n]] * self.gamma, 1.0).astype(np.float32)
        # Discount applied to step k's reward: Π_{j<k} γ d_j (exclusive cumulative product).
        cum = np.cumprod(d, axis=1)
        before = np.concatenate([np.ones((len(idx), 1), np.float32), cum[:, :-1]], axis=1)
        next_rows = rows[np.arange(len(idx)), horizon]
        out = {
            "obs": self.obs[idx],
            "action": self.action[idx],
            "reward": (r * before).sum(axis=1, keepdims=True, dtype=np.float32),
            "discount": cum[:, -1:].copy(),
            "next_obs": self.obs[next_rows],
            "next_rows": next_rows,
        }
        return out

    def sample(self, batch_size: int, rng: np.random.Generator | None = None) -> Batch:
        idx = self.sample_indices(batch_size, rng)
        data = self.gather(idx)
        next_rows = data["next_rows"]

        def t(x: np.ndarray) -> Tensor:
            return torch.from_numpy(x).to(self.device, non_blocking=True)

        return Batch(
            obs=t(data["obs"]),
            action=t(data["action"]),
            reward=t(data["reward"]),
            discount=t(data["discount"]),
            next_obs=t(data["next_obs"]),
            extras={k: t(v[idx]) for k, v in self.extras.items()},
            next_extras={k: t(v[next_rows]) for k, v in self.extras.items()},
        )

    # ---------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Only the written rows are saved, as tensors (loadable with `weights_only=True`)."""
        n = self.size
        arrays: dict[str, np.ndarray] = {
            "obs": self.obs,
            "action": self.action,
            "reward": self.reward,
            "discount": self.discount,
            "episode": self.episode,
            **{f"extra/{k}": v for k, v in self.extras.items()},
        }
        return {
            "arrays": {k: torch.from_numpy(v[:n].copy()) for k, v in arrays.items()},
            "cursor": self.cursor,
            "size": self.size,
            "num_episodes": self.num_episodes,
            "num_transitions": self.num_transitions,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        n = state["size"]
        if n > self.capacity:
            raise ValueError(f"checkpointed replay holds {n} rows > capacity {self.capacity}")
        saved = {k.removeprefix("extra/") for k in state["arrays"] if k.startswith("extra/")}
        missing = sorted(set(self.extras) - saved)
        if missing:
            raise ConfigError(
                f"the checkpointed replay has no {', '.join(missing)} per row (written by an older "
                "version or another configuration); start the run afresh in a new directory"
            )
        for k, v in state["arrays"].items():
            target = self.extras[k.split("/", 1)[1]] if k.startswith("extra/") else getattr(self, k)
            target[:n] = v.numpy()
        self.cursor, self.size = state["cursor"], n
        self.num_episodes, self.num_transitions = state["num_episodes"], state["num_transitions"]
        self.rng.bit_generator.state = state["rng"]
