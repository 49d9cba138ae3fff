"""Self-Reference glue: what happens at act time, at episode ends, and inside a DDPG update.

At act time `retrieve` forms a query (learned, the state itself, or none), searches the reference
memory and returns k key ids; the training loop stores them with the transition. Inside an update
`references` turns stored ids into the (B, k·D, obs_dim) states the aggregators attend to (or,
in the `noise` ablation, draws the N(0, 1) reference vector itself). `SelfReference` is the
backbone's `selfref.agents.extra.ExtraInput`: it gives each of the actor and the critic an
aggregator of its own, so they are saved, copied to the target critic and optimised with them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from selfref.agents.extra import ExtraModule
from selfref.replay import Batch
from selfref.schema import SR_MODES, SRConfig
from selfref.sr.aggregate import Aggregator, project_many
from selfref.sr.memory import ReferenceMemory
from selfref.sr.query import QueryModule

MODES = SR_MODES


class SelfReference:
    """Self-Reference for one agent: its memory, its query module, and the extra input of the
    agent's networks (`selfref.agents.extra.ExtraInput`)."""

    state_key: ClassVar[str] = "sr"
    display_name: ClassVar[str] = "Self-Reference"

    def __init__(
        self,
        cfg: SRConfig,
        obs_dim: int,
        skill_dim: int,
        device: torch.device,
        archive: int,
        seed: int = 0,
    ) -> None:
        self.cfg, self.obs_dim, self.skill_dim, self.device = cfg, obs_dim, skill_dim, device
        self.k, self.D = cfg.k, cfg.D
        self.memory = ReferenceMemory(obs_dim, cfg.window, archive, cfg.D, cfg.backend, device)
        self.query: QueryModule | None = None
        if cfg.mode == "query":
            self.query = QueryModule(obs_dim + skill_dim, obs_dim, device, cfg.ppo)
        self.rng = np.random.default_rng(seed + 77_777)
        # Evaluation draws (random keys, noise vectors) from generators of their own, so that
        # how often a run evaluates does not change its training.
        self.eval_rng = np.random.default_rng(seed + 88_888)
        self.eval_gen = torch.Generator().manual_seed(seed + 99_999)
        self.finetuning = False
        self.query_episode = False  # whether the current episode queries with the module
        self.episodes = 0
        self.query_episodes = 0
        self._episode_states: list[np.ndarray] = []
        self._last_scores: np.ndarray | None = None

    @property
    def uses_ids(self) -> bool:
        """Whether transitions carry key ids (all modes but `noise`)."""
        return self.cfg.mode != "noise"

    def extra_specs(self) -> dict[str, tuple[tuple[int, ...], Any]]:
        """What each replay row stores for SR (`transition_extras`): the key ids, and with
        `sr.requery` what re-running the act-time search needs: where the row's episode begins
        in the memory (so that it stays unretrievable to its own rows) and whether the episode
        queried with the module (the half-episode rule)."""
        if not self.uses_ids:
            return {}
        specs: dict[str, tuple[tuple[int, ...], Any]] = {"sr_keys": ((self.k,), np.int32)}
        if self.cfg.requery:
            specs["sr_episode_first"] = ((1,), np.int32)  # an id, < 2^31 like the keys
            specs["sr_learned"] = ((1,), np.uint8)
        return specs

    def transition_extras(self, ids: np.ndarray | None) -> dict[str, np.ndarray]:
        """`extra_specs`' values for the current step, given its retrieved key ids."""
        if ids is None:
            return {}
        extras = {"sr_keys": ids}
        if self.cfg.requery:
            # Episodes are appended when they end, so the current one's states will get the
            # ids from the memory's present total onwards.
            extras["sr_episode_first"] = np.array([self.memory.total], np.int32)
            extras["sr_learned"] = np.array([self.query_episode], np.uint8)
        return extras

    def set_reward_fn(self, fn: Callable[[Batch], Tensor] | None) -> None:
        if self.query is not None:
            self.query.reward_fn = fn

    def start_finetune(self, num_iterations: int) -> None:
        """Finetuning: the module queries (and is trained) every episode; its learning rate
        anneals over `num_iterations` (the module was built fresh, so was its optimiser)."""
        self.finetuning = True
        if self.query is not None:
            self.query.num_iterations = num_iterations

    # --------------------------------------------------------------------------------- acting
    def begin_episode(self) -> None:
        """Pretraining queries with the module on every other episode (the first included) and
        with the state itself on the others; finetuning always uses the module."""
        self.query_episode = self.query is not None and (self.finetuning or self.episodes % 2 == 0)
        self._episode_states = []

    def retrieve(
        self,
        obs: np.ndarray,
        skill: np.ndarray | None,
        explore: bool = True,
        store: bool = True,
        record: bool = True,
    ) -> tuple[np.ndarray | None, dict[str, float]]:
        """Key ids (k,) for `obs` and act-time metrics. `store` keeps obs for the memory (off for
        evaluation episodes); `record` keeps the query step for PPO (off for final states)."""
        if store:
            self._episode_states.append(np.asarray(obs, np.float32).copy())
        if not self.uses_ids:
            return None, {}
        metrics: dict[str, float] = {}
        learned = self.query is not None and (self.query_episode or not store)
        record = record and store and learned
        x = obs if skill is None else np.concatenate([obs, skill]).astype(np.float32)
        if record:
            metrics.update(self.query.update_if_full(x))  # type: ignore[union-attr]
        t0 = time.perf_counter()
        if self.cfg.mode == "random":
            ids = self.memory.random_ids(1, self.k, self.rng if store else self.eval_rng)[0]
        else:
            query = obs
            if learned:
                query = self.query.act(x, explore, record)  # type: ignore[union-attr]
            ids_2d, scores = self.memory.search(query[None], self.k)
            ids = ids_2d[0]
            found = scores[0][ids >= 0]
            if len(found):
                metrics["sr/key_cosine"] = float(found.mean())
        metrics["sr/retrieval_ms"] = (time.perf_counter() - t0) * 1e3
        return ids, metrics

    def record(
        self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, reward: float, end: bool
    ) -> dict[str, float]:
        """After the env step of a query-module step: PPO bookkeeping (may run an update)."""
        if self.query is None or not self.query_episode:
            return {}
        return self.query.record(obs, action, next_obs, reward, end)

    def end_episode(self) -> dict[str, float]:
        """Append the finished episode to the memory: from now on it is retrievable."""
        self.memory.add_episode(np.stack(self._episode_states))
        self._episode_states = []
        self.episodes += 1
        self.query_episodes += int(self.query_episode)
        return {
            "sr/query_episode_frac": self.query_episodes / self.episodes,
            "sr/memory_size": float(len(self.memory)),
        }

    # ------------------------------------------------- the backbone's extra input (ExtraInput)
    @property
    def dim(self) -> int:
        return self.cfg.ref_dim

    @property
    def reuse_critic_term(self) -> bool:
        return self.cfg.reuse_critic_reference

    @property
    def freeze_pretrained_critic(self) -> bool:
        return self.cfg.freeze_critic_aggregator

    def module(self, in_dim: int) -> Aggregator | None:
        """A network's aggregator, attending from its [obs, skill]; the `noise` ablation needs
        none (u ~ N(0, 1) is the input itself)."""
        if not self.uses_ids:
            return None
        c = self.cfg
        return Aggregator(in_dim, self.obs_dim, c.D, c.ref_dim, c.heads, c.encoder, c.out_proj)

    def act_inputs(self, keys: np.ndarray | None, evaluating: bool) -> Tensor:
        ids = None if keys is None else torch.as_tensor(keys)[None]
        return self.references(ids, 1, evaluating=evaluating)

    def batch_inputs(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """The retrieved states for `obs` and for the n-step next state: gathered from the key
        ids stored at act time, or searched again (`sr.requery`)."""
        b = batch.obs.shape[0]
        keys: Tensor | None
        next_keys: Tensor | None
        if self.cfg.requery and self.uses_ids:
            keys = self.requery(batch.obs, batch.extras.get("skill"), batch.extras)
            next_keys = self.requery(
                batch.next_obs, batch.next_extras.get("skill"), batch.next_extras
            )
        else:
            keys, next_keys = batch.extras.get("sr_keys"), batch.next_extras.get("sr_keys")
        if keys is not None and next_keys is not None:  # one gather for both
            both = self.references(torch.cat([keys, next_keys]), 2 * b)
            return both[:b], both[b:]
        return self.references(keys, b), self.references(next_keys, b)

    def project_many(
        self, x: Tensor, inputs: Tensor, consumers: Sequence[tuple[ExtraModule, Tensor]]
    ) -> list[Tensor]:
        aggregators = []
        for agg, weight in consumers:
            assert isinstance(agg, Aggregator)
            aggregators.append((agg, weight))
        return project_many(x, inputs, aggregators)

    # ------------------------------------------------------------------------------- updates
    def references(self, ids: Tensor | None, batch_size: int, evaluating: bool = False) -> Tensor:
        """What the aggregators attend to for stored ids: the k·D retrieved states, (B, k·D,
        obs_dim) (`ReferenceMemory.trajectories_t`); in the `noise` ablation the reference
        vector itself, N(0, 1) of shape (B, U)."""
        if not self.uses_ids:
            gen = self.eval_gen if evaluating else None
            noise = torch.randn(batch_size, self.cfg.ref_dim, generator=gen)
            return noise.to(self.device)
        assert ids is not None
        return self.memory.trajectories_t(ids)

    def requery(self, obs: Tensor, skill: Tensor | None, extras: Mapping[str, Tensor]) -> Tensor:
        """`sr.requery`: the act-time search run again for minibatch states, against today's
        memory and with today's query module. As at act time, a row's own episode is not
        retrievable (by now it may have been appended: its states, the row's own included,
        would otherwise be the best matches, and their trajectories the row's future), and rows
        of episodes that queried with the state itself (pretraining's other half) do so again.
        `extras`: the rows' stored `extra_specs` (key ids, episode start, learned flag)."""
        n = obs.shape[0]
        first = extras["sr_episode_first"].reshape(-1).cpu().numpy().astype(np.int64)
        exclude = self.memory.episode_range(first)
        if self.cfg.mode == "random":
            ids = self.memory.random_ids(n, self.k, self.rng, exclude)
        else:
            query = obs
            if self.query is not None:
                x = obs if skill is None else torch.cat([obs, skill], dim=-1)
                with torch.no_grad():
                    sampled = self.query.policy.dist(x).sample()
                learned = extras["sr_learned"].reshape(-1, 1).to(obs.device).bool()
                query = torch.where(learned, sampled, obs)
            ids, _ = self.memory.search(query.cpu().numpy(), self.k, exclude)
        return torch.as_tensor(ids, device=self.device)

    # ----------------------------------------------------------------------------- snapshots
    def snapshot_state_dict(self) -> dict[str, Any]:
        """What finetuning starts from: the query policy and the retrievable window."""
        return {
            "config": self.cfg.to_dict(),
            "query": self.query.policy.state_dict() if self.query is not None else None,
            # The window, plus the D − 1 states before it that its oldest keys' trajectories
            # may start at (episode-end rule).
            "memory": self.memory.state_dict(last=self.cfg.window + self.cfg.D - 1),
        }

    def load_snapshot(self, state: dict[str, Any]) -> None:
        if self.query is not None and state.get("query") is not None:
            self.query.policy.load_state_dict(state["query"])
        self.memory.load_state_dict(state["memory"])

    def eval_rng_states(self) -> dict[str, Any]:
        """The generators evaluation draws from (an interrupted evaluation is rolled back)."""
        return {
            "eval_rng": self.eval_rng.bit_generator.state,
            "eval_gen": self.eval_gen.get_state(),
        }

    def set_eval_rng_states(self, state: dict[str, Any]) -> None:
        self.eval_rng.bit_generator.state = state["eval_rng"]
        self.eval_gen.set_state(state["eval_gen"])

    def state_dict(self) -> dict[str, Any]:
        return {
            "query": self.query.state_dict() if self.query is not None else None,
            "memory": self.memory.state_dict(),
            "rng": self.rng.bit_generator.state,
            "eval_rng": self.eval_rng.bit_generator.state,
            "eval_gen": self.eval_gen.get_state(),
            "episodes": self.episodes,
            "query_episodes": self.query_episodes,
            # The episode in progress (a stop signal checkpoints mid-episode).
            "query_episode": self.query_episode,
            "episode_states": list(self._episode_states),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.query is not None:
            self.query.load_state_dict(state["query"])
        self.memory.load_state_dict(state["memory"])
        self.rng.bit_generator.state = state["rng"]
        self.eval_rng.bit_generator.state = state["eval_rng"]
        self.eval_gen.set_state(state["eval_gen"])
        self.episodes, self.query_episodes = state["episodes"], state["query_episodes"]
        self.query_episode = bool(state.get("query_episode", False))
        self._episode_states = list(state.get("episode_states", []))


def ppo_iterations(query_steps: int, num_steps: int) -> int:
    """PPO iterations a run plans for (CleanRL anneals the learning rate over them)."""
    return max(1, math.ceil(query_steps / num_steps))
