"""Self-Reference unit tests: the reference memory and its kNN backends, the trajectory rule, the
act-time/update-time id round trip through the replay, the half-episode rule, the query module's
identity loss, the aggregator against textbook attention, DDPG with SR (freezing, snapshots,
every method), and config validation.

Truths are independent of the code under test: brute-force cosine kNN in numpy, hand-written
trajectory tables, a hand-written attention, and states that encode their own global id.
"""

from __future__ import annotations

import copy
import io
import math
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from selfref.agents import METHODS
from selfref.agents.ddpg import noisy_action
from selfref.errors import ConfigError
from selfref.replay import ReplayBuffer
from selfref.sr import (
    Aggregator,
    PPOConfig,
    QueryModule,
    ReferenceMemory,
    SelfReference,
    SRConfig,
    make_agent,
)
from selfref.sr.aggregate import mix, project_many
from selfref.sr.memory import archive_size, top_k

CPU = torch.device("cpu")
OBS, ACT = 6, 2
DDPG_CFG = dict(
    hidden_dim=32, lr=1e-3, critic_target_tau=0.01, stddev_schedule=0.2, stddev_clip=0.3
)


# ----------------------------------------------------------------------------- brute force
def brute_knn(keys: np.ndarray, first_id: int, queries: np.ndarray, k: int) -> list[set[int]]:
    """Top-k cosine neighbours by plain numpy (float64), as sets of global ids. Asserts the data
    has no near-tie at the k-th place, so the set is well defined."""
    kn = keys.astype(np.float64)
    kn = kn / np.linalg.norm(kn, axis=1, keepdims=True)
    qn = queries.astype(np.float64)
    qn = qn / np.linalg.norm(qn, axis=1, keepdims=True)
    sims = qn @ kn.T
    out = []
    for row in sims:
        order = np.argsort(-row)
        if len(order) > k:
            assert row[order[k - 1]] - row[order[k]] > 1e-5, "test data has a near-tie"
        out.append({int(i) + first_id for i in order[:k]})
    return out


def rule_trajectory(key: int, first: int, last: int, d: int) -> list[int]:
    """The documented trajectory rule, written independently of the memory."""
    if last - first + 1 < d:
        return list(range(first, last + 1)) + [last] * (d - (last - first + 1))
    if key + d - 1 <= last:
        return list(range(key, key + d))
    return list(range(last - d + 1, last + 1))


def id_state(i: int, dim: int = 2) -> np.ndarray:
    """A state that encodes its global id (id + 1, so that no state is all-zero)."""
    return np.array([(i + 1) * (j + 1) for j in range(dim)], np.float32)


def add_id_episodes(mem: ReferenceMemory, lengths: list[int]) -> list[tuple[int, int]]:
    """Append episodes whose states encode their ids; returns (first, last) per episode."""
    spans = []
    for n in lengths:
        first = mem.total
        mem.add_episode(np.stack([id_state(first + t, mem.obs_dim) for t in range(n)]))
        spans.append((first, first + n - 1))
    return spans


# ----------------------------------------------------------------------------------- 1. kNN
@pytest.mark.parametrize("backend", ["faiss", "torch"])
def test_backends_match_brute_force_cosine_search_incl_eviction(backend):
    rng = np.random.default_rng(0)
    dim, window, k = 6, 40, 5
    mem = ReferenceMemory(dim, window=window, archive=200, traj_len=3, backend=backend)
    all_states = np.zeros((0, dim), np.float32)
    # The first episode holds fewer states than k: missing neighbours are −1.
    lengths = [3, 9, 12, 7, 11, 5, 13, 8, 10, 6, 12]
    for n in lengths:
        ep = rng.standard_normal((n, dim)).astype(np.float32)
        mem.add_episode(ep)
        all_states = np.concatenate([all_states, ep])
        total = len(all_states)
        lo = max(0, total - window)
        assert mem.total == total and len(mem) == total - lo
        queries = rng.standard_normal((8, dim)).astype(np.float32)
        ids, scores = mem.search(queries, k)
        assert ids.shape == (8, k) and ids.dtype == np.int64
        if total < k:
            assert (ids[:, total:] == -1).all()
        want = brute_knn(all_states[lo:], lo, queries, min(k, total - lo))
        for row, expected in zip(ids, want, strict=True):
            assert set(row[row >= 0].tolist()) == expected
        # One query at a time, as at act time (the torch backend's chunked top-k path).
        for query, expected in zip(queries, want, strict=True):
            row = mem.search(query[None], k)[0][0]
            assert set(row[row >= 0].tolist()) == expected
        # The reported scores are the cosines of the returned ids.
        q_n = queries / np.linalg.norm(queries, axis=1, keepdims=True)
        for qi in range(len(queries)):
            valid = ids[qi] >= 0
            s = all_states[ids[qi][valid]]
            s_n = s / np.linalg.norm(s, axis=1, keepdims=True)
            np.testing.assert_allclose(scores[qi][valid], s_n @ q_n[qi], atol=1e-5)
    assert len(all_states) > 2 * window  # eviction happened several times


@pytest.mark.parametrize("backend", ["faiss", "torch"])
def test_one_query_over_a_large_window_matches_brute_force(backend):
    """Act-time searches (one query) over a window large enough for the torch backend's
    chunked top-k, after evictions."""
    rng = np.random.default_rng(9)
    mem = ReferenceMemory(8, window=5000, archive=9000, traj_len=3, backend=backend)
    states = rng.standard_normal((7007, 8)).astype(np.float32)
    for start in range(0, len(states), 1001):
        mem.add_episode(states[start : start + 1001])
    lo = len(states) - 5000
    for query in rng.standard_normal((20, 8)).astype(np.float32):
        ids, _ = mem.search(query[None], 10)
        assert set(ids[0].tolist()) == brute_knn(states[lo:], lo, query[None], 10)[0]


@pytest.mark.parametrize("n", [40, 1001, 1024, 100_003])
def test_top_k_equals_a_full_sort(n):
    """Against sorting the whole row: short rows (plain topk), rows just over the chunked
    path's threshold, with and without a tail chunk, and a window-sized row."""
    scores = torch.randn(1, n, generator=torch.Generator().manual_seed(n))
    got_v, got_i = top_k(scores, 10)
    want = torch.sort(scores[0], descending=True)
    torch.testing.assert_close(got_v[0], want.values[:10])
    assert got_i[0].tolist() == want.indices[:10].tolist()


def test_top_k_when_the_best_share_one_chunk_or_tie():
    """All of the k best inside one chunk (the threshold comes from other chunks' maxima), and
    many scores equal to the k-th best: the values are still exactly the sorted row's."""
    g = torch.Generator().manual_seed(0)
    scores = torch.rand(1, 4096, generator=g)
    scores[0, 100:110] += 5.0  # one chunk of 16 holds the ten best
    _, got_i = top_k(scores, 10, chunks=256)
    assert sorted(got_i[0].tolist()) == list(range(100, 110))
    ties = torch.zeros(1, 4096)
    ties[0, ::7] = 1.0  # 586 tied maxima
    got_v, got_i = top_k(ties, 10, chunks=256)
    assert got_v[0].tolist() == [1.0] * 10 and all(i % 7 == 0 for i in got_i[0].tolist())
    # NaNs (a diverged query) rank first, as in torch.topk, instead of failing the search.
    scores[0, 3000] = float("nan")
    got_v, got_i = top_k(scores, 10, chunks=256)
    assert got_i[0].tolist() == torch.topk(scores, 10).indices[0].tolist()  # NaN, then 9 best
    assert got_i[0, 0] == 3000
    assert torch.isnan(top_k(torch.full((1, 4096), float("nan")), 10)[0]).all()


@pytest.mark.parametrize("backend", ["faiss", "torch"])
def test_an_episode_longer_than_the_window_keeps_only_its_last_states(backend):
    rng = np.random.default_rng(1)
    mem = ReferenceMemory(4, window=10, archive=40, traj_len=2, backend=backend)
    mem.add_episode(rng.standard_normal((6, 4)).astype(np.float32))
    mem.add_episode(rng.standard_normal((25, 4)).astype(np.float32))
    assert mem.total == 31 and len(mem) == 10
    ids, _ = mem.search(rng.standard_normal((5, 4)).astype(np.float32), 10)
    assert (np.sort(ids, axis=1) == np.arange(21, 31)).all()


# ---------------------------------------------------------------------- 2. trajectory rule
def test_trajectory_rule_on_hand_built_episodes():
    d = 3
    mem = ReferenceMemory(2, window=12, archive=12, traj_len=d, backend="torch")
    # Episodes: ids 0-4 (5 states), 5-6 (2 < D), 7 (1 state), 8-11 (4 states).
    add_id_episodes(mem, [5, 2, 1, 4])
    expected = {
        0: [0, 1, 2],
        1: [1, 2, 3],
        2: [2, 3, 4],
        3: [2, 3, 4],  # closer than D to the end: the episode's last D states
        4: [2, 3, 4],
        5: [5, 6, 6],  # episode shorter than D: its last state repeats
        6: [5, 6, 6],
        7: [7, 7, 7],
        8: [8, 9, 10],
        9: [9, 10, 11],
        10: [9, 10, 11],
        11: [9, 10, 11],
        -1: [-1, -1, -1],
    }
    keys = np.array(list(expected))
    # (…, k) → (…, k, D): two rows of k keys.
    grid = np.concatenate([keys, keys[::-1]]).reshape(2, -1)
    traj = mem.trajectory_ids(grid)
    assert traj.shape == (*grid.shape, d)
    for idx in np.ndindex(grid.shape):
        assert traj[idx].tolist() == expected[int(grid[idx])], grid[idx]
    states = mem.trajectories(grid)
    assert states.shape == (2, grid.shape[1] * d, 2)
    for r in range(2):
        for j, key in enumerate(grid[r]):
            for t, tid in enumerate(expected[int(key)]):
                want = np.zeros(2, np.float32) if tid < 0 else id_state(tid)
                np.testing.assert_array_equal(states[r, j * d + t], want)
    # The batched tensor gather used inside updates gives the same states.
    gathered = mem.trajectories_t(torch.as_tensor(grid))
    np.testing.assert_array_equal(gathered.numpy(), states)


def test_trajectory_rule_holds_after_the_archive_wraps():
    """Checked after every episode while the archive ring wraps several times, for single keys
    and batches: `trajectories` and the update-time gather `trajectories_t` (whose trajectories
    may run across the ring's end)."""
    rng = np.random.default_rng(2)
    d, archive = 4, 37
    mem = ReferenceMemory(3, window=20, archive=archive, traj_len=d, backend="torch")
    episode_of: dict[int, tuple[int, int]] = {}
    crossing = 0
    for n in rng.integers(1, 12, size=30):
        (span,) = add_id_episodes(mem, [int(n)])
        episode_of.update({i: span for i in range(span[0], span[1] + 1)})
        keys, expected = [], []
        for key in range(max(0, mem.total - archive), mem.total):
            want = rule_trajectory(key, *episode_of[key], d)
            if min(want) < mem.total - archive:  # part of it is overwritten already
                continue
            assert mem.trajectory_ids(np.array([key])).tolist() == [want]
            states = np.stack([id_state(i, 3) for i in want])
            np.testing.assert_array_equal(mem.trajectories(np.array([[key]]))[0], states)
            np.testing.assert_array_equal(mem.trajectories_t(torch.tensor([[key]]))[0], states)
            keys.append(key)
            expected.append(states)
            crossing += int(want[0] % archive > want[-1] % archive)
        batch = torch.tensor(keys).reshape(-1, 1)
        np.testing.assert_array_equal(mem.trajectories_t(batch).numpy(), np.stack(expected))
        # Without the keys of episodes shorter than D, and with −1 next to each key.
        long = [i for i, key in enumerate(keys) if np.diff(episode_of[key])[0] + 1 >= d]
        pairs = torch.tensor([[keys[i], -1] for i in long])
        zeros = np.zeros((d, 3), np.float32)
        want_pairs = np.stack([np.concatenate([expected[i], zeros]) for i in long])
        np.testing.assert_array_equal(mem.trajectories_t(pairs).numpy(), want_pairs)
    assert mem.total > 3 * archive and crossing > 5


# ----------------------------------------------------------- 3. the current episode is unseen
def sr_module(mode: str = "nn", k: int = 4, d: int = 2, window: int = 1000, **kw: Any):
    ppo = kw.pop("ppo", PPOConfig(num_steps=10_000))
    cfg = SRConfig(enabled=True, mode=mode, k=k, D=d, window=window, backend="torch", ppo=ppo, **kw)
    return SelfReference(cfg, OBS, 0, CPU, archive=window + 500)


@pytest.mark.parametrize("mode", ["nn", "random", "query"])
def test_states_of_the_current_episode_are_never_returned(mode):
    rng = np.random.default_rng(3)
    sr = sr_module(mode)
    finished = np.zeros((0, OBS), np.float32)
    for episode in range(5):
        sr.begin_episode()
        total = sr.memory.total
        states = rng.standard_normal((15, OBS)).astype(np.float32)
        for t, s in enumerate(states):
            ids, _ = sr.retrieve(s, None)
            assert ids.shape == (4,)
            if episode == 0:
                assert (ids == -1).all()
            else:
                assert ((ids >= 0) & (ids < total)).all(), (episode, t, ids)
                if mode == "nn":  # the state itself is the query: exact kNN over the past
                    assert set(ids.tolist()) == brute_knn(finished, 0, s[None], 4)[0]
            sr.record(s, np.zeros(ACT, np.float32), s, 0.0, t == len(states) - 1)
        assert sr.memory.total == total  # nothing of the episode is stored before its end
        sr.end_episode()
        finished = np.concatenate([finished, states])
        assert sr.memory.total == total + len(states)
        # Now the episode is retrievable: each of its states is its own nearest neighbour.
        ids, _ = sr.memory.search(states, 1)
        assert ids[:, 0].tolist() == list(range(total, total + len(states)))


# ------------------------------------------------------------------------ 4. window, archive
def episode_of_last(spans: list[tuple[int, int]], key: int) -> bool:
    return any(last == key for _, last in spans)


def test_window_eviction_readable_and_archive():
    window, archive, d = 20, 50, 2
    mem = ReferenceMemory(2, window=window, archive=archive, traj_len=d, backend="torch")
    spans = add_id_episodes(mem, [7] * 13)  # 91 states
    total = mem.total
    assert total == 91 and len(mem) == window and mem.oldest_searchable == total - window
    rng = np.random.default_rng(4)
    # Asking for the whole window returns exactly the newest `window` ids, never older ones.
    ids, _ = mem.search(rng.standard_normal((6, 2)).astype(np.float32), window)
    for row in ids:
        assert sorted(row.tolist()) == list(range(total - window, total))
    ids, _ = mem.search(rng.standard_normal((6, 2)).astype(np.float32), window + 5)
    assert ((ids == -1).sum(axis=1) == 5).all() and (ids[ids >= 0] >= total - window).all()
    # readable: −1, or a key inside the archive [total − archive, total) with its trajectory.
    assert mem.readable(np.array([-1, -1]))
    assert mem.readable(np.arange(total - archive + d - 1, total))
    oldest = total - archive  # 41: the last state of episode 35-41, its trajectory is 40, 41
    assert episode_of_last(spans, oldest) and not mem.readable(np.array([oldest]))
    assert not mem.readable(np.array([total - archive - 1]))
    assert not mem.readable(np.array([total]))
    assert not mem.readable(np.array([[total - 1, total - archive - 1]]))
    # Evicted from the window but still archived: their states (and trajectories) read back.
    episode_of = {i: (a, b) for a, b in spans for i in range(a, b + 1)}
    for key in range(total - archive + d, total - window):
        want = rule_trajectory(key, *episode_of[key], d)
        got = mem.trajectories(np.array([[key]]))[0]
        np.testing.assert_array_equal(got, np.stack([id_state(i) for i in want]))


# --------------------------------------------------- 5. stored ids → the act-time references
def drive_and_check_gathering(mode: str, archive: int | None = None) -> tuple[int, int, int]:
    """Drive SR + a small replay (capacity 100, wrapping many times) by the training loop's
    protocol with a fake env whose states are unique (state[0] is a counter). The test keeps its
    own id → state table (ids are given in storage order, episode by episode) and computes the
    references each retrieval should give by the trajectory rule. After every step it samples a
    batch and compares the references gathered from the stored ids (obs and n-step next obs)
    with those. Returns (mismatching rows, checked rows, live replay rows with unreadable ids)."""
    window, capacity, k, d = 30, 100, 3, 4
    cfg = SRConfig(enabled=True, mode=mode, k=k, D=d, window=window, backend="torch")
    if archive is None:
        archive = archive_size(window, capacity, d, 24)  # what the workspace allocates
    sr = SelfReference(cfg, OBS, 0, CPU, archive=archive)
    replay = ReplayBuffer(
        OBS, ACT, capacity=capacity, nstep=3, extra_specs={"sr_keys": ((k,), np.int64)}
    )
    rng = np.random.default_rng(5)
    truth: list[np.ndarray] = []  # global id → state
    span: list[tuple[int, int]] = []  # global id → its episode's (first, last)
    expected: dict[float, np.ndarray] = {}  # state counter → the references for its ids
    bad = checked = unreadable = 0

    def new_state() -> np.ndarray:
        counter = len(truth) + len(episode) + 1
        return np.concatenate([[counter], rng.standard_normal(OBS - 1)]).astype(np.float32)

    def references(ids: np.ndarray) -> np.ndarray:
        rows = []
        for key in ids:
            traj = rule_trajectory(int(key), *span[key], d) if key >= 0 else [-1] * d
            rows += [truth[i] if i >= 0 else np.zeros(OBS, np.float32) for i in traj]
        return np.stack(rows)

    def act_time(s: np.ndarray, ids: np.ndarray) -> None:
        assert ((ids >= -1) & (ids < len(truth))).all()
        expected[float(s[0])] = references(ids)
        # At act time the memory reads the same states.
        np.testing.assert_array_equal(sr.memory.trajectories(ids[None])[0], expected[float(s[0])])

    def check() -> None:
        nonlocal bad, checked, unreadable
        if replay.num_valid() == 0:
            return
        batch = replay.sample(64)
        for ids, obs in (
            (batch.extras["sr_keys"], batch.obs),
            (batch.next_extras["sr_keys"], batch.next_obs),
        ):
            refs = sr.references(ids, len(ids)).numpy()
            assert refs.shape == (len(ids), k * d, OBS)
            for row, key in zip(refs, obs[:, 0].tolist(), strict=True):
                checked += 1
                bad += int(not np.array_equal(row, expected[key]))
        # Every row a sampled transition can read (valid starts and their n-step next rows).
        starts = np.flatnonzero(
            replay.episode[: replay.size] == np.roll(replay.episode, -1)[: replay.size]
        )
        if len(starts):
            rows = np.unique(np.concatenate([starts, replay.gather(starts)["next_rows"]]))
            for r in rows:
                unreadable += int(not sr.memory.readable(replay.extras["sr_keys"][r]))

    for _ in range(120):
        sr.begin_episode()
        episode: list[np.ndarray] = []
        s = new_state()
        n = int(rng.integers(5, 25))
        for t in range(n):
            ids, _ = sr.retrieve(s, None)
            act_time(s, ids)
            episode.append(s)
            a = rng.uniform(-1, 1, ACT).astype(np.float32)
            replay.add(s, a, float(rng.random()), 1.0, sr_keys=ids)
            s2 = new_state()
            sr.record(s, a, s2, 0.0, t == n - 1)
            s = s2
            check()
        ids, _ = sr.retrieve(s, None, record=False)
        act_time(s, ids)
        episode.append(s)
        sr.end_episode()
        first = len(truth)
        truth.extend(episode)
        span.extend([(first, len(truth) - 1)] * len(episode))
        replay.end_episode(s, sr_keys=ids)
        check()
    assert sr.memory.total == len(truth)
    assert replay.num_transitions > 10 * capacity  # the replay ring wrapped many times
    assert sr.memory.total > 5 * sr.memory.capacity  # and so did the memory's archive
    assert checked > 100_000
    return bad, checked, unreadable


@pytest.mark.parametrize("mode", ["nn", "random"])
def test_stored_ids_stay_readable_with_the_workspace_archive(mode):
    """The gathering itself (ids → rows → states, obs and next obs, across both rings) with the
    archive `archive_size` gives the workspace (window 30 + replay 100 + D 4 + episode 24 + 1)."""
    bad, checked, unreadable = drive_and_check_gathering(mode)
    assert (bad, unreadable) == (0, 0), f"{bad} of {checked} sampled rows differ"


def test_an_archive_of_only_window_plus_replay_loses_stored_ids_and_says_so():
    """The negative control: without the episode's margin a live row's ids go stale, and the
    gather refuses to read whatever state now sits in their rows."""
    with pytest.raises(RuntimeError, match="the archive no longer holds"):
        drive_and_check_gathering("nn", archive=30 + 100)


# ----------------------------------------------------------------- 6. the half-episode rule
def test_pretraining_queries_on_every_other_episode_finetuning_on_all():
    rng = np.random.default_rng(6)
    sr = sr_module("query", ppo=PPOConfig(num_steps=10_000))  # never full: filled counts steps
    assert sr.query is not None
    steps = 10
    for episode in range(6):
        sr.begin_episode()
        before = sr.query.filled
        for t in range(steps):
            s = rng.standard_normal(OBS).astype(np.float32)
            ids, _ = sr.retrieve(s, None)
            if episode % 2 == 1:  # the state itself is the query
                want, _ = sr.memory.search(s[None], sr.k)
                assert ids.tolist() == want[0].tolist()
            assert sr.record(s, np.zeros(ACT, np.float32), s, 0.0, t == steps - 1) == {}
        sr.retrieve(rng.standard_normal(OBS).astype(np.float32), None, record=False)
        assert sr.query.filled - before == (steps if episode % 2 == 0 else 0), episode
        metrics = sr.end_episode()
        assert metrics["sr/query_episode_frac"] == pytest.approx(
            math.ceil((episode + 1) / 2) / (episode + 1)
        )
        assert metrics["sr/memory_size"] == (episode + 1) * (steps + 1)
    assert metrics["sr/query_episode_frac"] == 0.5
    sr.start_finetune(num_iterations=3)
    assert sr.query.num_iterations == 3
    for _ in range(3):
        sr.begin_episode()
        before = sr.query.filled
        for t in range(steps):
            s = rng.standard_normal(OBS).astype(np.float32)
            sr.retrieve(s, None)
            sr.record(s, np.zeros(ACT, np.float32), s, 0.0, t == steps - 1)
        sr.retrieve(rng.standard_normal(OBS).astype(np.float32), None, record=False)
        assert sr.query.filled - before == steps
        metrics = sr.end_episode()
    assert metrics["sr/query_episode_frac"] == pytest.approx(6 / 9)


def test_evaluation_queries_with_the_module_mean_and_records_and_stores_nothing():
    sr = sr_module("query", ppo=PPOConfig(num_steps=10_000))
    rng = np.random.default_rng(7)
    sr.begin_episode()
    for _ in range(5):
        sr.retrieve(rng.standard_normal(OBS).astype(np.float32), None)
    sr.end_episode()  # episode 1 next: a non-query pretraining episode
    sr.begin_episode()
    calls: list[tuple[bool, bool]] = []
    act = sr.query.act

    def spy(x: np.ndarray, explore: bool, record: bool) -> np.ndarray:
        calls.append((explore, record))
        return act(x, explore, record)

    sr.query.act = spy  # type: ignore[method-assign]
    filled, total = sr.query.filled, sr.memory.total
    for _ in range(4):
        ids, _ = sr.retrieve(rng.standard_normal(OBS).astype(np.float32), None, False, store=False)
        assert ((ids >= 0) & (ids < total)).all()
    assert calls == [(False, False)] * 4  # the module's mean query, not kept for PPO
    assert sr.query.filled == filled and sr.memory.total == total


# --------------------------------------------------------------- 9. identity loss of the query
def _identity_run(identity_coef: float, updates: int = 2) -> tuple[float, float]:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    dim = 4
    mu = np.array([1.5, -1.0, 0.8, 0.3], np.float32)
    qm = QueryModule(dim, dim, CPU, PPOConfig(num_steps=256, identity_coef=identity_coef))
    probe = torch.as_tensor(mu + 0.5 * rng.standard_normal((512, dim)).astype(np.float32))

    def distance() -> float:  # ‖E[q] − s‖ on held-out states
        with torch.no_grad():
            return float((qm.policy.mean(probe) - probe).norm(dim=-1).mean())

    start = distance()
    for _ in range(updates):
        metrics: dict[str, float] = {}
        for t in range(256):
            s = (mu + 0.5 * rng.standard_normal(dim)).astype(np.float32)
            qm.act(s, explore=True, record=True)
            metrics = qm.record(s, np.zeros(ACT, np.float32), s, 0.0, (t + 1) % 32 == 0)
        assert "sr/query_identity_loss" in metrics  # the full rollout triggered an update
        assert all(np.isfinite(v) for v in metrics.values())
        assert qm.filled == 0
    return start, distance()


def test_query_act_samples_and_records_the_policys_gaussian():
    """The act path computes the Gaussian by hand; its recorded log-density must be the one
    PPO's update recomputes with torch.distributions, and exploring must sample it."""
    torch.manual_seed(0)
    module = QueryModule(5, 4, CPU, PPOConfig(num_steps=8))
    with torch.no_grad():
        module.policy.log_std.copy_(torch.tensor([-0.5, 0.0, 0.3, 1.0]))
    x = np.linspace(-1, 1, 5).astype(np.float32)
    queries = []
    for _ in range(2000):
        q = module.act(x, explore=True, record=True)
        with torch.no_grad():
            dist = module.policy.dist(torch.as_tensor(x)[None])
            want = float(dist.log_prob(torch.as_tensor(q)[None]).sum())
        assert module._pending["logp"] == pytest.approx(want, rel=1e-5, abs=1e-5)
        queries.append(q)
    mean, std = dist.mean[0].numpy(), dist.stddev[0].numpy()
    np.testing.assert_allclose(np.mean(queries, 0), mean, atol=4 * std.max() / np.sqrt(2000))
    np.testing.assert_allclose(np.std(queries, 0), std, rtol=0.1)
    np.testing.assert_array_equal(module.act(x, explore=False, record=False), mean)


def _query_rollout(module: QueryModule, steps: int, rng: np.random.Generator):
    """`steps` recorded query steps with random states and env rewards; returns the rewards
    and next states as recorded."""
    rewards, next_states = [], []
    for t in range(steps):
        s = rng.standard_normal(4).astype(np.float32)
        s2 = rng.standard_normal(4).astype(np.float32)
        module.act(s, explore=True, record=True)
        r = float(rng.uniform(-1, 1))
        module.record(s, rng.uniform(-1, 1, 2).astype(np.float32), s2, r, t == steps - 1)
        rewards.append(r)
        next_states.append(s2)
    return np.array(rewards), np.stack(next_states)


def test_the_query_modules_reward_is_the_main_agents():
    """Finetuning (no reward function): PPO's reward is the env reward recorded each step.
    Pretraining: the method's reward over the rollout, here a known function of the next state
    (3·s'[0]); a rollout only partly filled (10 of 16 steps) uses its filled steps only."""
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    module = QueryModule(4, 4, CPU, PPOConfig(num_steps=16, num_minibatches=2, update_epochs=1))
    env_rewards, _ = _query_rollout(module, 16, rng)  # full: it updated at the episode end
    assert module.iteration == 1 and module.filled == 0
    module = QueryModule(4, 4, CPU, PPOConfig(num_steps=16, num_minibatches=2, update_epochs=1))
    module.buf["reward"][:] = 1e6  # stale rows beyond the filled ones must not count
    env_rewards, _ = _query_rollout(module, 10, rng)
    assert module.filled == 10
    assert module.update(None)["sr/query_reward"] == pytest.approx(env_rewards.mean(), abs=1e-6)
    assert module._reward_var.count == pytest.approx(1e-4 + 10)
    # The variance of the filled steps' returns only (the 1e6 rows would blow it up).
    env_returns = _discounted(env_rewards, 0.99)
    assert module._reward_var.var == pytest.approx(_cleanrl_var([env_returns]), rel=1e-5)
    module.reward_fn = lambda batch: 3.0 * batch.next_obs[:, 0]
    _, next_states = _query_rollout(module, 10, rng)
    module.buf["next_obs"][10:] = 1e6
    metrics = module.update(None)
    assert metrics["sr/query_reward"] == pytest.approx(3.0 * next_states[:, 0].mean(), abs=1e-5)
    # CleanRL's reward normalisation saw the filled steps only: 10 per update, each return a
    # discounted running sum of those rewards (an episode ended at each rollout's last step).
    assert module._reward_var.count == pytest.approx(1e-4 + 20)
    returns = _discounted(3.0 * next_states[:, 0], 0.99)
    want = _cleanrl_var([env_returns, returns])
    assert module._reward_var.var == pytest.approx(want, rel=1e-5)


def _discounted(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """Each step's discounted running return within one episode: Σ_{i≤t} γ^(t−i) r_i."""
    t = np.arange(len(rewards))
    weights = np.where(t[None, :] <= t[:, None], gamma ** (t[:, None] - t[None, :]), 0.0)
    return weights @ rewards.astype(np.float64)


def _cleanrl_var(batches: list[np.ndarray]) -> float:
    """CleanRL's RunningMeanStd, written out: mean 0, variance 1 and count 1e-4 to start, then
    per batch (biased variance v, mean m, size n) the parallel update of Chan et al."""
    mean, var, count = 0.0, 1.0, 1e-4
    for x in batches:
        m, v, n = float(np.mean(x)), float(np.var(x)), len(x)
        delta, total = m - mean, count + n
        mean += delta * n / total
        var = (var * count + v * n + delta**2 * count * n / total) / total
        count = total
    return var


def test_the_workspace_gives_pretraining_the_intrinsic_reward_and_finetuning_the_task_reward(
    tmp_path,
):
    from conftest import TINY, TINY_SR, compose_cfg

    from selfref.replay import Batch
    from selfref.train.workspace import Workspace

    common = ["sr=on", f"root_dir={tmp_path}", *TINY, *TINY_SR]
    pre = compose_cfg("pretrain", ["agent=rnd", "domain=point_mass_maze", *common])
    ws = Workspace(pre, pre.run_dir)
    ws._build()
    g = torch.Generator().manual_seed(0)
    batch = Batch(*(torch.randn(64, n, generator=g) for n in (4, 2, 1, 1, 4)))
    method = ws.agent.method
    before = [b.clone() for b in method.buffers()]
    got = ws.sr.query.reward_fn(batch)
    for b, was in zip(method.buffers(), before, strict=True):
        torch.testing.assert_close(b, was)  # it leaves the method's running statistics …
    torch.testing.assert_close(got, method.compute_reward(batch))  # … and is its reward
    fin = compose_cfg("finetune", ["agent=ddpg", "task=point_mass_maze_reach_top_left", *common])
    ws = Workspace(fin, fin.run_dir)
    ws._build()
    assert ws.sr.query.reward_fn is None  # so PPO uses the recorded task rewards (test above)


def test_identity_loss_pulls_the_query_towards_the_state():
    start, end = _identity_run(1.0)
    assert start > 1.5  # the initial mean query is ~0, far from the states
    assert end < 0.5 * start, (start, end)
    # Control: without the identity term (reward 0, so no other pull), it does not approach s.
    start0, end0 = _identity_run(0.0)
    assert start0 == pytest.approx(start)
    assert end0 > 0.8 * start0, (start0, end0)


# ------------------------------------------------------------- 10. aggregator vs attention
def hand_attention(agg: Aggregator, x: torch.Tensor, refs: torch.Tensor) -> torch.Tensor:
    """Textbook multi-head cross-attention, head by head, then the output projection."""
    n = refs.shape[1]
    h, dh, d = agg.heads, agg.head_dim, agg.traj_len
    time = torch.stack([agg.time[j % d] for j in range(n)])  # token j: step j mod D
    q_all = x @ agg.q_enc.weight.T + agg.q_enc.bias
    if agg.encoder == "linear":  # K = E W_kᵀ + T (no bias), V = E W_vᵀ + b_v + T
        k_all = refs @ agg.k_enc.weight.T + time
        v_all = refs @ agg.v_enc.weight.T + agg.v_enc.bias + time
    else:
        k_all = agg.k_enc(refs) + time
        v_all = agg.v_enc(refs) + time
    heads = []
    for i in range(h):
        sl = slice(i * dh, (i + 1) * dh)
        q = q_all[:, None, sl]  # (B, 1, dh)
        scores = q @ k_all[:, :, sl].transpose(1, 2) / math.sqrt(dh)  # (B, 1, N)
        heads.append((torch.softmax(scores, dim=-1) @ v_all[:, :, sl])[:, 0])
    u = torch.cat(heads, dim=-1)
    if isinstance(agg.out, torch.nn.Linear):
        u = u @ agg.out.weight.T + agg.out.bias
    return u


def _aggregator(encoder: str = "linear", out_proj: bool = True, seed: int = 0) -> Aggregator:
    torch.manual_seed(seed)
    agg = Aggregator(7, 5, traj_len=3, ref_dim=12, heads=3, encoder=encoder, out_proj=out_proj)
    with torch.no_grad():  # make the time embedding and biases matter
        agg.time.normal_()
        for mod in agg.modules():
            if isinstance(mod, torch.nn.Linear) and mod.bias is not None:
                mod.bias.normal_()
    return agg.double()


def _refs(b: int = 9, k: int = 4, d: int = 3, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, 7, generator=g, dtype=torch.float64),
        torch.randn(b, k * d, 5, generator=g, dtype=torch.float64) * 2,
    )


@pytest.mark.parametrize("out_proj", [True, False])
def test_linear_fast_path_equals_textbook_attention(out_proj):
    agg = _aggregator(out_proj=out_proj)
    assert agg.k_enc.bias is None  # softmax ignores a K bias
    x, refs = _refs()
    u = agg(x, refs)
    assert u.shape == (9, 12)
    torch.testing.assert_close(u, agg.out(agg.token_attention(x, refs)), atol=1e-10, rtol=0)
    torch.testing.assert_close(u, hand_attention(agg, x, refs), atol=1e-10, rtol=0)
    # Same function in float32, to 1e-5.
    agg32 = agg.float()
    torch.testing.assert_close(agg32(x.float(), refs.float()), u.float(), atol=1e-5, rtol=0)


def test_mlp_encoder_equals_textbook_attention():
    agg = _aggregator(encoder="mlp")
    x, refs = _refs()
    torch.testing.assert_close(agg(x, refs), hand_attention(agg, x, refs), atol=1e-10, rtol=0)


@pytest.mark.parametrize("batch", [9, 100])  # acting-sized and update-sized batches
@pytest.mark.parametrize("encoder", ["linear", "mlp"])
@pytest.mark.parametrize("out_proj", [True, False])
def test_project_equals_u_times_the_consuming_weight(encoder, out_proj, batch):
    """`project(x, refs, W)` (u's contribution to the next layer, without forming u when
    folding pays: at batch 100 here, not at 9)."""
    agg = _aggregator(encoder, out_proj)
    if out_proj:
        assert agg.fold_pays(100, 8) and not agg.fold_pays(9, 8)
    x, refs = _refs(b=batch)
    g = torch.Generator().manual_seed(2)
    w2 = torch.randn(12, 8, generator=g, dtype=torch.float64)
    w3 = torch.randn(12, 16, generator=g, dtype=torch.float64)
    u = hand_attention(agg, x, refs)
    torch.testing.assert_close(agg.project(x, refs, w2), u @ w2, atol=1e-10, rtol=0)
    torch.testing.assert_close(agg.project(x, refs, w3), u @ w3, atol=1e-10, rtol=0)
    if encoder == "linear":  # the folded form itself, whether or not project chooses it
        f = agg.fold(w2)
        z = mix(x, refs, f.query, f.query_bias, agg.traj_len).flatten(1)
        torch.testing.assert_close(z @ f.value + f.value_bias, u @ w2, atol=1e-10, rtol=0)
    # Same gradients as the materialised computation.
    params = list(agg.parameters())
    g1 = torch.autograd.grad(agg.project(x, refs, w3).square().sum(), params)
    g2 = torch.autograd.grad((hand_attention(agg, x, refs) @ w3).square().sum(), params)
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("batch", [9, 100])
def test_project_many_shares_one_attention_with_the_same_results(batch):
    """Aggregators attending from the same input to the same states (the actor's and the
    target critic's on the next state), evaluated with their heads side by side: each result
    and gradient equals its own textbook computation, an mlp aggregator among them included."""
    aggs = [_aggregator(seed=0), _aggregator(out_proj=False, seed=1), _aggregator("mlp", seed=2)]
    x, refs = _refs(b=batch)
    g = torch.Generator().manual_seed(4)
    weights = [torch.randn(12, n, generator=g, dtype=torch.float64) for n in (8, 16, 4)]
    got = project_many(x, refs, list(zip(aggs, weights, strict=True)))
    for agg, w, out in zip(aggs, weights, got, strict=True):
        torch.testing.assert_close(out, hand_attention(agg, x, refs) @ w, atol=1e-10, rtol=0)
    params = [p for agg in aggs for p in agg.parameters()]
    g1 = torch.autograd.grad(sum(o.square().sum() for o in got), params)
    pairs = zip(aggs, weights, strict=True)
    g2 = torch.autograd.grad(
        sum((hand_attention(a, x, refs) @ w).square().sum() for a, w in pairs), params
    )
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)


# -------------------------------------------------------------------- DDPG with SR: helpers
def sr_cfg(mode: str = "query", **kw: Any) -> SRConfig:
    ppo = kw.pop("ppo", {})
    base = dict(enabled=True, mode=mode, k=3, D=2, window=60, ref_dim=16, heads=2, backend="torch")
    base.update(kw)
    return SRConfig.from_dict(
        {**base, "ppo": {"num_steps": 64, "num_minibatches": 4, "update_epochs": 1, **ppo}}
    )


def sr_agent(name: str, cfg: SRConfig, archive: int = 400, seed: int = 0):
    torch.manual_seed(seed)
    np.random.seed(seed)
    return make_agent(
        name,
        OBS,
        ACT,
        CPU,
        DDPG_CFG,
        {},
        num_expl_steps=0,
        sr_cfg=cfg,
        sr_archive=archive,
        seed=seed,
    )


def fill_replay(
    agent, episodes: int, rng: np.random.Generator, length: int = 20, capacity: int = 2000
) -> tuple[ReplayBuffer, dict[str, float]]:
    """Acting by the training loop's SR protocol (retrieve → act → add → record; the final
    state's ids at the end), with random states for the env. Returns the replay and the last
    SR metrics."""
    sr, method = agent.extra, agent.method
    specs: dict[str, Any] = {}
    if agent.skill_dim:
        specs["skill"] = ((agent.skill_dim,), np.float32)
    specs.update(sr.extra_specs())  # int32 ids, as the workspace stores them (test 5: int64)
    replay = ReplayBuffer(OBS, ACT, capacity=capacity, nstep=3, extra_specs=specs)
    metrics: dict[str, float] = {}
    for _ in range(episodes):
        sr.begin_episode()
        meta = method.init_meta() if method is not None else {}
        s = rng.standard_normal(OBS).astype(np.float32)
        for t in range(length):
            ids, m = sr.retrieve(s, meta.get("skill"))
            metrics.update(m)
            keys = sr.transition_extras(ids)
            a = agent.act(s, meta, 100, False, extra_keys=ids)
            assert a.shape == (ACT,) and np.isfinite(a).all() and (np.abs(a) <= 1).all()
            s2 = rng.standard_normal(OBS).astype(np.float32)
            r = float(rng.random())
            replay.add(s, a, r, 1.0, **meta, **keys)
            metrics.update(sr.record(s, a, s2, r, t == length - 1))
            s = s2
        ids, _ = sr.retrieve(s, meta.get("skill"), record=False)
        keys = sr.transition_extras(ids)
        metrics.update(sr.end_episode())
        replay.end_episode(s, **meta, **keys)
    return replay, metrics


def clone_params(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.named_parameters()}


def changed(module: torch.nn.Module, before: dict[str, torch.Tensor]) -> set[str]:
    return {k for k, v in module.named_parameters() if not torch.equal(v, before[k])}


@pytest.mark.parametrize("mode", ["query", "nn"])
def test_the_actor_step_is_adams_on_the_actor_gradient(mode):
    """Every actor parameter, the aggregator's included, moves as torch's single-tensor Adam
    (the reference implementation) moves it on the same gradient. CPU fused Adam reads a strided
    gradient as if it were contiguous; the key encoder's gradient from `autograd.grad` is one."""
    agent = sr_agent("rnd", sr_cfg(mode), seed=1)
    replay, _ = fill_replay(agent, 4, np.random.default_rng(5))
    reference = copy.deepcopy(agent)
    lr = reference.actor_opt.param_groups[0]["lr"]
    reference.actor_opt = torch.optim.Adam(reference.actor.parameters(), lr=lr, foreach=False)
    for step in range(3):
        batch = replay.sample(32)
        for a in (agent, reference):
            torch.manual_seed(step)
            a.update(batch, 100 + step, reward_free=True)
    got, want = dict(agent.actor.named_parameters()), dict(reference.actor.named_parameters())
    assert any(k.startswith("aggregator.k_enc") for k in got)
    for k in want:
        torch.testing.assert_close(got[k], want[k], atol=1e-6, rtol=1e-5, msg=k)


def test_the_actor_gradient_is_the_textbook_one_with_separate_attentions():
    """The actor's step computes its own u and the stepped critic's in one attention (heads side
    by side); its gradient must be that of −min Q(s, π(s, u_actor), u_critic) with each u from
    materialised attention (`scaled_dot_product_attention`) on its own, the critic's held
    constant."""
    agent = sr_agent("rnd", sr_cfg("query"), seed=1)
    replay, _ = fill_replay(agent, 4, np.random.default_rng(5))
    batch = replay.sample(32)
    refs, _ = agent.extra.batch_inputs(batch)
    agent.actor_opt.step = lambda: None  # keep the gradient, skip the step
    step = 100
    torch.manual_seed(7)
    agent.update_actor(batch.obs, None, step, refs)
    got = {n: p.grad.clone() for n, p in agent.actor.named_parameters()}

    def u_term(net, weight):
        agg = net.aggregator
        return agg.out(agg.token_attention(batch.obs, refs)) @ weight

    with torch.no_grad():
        critic_term = u_term(agent.critic, agent.critic.heads.ref_weight)
    torch.manual_seed(7)
    mu = agent.actor(batch.obs, ref_term=u_term(agent.actor, agent.actor.ref_weight))
    action = noisy_action(mu, agent.stddev(step), agent.stddev_clip)
    q = agent.critic(batch.obs, action, ref_term=critic_term).min(dim=0).values
    names, params = zip(*agent.actor.named_parameters(), strict=True)
    want = torch.autograd.grad(-q.mean(), params, allow_unused=True)
    assert any(n.startswith("aggregator.k_enc") for n in names)
    for n, w in zip(names, want, strict=True):
        w = torch.zeros_like(got[n]) if w is None else w
        torch.testing.assert_close(got[n], w, atol=1e-6, rtol=1e-4, msg=n)


# ------------------------------------------------------- 7. frozen critic aggregator in finetune
@pytest.mark.parametrize("freeze", [True, False])
def test_finetuning_freezes_the_critic_aggregator_not_the_actors(freeze):
    rng = np.random.default_rng(8)
    cfg = sr_cfg("nn", freeze_critic_aggregator=freeze)
    pretrained = sr_agent("rnd", cfg, seed=1)
    fill_replay(pretrained, 4, rng)
    agent = sr_agent("rnd", cfg, seed=2)
    agent.init_from_pretrained(pretrained.snapshot_state_dict())
    agent.extra.start_finetune(10)
    for k, v in pretrained.critic.aggregator.state_dict().items():  # copied from the snapshot
        assert torch.equal(v, agent.critic.aggregator.state_dict()[k]), k
    replay, _ = fill_replay(agent, 3, rng)
    actor_agg = clone_params(agent.actor.aggregator)
    critic_agg = clone_params(agent.critic.aggregator)
    target_agg = {k: v.clone() for k, v in agent.critic_target.aggregator.state_dict().items()}
    heads, trunk = clone_params(agent.critic.heads), clone_params(agent.critic.trunk)
    for step in range(3):
        metrics = agent.update(replay.sample(32), 100 + step, reward_free=False)
        assert all(np.isfinite(v) for v in metrics.values()), metrics
    # Every part of the actor's aggregator learns (gradients reach all of them).
    assert changed(agent.actor.aggregator, actor_agg) == set(actor_agg)
    assert changed(agent.critic.heads, heads) == set(heads)
    assert changed(agent.critic.trunk, trunk) == set(trunk)
    if freeze:
        assert changed(agent.critic.aggregator, critic_agg) == set()
        for k, v in agent.critic_target.aggregator.state_dict().items():
            assert torch.equal(v, target_agg[k]), k
    else:  # control: the same updates do move it when it is not frozen
        assert changed(agent.critic.aggregator, critic_agg) == set(critic_agg)


def test_a_fresh_critic_keeps_its_aggregator_learning():
    """`init.critic=false`: nothing of the critic is copied, so there is no pretrained
    aggregator to freeze; the fresh one learns with the rest of the critic."""
    rng = np.random.default_rng(8)
    cfg = sr_cfg("nn")
    pretrained = sr_agent("rnd", cfg, seed=1)
    fill_replay(pretrained, 4, rng)
    agent = sr_agent("rnd", cfg, seed=2)
    fresh = clone_params(agent.critic.aggregator)
    agent.init_from_pretrained(pretrained.snapshot_state_dict(), critic=False)
    agent.extra.start_finetune(10)
    assert changed(agent.critic.aggregator, fresh) == set()  # not copied
    assert not agent.critic_aggregator_frozen
    replay, _ = fill_replay(agent, 3, rng)
    for step in range(3):
        agent.update(replay.sample(32), 100 + step, reward_free=False)
    assert changed(agent.critic.aggregator, fresh) == set(fresh)


# ------------------------------------------------------------------ 8. snapshot and checkpoint
def test_snapshot_round_trip_restores_memory_query_and_aggregators(tmp_path):
    rng = np.random.default_rng(9)
    cfg = sr_cfg("query", window=50)
    pre = sr_agent("rnd", cfg, archive=300, seed=1)
    fill_replay(pre, 8, rng, length=17)  # 144 states: the window (50) evicted several times
    assert pre.extra.query.iteration > 0  # the query policy was trained
    path = tmp_path / "snap.pt"
    torch.save(pre.snapshot_state_dict(), path)
    snap = torch.load(path, weights_only=True)
    fresh = sr_agent("rnd", cfg, archive=777, seed=2)  # another archive size: ids must map
    fresh.init_from_pretrained(snap)
    a, b = pre.extra.memory, fresh.extra.memory
    assert (b.total, len(b), b.oldest_searchable) == (a.total, len(a), a.oldest_searchable)
    window = np.arange(a.oldest_searchable, a.total)
    np.testing.assert_array_equal(
        b.trajectory_ids(window[:, None]), a.trajectory_ids(window[:, None])
    )
    inside = window[a.trajectory_ids(window[:, None])[:, 0].min(axis=1) >= a.oldest_searchable]
    assert len(inside) > 40
    np.testing.assert_array_equal(b.trajectories(inside[:, None]), a.trajectories(inside[:, None]))
    queries = rng.standard_normal((20, OBS)).astype(np.float32)
    for got, want in zip(b.search(queries, 3), a.search(queries, 3), strict=True):
        np.testing.assert_array_equal(got, want)
    for part in ("actor", "critic.aggregator", "critic.trunk"):
        mod_a, mod_b = pre, fresh
        for attr in part.split("."):
            mod_a, mod_b = getattr(mod_a, attr), getattr(mod_b, attr)
        for k, v in mod_a.state_dict().items():
            assert torch.equal(v, mod_b.state_dict()[k]), f"{part}.{k}"
    for k, v in pre.extra.query.policy.state_dict().items():
        assert torch.equal(v, fresh.extra.query.policy.state_dict()[k]), k


def test_snapshot_keeps_the_trajectories_of_the_oldest_keys():
    d = 3
    cfg = SRConfig(enabled=True, mode="nn", k=2, D=d, window=8, backend="torch")
    sr = SelfReference(cfg, 2, 0, CPU, archive=30)
    mem = sr.memory
    add_id_episodes(mem, [7, 7, 7])  # ids 0-6, 7-13, 14-20; the window is 13-20
    assert mem.oldest_searchable == 13
    fresh_sr = SelfReference(cfg, 2, 0, CPU, archive=30)
    fresh_sr.load_snapshot(sr.snapshot_state_dict())
    fresh = fresh_sr.memory
    key = np.array([[13]])  # last state of episode 7-13: trajectory 11, 12, 13
    assert mem.trajectory_ids(key).tolist() == [[[11, 12, 13]]]
    want = np.stack([id_state(i) for i in (11, 12, 13)])[None]  # (keys, D, obs)
    np.testing.assert_array_equal(mem.trajectories(key), want)
    np.testing.assert_array_equal(fresh.trajectories(key), want)


def test_memory_refuses_a_state_of_another_trajectory_length():
    mem = ReferenceMemory(2, window=8, traj_len=3, backend="torch")
    add_id_episodes(mem, [5])
    other = ReferenceMemory(2, window=8, traj_len=4, backend="torch")
    with pytest.raises(ConfigError, match=r"sr\.D=3, not sr\.D=4"):
        other.load_state_dict(mem.state_dict())


def test_checkpoint_round_trip_continues_identically():
    rng = np.random.default_rng(10)
    cfg = sr_cfg("query", window=50)
    archive = archive_size(cfg.window, 40, cfg.D, 15)  # 111
    a = sr_agent("rnd", cfg, archive=archive, seed=1)
    replay, _ = fill_replay(a, 9, rng, length=15, capacity=40)  # 144 states > 111: it wrapped
    for step in range(2):
        a.update(replay.sample(32), 100 + step, reward_free=True)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = sr_agent("rnd", cfg, archive=archive, seed=2)
    b.load_state_dict(torch.load(buf, weights_only=False))
    ma, mb = a.extra.memory, b.extra.memory
    assert (mb.total, len(mb)) == (ma.total, len(ma))
    archived = np.arange(ma.total - ma.capacity + cfg.D, ma.total)[:, None]
    np.testing.assert_array_equal(mb.trajectory_ids(archived), ma.trajectory_ids(archived))
    np.testing.assert_array_equal(mb.trajectories(archived), ma.trajectories(archived))
    queries = rng.standard_normal((20, OBS)).astype(np.float32)
    for got, want in zip(mb.search(queries, 3), ma.search(queries, 3), strict=True):
        np.testing.assert_array_equal(got, want)
    assert (b.extra.episodes, b.extra.query_episodes) == (a.extra.episodes, a.extra.query_episodes)
    qa, qb = a.extra.query, b.extra.query
    assert (qb.filled, qb.iteration) == (qa.filled, qa.iteration) and qa.filled > 0
    for k in qa.buf:
        np.testing.assert_array_equal(qb.buf[k], qa.buf[k])
    # Continuing both gives the same numbers: SR rng, PPO update, DDPG update.
    np.testing.assert_array_equal(
        ma.random_ids(4, 3, a.extra.rng), mb.random_ids(4, 3, b.extra.rng)
    )
    batch = replay.sample(32)
    for agent in (a, b):
        torch.manual_seed(123)
        agent.extra.query.update(bootstrap_x=None)
        agent.update(batch, 200, reward_free=True)
    for part in ("actor", "critic", "critic_target"):
        for k, v in getattr(a, part).state_dict().items():
            assert torch.equal(v, getattr(b, part).state_dict()[k]), f"{part}.{k}"
    for k, v in qa.policy.state_dict().items():
        assert torch.equal(v, qb.policy.state_dict()[k]), k


# ---------------------------------------------------------------- 11. every method × SR
CASES = [(name, "query", False) for name in sorted(METHODS)] + [
    ("ddpg", "query", False),
    ("rnd", "nn", False),
    ("rnd", "random", False),
    ("rnd", "noise", False),
    ("rnd", "query", True),
    ("rnd", "random", True),
    ("diayn", "query", True),
]


@pytest.mark.parametrize(("name", "mode", "requery"), CASES)
def test_every_method_updates_with_sr(name, mode, requery):
    rng = np.random.default_rng(11)
    agent = sr_agent(name, sr_cfg(mode, requery=requery))
    pretrain = name != "ddpg"
    if pretrain:  # the query module's PPO reward is the intrinsic reward, as in the workspace
        agent.extra.set_reward_fn(agent.method.compute_reward)
    replay, sr_metrics = fill_replay(agent, 4, rng, length=40)
    if mode == "query":  # 80 query steps: one PPO update of 64 happened
        assert agent.extra.query.iteration == 1 and "sr/query_identity_loss" in sr_metrics
    assert all(np.isfinite(v) for v in sr_metrics.values()), sr_metrics
    if mode == "noise":
        assert "sr_keys" not in replay.extras and agent.actor.aggregator is None
    nets = {"actor": agent.actor, "critic": agent.critic}
    before = {n: {k: v.detach().clone() for k, v in m.named_parameters()} for n, m in nets.items()}
    for step in range(2):
        metrics = agent.update(replay.sample(32), 100 + step, reward_free=pretrain)
        assert metrics and all(np.isfinite(v) for v in metrics.values()), metrics
    # Both networks learned, u's columns and (where there is one) the aggregator included.
    for n, net in nets.items():
        moved = changed(net, before[n])
        ref = "ref_weight" if n == "actor" else "heads.ref_weight"
        assert any(k.startswith("trunk.") for k in moved) and ref in moved, (n, moved)
        if net.aggregator is not None:
            assert any(k.startswith("aggregator.") for k in moved), (n, moved)


def _brute_force_ids(
    ids: np.ndarray, states: np.ndarray, queries: np.ndarray, k: int, exclude: np.ndarray
) -> list[set]:
    """Top-k cosine (float64 numpy) over `states` with global `ids`, the test's own data, each
    query's excluded id range [first, last] left out."""
    unit = states.astype(np.float64) / np.linalg.norm(states, axis=1, keepdims=True)
    q = queries.astype(np.float64) / np.linalg.norm(queries, axis=1, keepdims=True)
    out = []
    for row, (first, last) in zip(q @ unit.T, exclude, strict=True):
        allowed = ~((ids >= first) & (ids <= last))
        order = np.argsort(-np.where(allowed, row, -np.inf), kind="stable")[:k]
        out.append({int(ids[j]) for j in order if allowed[j]})
    return out


@pytest.mark.parametrize("backend", ["faiss", "torch"])
def test_search_with_excluded_ranges_equals_brute_force(backend):
    rng = np.random.default_rng(5)
    mem = ReferenceMemory(6, window=50, archive=120, traj_len=2, backend=backend)
    episodes = [rng.standard_normal((n, 6)).astype(np.float32) for n in (13, 20, 9, 17)]
    for states in episodes:  # 59 states with ids 0..58: the window of 50 holds ids 9..58
        mem.add_episode(states)
    searchable = np.concatenate(episodes)[9:]
    queries = rng.standard_normal((5, 6)).astype(np.float32)
    exclude = np.array([[13, 32], [42, 58], [0, -1], [9, 58], [33, 41]])  # the third: empty
    ids, _ = mem.search(queries, 4, exclude)
    truth = _brute_force_ids(np.arange(9, 59), searchable, queries, 4, exclude)
    for row, want in zip(ids, truth, strict=True):
        assert set(row[row >= 0].tolist()) == want
    assert (ids[3] == -1).all()  # [9, 58] covers the whole window (ids 9..58)
    drawn = mem.random_ids(5, 30, np.random.default_rng(0), exclude)
    for row, (first, last) in zip(drawn, exclude, strict=True):
        live = row[row >= 0]
        assert ((live >= mem.oldest_searchable) & (live < mem.total)).all()
        assert not ((live >= first) & (live <= last)).any()
    assert (drawn[3] == -1).all() and (drawn[[0, 1, 2, 4]] >= 0).all()


@pytest.mark.parametrize("mode", ["nn", "query"])
def test_requery_repeats_the_act_time_search_without_the_rows_own_episode(mode):
    """`sr.requery` at update time: a row's own episode (appended since it was acted) is never
    retrieved; the last finished episode's rows, whose search set has not changed since, get
    exactly the ids retrieved at act time when they queried with the state (`nn`, and the
    pretraining episodes that query with s_t); the others match a brute-force search."""
    rng = np.random.default_rng(3)
    agent = sr_agent("rnd", sr_cfg(mode, requery=True, window=300), archive=400)
    sr = agent.extra
    replay, _ = fill_replay(agent, 4, rng, length=20)
    rows = np.arange(replay.size)
    first = replay.extras["sr_episode_first"][rows, 0]
    learned = replay.extras["sr_learned"][rows, 0]
    episode = replay.episode[rows]
    assert first.tolist() == np.repeat([0, 21, 42, 63], 21).tolist()  # 20 steps + final state
    want_learned = [1, 0, 1, 0] if mode == "query" else [0, 0, 0, 0]  # the half-episode rule
    assert learned.tolist() == np.repeat(want_learned, 21).tolist()
    extras = {
        "sr_episode_first": torch.as_tensor(replay.extras["sr_episode_first"][rows]),
        "sr_learned": torch.as_tensor(replay.extras["sr_learned"][rows]),
    }
    obs = torch.as_tensor(replay.obs[rows])
    ids = sr.requery(obs, None, extras).numpy()
    own = np.stack([first, first + 20], axis=1)  # each row's episode: 21 states from `first`
    np.testing.assert_array_equal(sr.memory.episode_range(first), own)
    assert not ((ids >= own[:, :1]) & (ids <= own[:, 1:])).any()
    stored = replay.extras["sr_keys"][rows]
    last = episode == episode.max()
    np.testing.assert_array_equal(np.sort(ids[last], 1), np.sort(stored[last], 1))
    by_state = learned < 0.5
    # The memory holds the 4 episodes' 84 states with ids 0..83, in the replay's row order.
    truth = _brute_force_ids(rows, replay.obs[rows], replay.obs[rows], sr.k, own)
    for i in np.flatnonzero(by_state):
        assert set(ids[i].tolist()) == truth[i]
    if mode == "query":  # learned rows query with a sampled query, not the state
        assert any(set(ids[i].tolist()) != truth[i] for i in np.flatnonzero(~by_state))


# --------------------------------------------------------------------- 12. config validation
@pytest.mark.parametrize(
    ("override", "patterns"),
    [
        ({"k": 0}, ["sr.k=0", "integers >= 1"]),
        ({"D": 0}, ["sr.D=0", "integers >= 1"]),
        ({"k": 5, "D": 3, "window": 14}, ["sr.window=14", "sr.k * sr.D = 15"]),
        ({"mode": "bogus"}, ["'bogus'", "query, nn, random, noise"]),
        ({"backend": "x"}, ["'x'", "auto, faiss, torch"]),
        ({"encoder": "rnn"}, ["'rnn'", "linear, mlp"]),
        ({"ref_dim": 10, "heads": 4}, ["sr.ref_dim=10", "sr.heads=4"]),
        ({"ppo": {"num_steps": 0}}, ["sr.ppo.num_steps=0", "integers >= 1"]),
        ({"requery": "maybe"}, ["sr.requery='maybe'", "true, false"]),
        ({"out_proj": "perhaps"}, ["sr.out_proj='perhaps'", "true, false"]),
        ({"ppo": {"norm_adv": 1}}, ["sr.ppo.norm_adv=1", "true, false"]),
        ({"ppo": {"lr": -1}}, ["sr.ppo.lr=-1", "(0, inf)"]),
        ({"ppo": {"gamma": 5}}, ["sr.ppo.gamma=5", "[0, 1]"]),
        ({"ppo": {"clip_coef": -1.0}}, ["sr.ppo.clip_coef=-1.0", "(0, inf)"]),
        ({"ppo": {"identity_coef": -0.5}}, ["sr.ppo.identity_coef=-0.5", "[0, inf)"]),
        ({"ppo": {"epochs": 3}}, ["epochs", "update_epochs"]),
        ({"kk": 3}, ["kk", "window"]),
    ],
)
def test_bad_sr_config_names_the_value_and_the_valid_range(override, patterns):
    with pytest.raises(ConfigError) as exc:
        SRConfig.from_dict({"enabled": True, **override})
    message = str(exc.value)
    assert len(message.splitlines()) == 1
    for p in patterns:
        assert p in message, message


def test_sr_config_defaults_and_run_name_tags():
    cfg = SRConfig.from_dict({"enabled": True})
    assert (cfg.k, cfg.D, cfg.window, cfg.mode) == (10, 5, 100_000, "query")
    tags = {m: SRConfig(enabled=True, mode=m).tag for m in ("query", "nn", "random", "noise")}
    assert tags == {"query": "_sr", "nn": "_sr-nn", "random": "_sr-random", "noise": "_sr-noise"}
    assert SRConfig(enabled=False).tag == ""
    assert not SRConfig().reuse_critic_reference  # the paper's update by default (opt-in speed)
    for key, value in (("freeze_critic_aggregator", False), ("requery", True)):
        cfg = SRConfig(enabled=True, mode="nn", **{key: value})
        assert cfg.tag == f"_sr-nn-{key}{value}" and cfg.snapshot_tag == "_sr-nn"


@pytest.mark.parametrize("b", [7, 100])  # acting-sized and update-sized batches
def test_actor_and_critic_consume_u_like_the_unfused_networks(b):
    """The fused reference path (u's contribution to the first layer) equals concatenating u
    to the features and applying the layers by hand."""
    agent = sr_agent("diayn", sr_cfg("nn"))
    actor, critic = agent.actor.double(), agent.critic.double()
    g = torch.Generator().manual_seed(3)
    kd = 3 * 2
    obs = torch.randn(b, OBS, generator=g, dtype=torch.float64)
    skill = F.one_hot(torch.arange(b) % agent.skill_dim, agent.skill_dim).double()
    action = torch.rand(b, ACT, generator=g, dtype=torch.float64) * 2 - 1
    refs = torch.randn(b, kd, OBS, generator=g, dtype=torch.float64)
    x = torch.cat([obs, skill], dim=1)

    u = hand_attention(actor.aggregator, x, refs)
    h = torch.cat([actor.trunk(x), u], dim=1)
    lin = [m for m in actor.policy if isinstance(m, torch.nn.Linear)]
    w0 = lin[0].weight  # over [feature, u], or over feature with u's columns kept apart
    if w0.shape[1] != h.shape[1]:
        w0 = torch.cat([w0, actor.ref_weight.T], dim=1)
    assert len(lin) == 2  # URLB's states layout: one hidden layer after the trunk
    h = torch.relu(h @ w0.T + lin[0].bias)
    want = torch.tanh(h @ lin[1].weight.T + lin[1].bias)
    torch.testing.assert_close(actor(obs, skill, refs), want, atol=1e-10, rtol=0)

    u = hand_attention(critic.aggregator, x, refs)
    h = torch.cat([critic.trunk(torch.cat([x, action], dim=1)), u], dim=1)
    heads, hid = critic.heads, critic.hidden_dim
    w0 = heads.first.weight  # (2·H, feature): the two heads' first layers, rows stacked
    if w0.shape[1] != h.shape[1]:  # u's columns kept apart
        w0 = torch.cat([w0, heads.ref_weight.T], dim=1)
    qs = []
    for i in range(2):
        rows = slice(i * hid, (i + 1) * hid)
        z = torch.relu(h @ w0[rows].T + heads.first.bias[rows])
        qs.append(z @ heads.out_weight[i][:, None] + heads.out_bias[i])
    torch.testing.assert_close(
        critic(obs, action, skill, refs), torch.stack(qs), atol=1e-10, rtol=0
    )


def test_the_policys_own_intrinsic_return_leaves_the_memory_and_query_module_alone():
    """`policy_intrinsic_returns` (the forgetting measure's snapshot normaliser) plays with the
    agent's retrieval as it is: nothing is added to the memory, the query module records no
    step and takes no PPO step; every episode is scored by the reward function given."""
    import dm_env

    from selfref.envs import TimeStep
    from selfref.train.forgetting import policy_intrinsic_returns

    class Env:  # 20-step episodes of random states
        def __init__(self) -> None:
            self.rng, self.t = np.random.default_rng(1), 0

        def reset(self) -> TimeStep:
            self.t = 0
            return TimeStep(dm_env.StepType.FIRST, 0.0, 1.0, self.obs())

        def step(self, action: np.ndarray) -> TimeStep:
            self.t += 1
            kind = dm_env.StepType.LAST if self.t == 20 else dm_env.StepType.MID
            return TimeStep(kind, 0.0, 1.0, self.obs())

        def obs(self) -> np.ndarray:
            return self.rng.standard_normal(OBS).astype(np.float32)

    rng = np.random.default_rng(12)
    agent = sr_agent("rnd", sr_cfg("query"))
    sr = agent.extra
    sr.set_reward_fn(agent.method.compute_reward)
    fill_replay(agent, 3, rng, length=20)
    sr.start_finetune(10)
    total, iteration, filled = sr.memory.total, sr.query.iteration, sr.query.filled
    scored: list[int] = []

    def reward_fn(batch):
        scored.append(len(batch.obs))
        return torch.ones(len(batch.obs), 1)

    returns = policy_intrinsic_returns(agent, sr, Env(), reward_fn, episodes=3, step=100)
    assert returns == [20.0, 20.0, 20.0] and scored == [20, 20, 20]
    assert (sr.memory.total, sr.query.iteration, sr.query.filled) == (total, iteration, filled)
    with pytest.raises(ValueError, match="seed phase"):
        policy_intrinsic_returns(agent, sr, Env(), reward_fn, 1, step=-1)
