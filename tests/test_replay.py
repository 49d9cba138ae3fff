"""Replay buffer against hand-computed n-step returns, discounts and episode boundaries."""

from __future__ import annotations

import numpy as np
import pytest

from selfref.replay import ReplayBuffer

GAMMA = 0.9


def fill(
    buf: ReplayBuffer, episode: int, rewards: list[float], discounts: list[float] | None = None
):
    """Episode whose obs encode (episode, t) so every gathered state can be identified."""
    discounts = discounts or [1.0] * len(rewards)
    for t, (r, d) in enumerate(zip(rewards, discounts, strict=True)):
        buf.add(
            np.array([episode, t], np.float32),
            np.array([t], np.float32),
            r,
            d,
            tag=[episode * 100 + t],
        )
    T = len(rewards)
    buf.end_episode(np.array([episode, T], np.float32), tag=[episode * 100 + T])


def make(capacity: int = 100, nstep: int = 3, urlb: bool = False) -> ReplayBuffer:
    return ReplayBuffer(
        2,
        1,
        capacity=capacity,
        nstep=nstep,
        discount=GAMMA,
        extra_specs={"tag": ((1,), np.int64)},
        seed=0,
        urlb_sampling=urlb,
    )


def test_nstep_return_and_discount_by_hand():
    buf = make()
    fill(buf, 0, [1.0, 2.0, 3.0, 4.0, 5.0])
    out = buf.gather(np.array([0, 1, 2, 3, 4]))
    # From t=0: 1 + 0.9*2 + 0.81*3, next obs t=3, discount 0.9^3.
    assert out["reward"][0, 0] == pytest.approx(1 + 0.9 * 2 + 0.81 * 3)
    assert out["discount"][0, 0] == pytest.approx(0.729)
    np.testing.assert_array_equal(out["next_obs"][0], [0, 3])
    # From t=3: only two steps left (4, 5), truncated at the episode's end: bootstraps from t=5.
    assert out["reward"][3, 0] == pytest.approx(4 + 0.9 * 5)
    assert out["discount"][3, 0] == pytest.approx(0.81)
    np.testing.assert_array_equal(out["next_obs"][3], [0, 5])
    # From the last transition: one step.
    assert out["reward"][4, 0] == pytest.approx(5.0)
    assert out["discount"][4, 0] == pytest.approx(0.9)
    np.testing.assert_array_equal(out["next_obs"][4], [0, 5])
    np.testing.assert_array_equal(out["action"][:, 0], [0, 1, 2, 3, 4])


def test_env_discount_enters_product_and_stops_reward_after_termination():
    buf = make()
    # Termination after the second step (discount 0): the third reward must not count.
    fill(buf, 0, [1.0, 2.0, 3.0, 4.0], discounts=[1.0, 0.0, 1.0, 1.0])
    out = buf.gather(np.array([0]))
    assert out["reward"][0, 0] == pytest.approx(1 + 0.9 * 2)
    assert out["discount"][0, 0] == 0.0


def test_sampling_never_crosses_episode_boundaries():
    buf = make(capacity=1000, nstep=3)
    for ep in range(6):
        fill(buf, ep, list(np.arange(7, dtype=float)))
    batch = buf.sample(4096)
    obs, nxt = batch.obs.numpy(), batch.next_obs.numpy()
    assert (obs[:, 0] == nxt[:, 0]).all(), "next state from another episode"
    assert (obs[:, 1] < 7).all(), "sampled an episode's final row as a transition start"
    assert ((nxt[:, 1] - obs[:, 1]) == np.minimum(3, 7 - obs[:, 1])).all()
    # Extras come from the start row and the n-step row.
    assert (batch.extras["tag"][:, 0].numpy() == obs[:, 0] * 100 + obs[:, 1]).all()
    assert (batch.next_extras["tag"][:, 0].numpy() == nxt[:, 0] * 100 + nxt[:, 1]).all()
    # Every valid start is reachable (7 per episode).
    starts = set(map(tuple, obs.astype(int)))
    assert len(starts) == 6 * 7


def test_urlb_sampling_takes_whole_horizons_of_finished_episodes_only():
    """URLB's replay_buffer.py: an episode of T steps offers starts 0..T − n (its index
    `randint(0, T − n + 1)`), and only saved (finished) episodes are read."""
    buf = make(capacity=1000, nstep=3, urlb=True)
    for ep in range(3):
        fill(buf, ep, list(np.arange(7, dtype=float)))
    for t in range(5):  # the running episode: never sampled
        buf.add(np.array([3, t], np.float32), np.zeros(1), 1.0, 1.0)
    batch = buf.sample(4096)
    obs = batch.obs.numpy()
    assert set(map(tuple, obs.astype(int))) == {(e, t) for e in range(3) for t in range(5)}
    assert ((batch.next_obs - batch.obs).numpy()[:, 1] == 3).all()  # always the full horizon


def test_newest_row_of_running_episode_is_not_sampled():
    buf = make()
    for t in range(4):
        buf.add(np.array([0, t], np.float32), np.zeros(1), 1.0, 1.0)
    obs = buf.sample(2000).obs.numpy()
    assert set(obs[:, 1].astype(int)) == {0, 1, 2}  # row 3 has no successor yet
    assert buf.num_valid() == 3


def test_ring_wrap_overwrites_oldest_and_stays_valid():
    buf = make(capacity=20, nstep=3)
    for ep in range(5):  # 5 episodes × 8 rows = 40 rows through a 20-row ring
        fill(buf, ep, [float(t) for t in range(7)])
    assert len(buf) == 20
    batch = buf.sample(3000)
    obs, nxt = batch.obs.numpy(), batch.next_obs.numpy()
    assert set(obs[:, 0].astype(int)) <= {2, 3, 4}
    assert (obs[:, 0] == nxt[:, 0]).all()
    assert ((nxt[:, 1] - obs[:, 1]) == np.minimum(3, 7 - obs[:, 1])).all()
    # Rewards are the hand-computed n-step sums of rewards t, t+1, ...
    t = obs[:, 1]
    m = nxt[:, 1] - t
    expected = sum(np.where(k < m, (t + k) * GAMMA**k, 0.0) for k in range(3))
    np.testing.assert_allclose(batch.reward.numpy()[:, 0], expected, rtol=1e-6)


def test_state_dict_round_trip_continues_identically():
    a = make(capacity=50)
    for ep in range(3):
        fill(a, ep, [1.0, 2.0, 3.0, 4.0])
    b = make(capacity=50)
    b.load_state_dict(a.state_dict())
    for _ in range(3):
        x, y = a.sample(16), b.sample(16)
        np.testing.assert_array_equal(x.obs.numpy(), y.obs.numpy())
        np.testing.assert_array_equal(x.reward.numpy(), y.reward.numpy())
    fill(a, 3, [5.0])
    fill(b, 3, [5.0])
    np.testing.assert_array_equal(a.obs, b.obs)


def test_a_checkpoint_without_a_per_row_field_is_refused():
    """A replay that stores a field per row (an SR setting's, say) cannot resume from a
    checkpoint written without it: the rows would silently read zeros."""
    from selfref.errors import ConfigError

    a = make(capacity=50)
    fill(a, 0, [1.0, 2.0])
    b = ReplayBuffer(2, 1, capacity=50, nstep=3, extra_specs={"sr_learned": ((1,), np.uint8)})
    with pytest.raises(ConfigError, match="has no sr_learned per row"):
        b.load_state_dict(a.state_dict())


def test_seeded_sampling_is_deterministic():
    def draw(seed: int) -> np.ndarray:
        buf = ReplayBuffer(2, 1, capacity=100, nstep=3, seed=seed)
        fill(buf, 0, [1.0] * 20)
        return buf.sample(64).obs.numpy()

    np.testing.assert_array_equal(draw(3), draw(3))
    assert not np.array_equal(draw(3), draw(4))


def test_complete_since_lists_the_transitions_written_since_a_mark_across_the_wrap():
    """Episodes of 3 transitions (4 rows with the final observation) in a 14-row ring: from a
    marked row, every later transition whose next observation is stored, in order, each with
    its own next observation and reward."""
    buf = ReplayBuffer(obs_dim=1, action_dim=1, capacity=14, nstep=1)
    written: list[tuple[float, float, float]] = []  # (obs, next obs, reward) per transition
    mark = None
    for episode in range(4):
        for t in range(3):
            obs = 10.0 * episode + t
            buf.add(np.array([obs], np.float32), np.zeros(1, np.float32), obs / 100, 1.0)
            if episode == 1 and t == 1:
                mark, first = buf.newest_row(), len(written)
            written.append((obs, obs + 1, obs / 100))
        buf.end_episode(np.array([10.0 * episode + 3], np.float32))
    assert mark is not None and buf.cursor < mark  # 16 rows written: the ring has wrapped
    rows = buf.complete_since(mark)
    next_obs, reward = buf.one_step(rows)
    want = written[first:]
    assert next_obs[:, 0].tolist() == [w[1] for w in want]
    np.testing.assert_allclose(reward, [w[2] for w in want], rtol=1e-6)
    assert buf.obs[rows, 0].tolist() == [w[0] for w in want]
