"""The appendix counts bandit: hand-computed rewards and regrets, exact expectations, the CLI."""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pytest

from selfref.bandit import (
    CountRegressionAgent,
    CountsBandit,
    ExponentialAverageAgent,
    SampleAverageAgent,
    epsilon_greedy,
    main,
    make_agent,
    run,
    simulate,
)
from selfref.errors import ConfigError


class Scripted:
    """Plays a fixed arm sequence per run: `arms[run, step]`."""

    def __init__(self, arms: list[list[int]]) -> None:
        self.arms, self.t = np.array(arms), 0

    def act(self, rng: np.random.Generator) -> np.ndarray:
        self.t += 1
        return self.arms[:, self.t - 1]

    def update(self, arms: np.ndarray, rewards: np.ndarray) -> None:
        pass


def test_noiseless_reward_is_minus_the_count_before_the_pull():
    env = CountsBandit(runs=1, n_arms=3, noise_std=0.0)
    rewards = [env.step(np.array([arm]))[0][0] for arm in (0, 0, 1, 0, 1)]
    assert rewards == [0.0, -1.0, 0.0, -2.0, -1.0]


def test_reward_noise_has_the_stated_mean_and_std():
    runs = 20_000  # s.e. of the mean: 10 / √20000 ≈ 0.07
    env = CountsBandit(runs, n_arms=10, noise_std=10.0, rng=np.random.default_rng(0))
    arm = np.full(runs, 2)
    for _ in range(5):
        env.step(arm)
    rewards, _ = env.step(arm)  # sixth pull: n = 5
    assert rewards.mean() == pytest.approx(-5.0, abs=0.4)
    assert rewards.std() == pytest.approx(10.0, abs=0.3)


def test_regret_bookkeeping_on_a_hand_computed_case():
    # counts before each pull, K = 3:   run 0 pulls 0,0,1,0,2   run 1 pulls 2,1,0,2,2
    # run 0: (000)→0  (100)→1−0  (200)→0−0  (210)→2−0  (310)→0−0   regrets 0,1,0,2,0
    # run 1: (000)→0  (001)→0−0  (011)→0−0  (111)→1−1  (112)→2−1   regrets 0,0,0,0,1
    agent = Scripted([[0, 0, 1, 0, 2], [2, 1, 0, 2, 2]])
    rng = np.random.default_rng(0)
    arms, regrets = simulate(agent, 2, 5, rng, rng, n_arms=3, noise_std=10.0)
    assert arms.tolist() == agent.arms.tolist()
    assert regrets.tolist() == [[0, 1, 0, 2, 0], [0, 0, 0, 0, 1]]


def test_random_agent_matches_the_exact_expected_regret():
    k, steps = 3, 6
    exact = np.zeros(steps)  # enumerate all k^steps equally likely arm sequences
    for sequence in itertools.product(range(k), repeat=steps):
        counts, total = [0] * k, 0
        for t, arm in enumerate(sequence):
            total += counts[arm] - min(counts)
            counts[arm] += 1
            exact[t] += total / k**steps
    assert exact[1] == pytest.approx(1 / k)  # the second pull repeats the first w.p. 1/k
    runs = 40_000
    results = run(["random"], runs=runs, steps=steps, seed=3, n_arms=k)
    per_step = results.groupby("step")["cumulative_regret"]
    mean, sem = per_step.mean().to_numpy(), per_step.sem().to_numpy()
    assert np.all(np.abs(mean - exact) <= 5 * sem + 1e-12), (mean, exact)


def test_least_squares_recovers_slope_and_intercept_without_noise():
    agent = CountRegressionAgent(runs=1, n_arms=3)
    for arm in (0, 0, 1, 0, 2, 1):  # counts at the pull: 0, 1, 0, 2, 0, 1
        n = agent.counts[0, arm]
        agent.update(np.array([arm]), np.array([3.0 - 2.0 * n]))
    w, b = agent.coefficients()
    assert w[0] == pytest.approx(-2.0) and b[0] == pytest.approx(3.0)


def test_least_squares_is_intercept_only_until_the_slope_is_identified():
    agent = CountRegressionAgent(runs=1, n_arms=3)
    agent.update(np.array([0]), np.array([4.0]))
    agent.update(np.array([1]), np.array([6.0]))  # both pulls at count 0
    w, b = agent.coefficients()
    assert (w[0], b[0]) == (0.0, 5.0)


def test_noiseless_greedy_least_squares_pays_at_most_one_regret():
    # Before its first repeat it only pulls fresh arms (regret 0); the repeat costs at most 1 and
    # identifies w = −1 exactly, after which it always pulls a least-pulled arm (regret 0).
    results = run(["lsq"], runs=50, steps=200, seed=0, noise_std=0.0, epsilon=0.0)
    final = results[results["step"] == 200]["cumulative_regret"]
    assert set(final) <= {0.0, 1.0}


def test_exponential_and_sample_averages_update_by_hand():
    half = ExponentialAverageAgent(runs=1, n_arms=2, alpha=0.5)
    last = ExponentialAverageAgent(runs=1, n_arms=2, alpha=0.0)
    mean = SampleAverageAgent(runs=1, n_arms=2)
    history = []
    for reward in (4.0, -2.0, 7.0):
        for agent in (half, last, mean):
            agent.update(np.array([1]), np.array([reward]))
        history.append((half.estimates[0, 1], last.estimates[0, 1], mean.estimates[0, 1]))
    # α = 0.5 from 0: 2, 0, 3.5; α = 0: the last reward; sample mean: 4, 1, 3
    assert history == [(2.0, 4.0, 4.0), (0.0, -2.0, 1.0), (3.5, 7.0, 3.0)]
    assert half.estimates[0, 0] == last.estimates[0, 0] == mean.estimates[0, 0] == 0.0


def test_epsilon_greedy_breaks_ties_at_random_and_explores_uniformly():
    rng = np.random.default_rng(0)
    values = np.tile([1.0, 5.0, 5.0, 0.0], (20_000, 1))
    greedy = epsilon_greedy(values, 0.0, rng)
    assert set(greedy) == {1, 2} and abs((greedy == 1).mean() - 0.5) < 0.02
    uniform = np.bincount(epsilon_greedy(values, 1.0, rng), minlength=4) / len(values)
    assert np.allclose(uniform, 0.25, atol=0.02)


def test_seeded_runs_are_deterministic_and_agents_independent():
    a = run(["random", "ema-0.1", "lsq"], runs=3, steps=60, seed=1)
    b = run(["random", "ema-0.1", "lsq"], runs=3, steps=60, seed=1)
    pd.testing.assert_frame_equal(a, b)
    alone = run(["lsq"], runs=3, steps=60, seed=1)
    pd.testing.assert_frame_equal(a[a["agent"] == "lsq"].reset_index(drop=True), alone)
    other = run(["lsq"], runs=3, steps=60, seed=2)
    assert not np.array_equal(alone["arm"], other["arm"])


@pytest.mark.parametrize(
    ("kwargs", "bad", "hint"),
    [
        ({"agents": ["ucb"]}, "'ucb'", "random, mean, lsq, ema-<alpha>"),
        ({"agents": ["ema-1.5"]}, "'ema-1.5'", "0 <= alpha <= 1"),
        ({"agents": ["lsq", "lsq"]}, "'lsq'", "more than once"),
        ({"runs": 0}, "got 0", "runs must be >= 1"),
        ({"steps": -3}, "got -3", "steps must be >= 1"),
        ({"epsilon": 1.5}, "got 1.5", "[0, 1]"),
        ({"seed": -1}, "got -1", "seed must be >= 0"),
    ],
)
def test_bad_input_raises_config_error(kwargs, bad, hint):
    with pytest.raises(ConfigError) as exc:
        run(**{"agents": ["random"], "runs": 1, "steps": 1, **kwargs})
    assert bad in str(exc.value) and hint in str(exc.value)


def test_make_agent_parses_alpha():
    agent = make_agent("ema-0.9", runs=2)
    assert isinstance(agent, ExponentialAverageAgent) and agent.alpha == 0.9


def test_cli_writes_results_and_prints_table_lowest_first(tmp_path, capsys):
    out = tmp_path / "sub" / "bandit"
    main(["--out", str(out), "--runs", "2", "--steps", "40", "--agents", "random", "lsq"])
    for suffix in (".csv", ".png", ".pdf"):
        assert (tmp_path / "sub" / f"bandit{suffix}").stat().st_size > 0
    table = pd.read_csv(tmp_path / "sub" / "bandit.csv")
    assert len(table) == 2 * 40 and set(table["runs"]) == {2}
    last = table[table["step"] == 40].set_index("agent")["mean_cumulative_regret"]
    printed = [line.split()[0] for line in capsys.readouterr().out.splitlines()[2:4]]
    assert printed == list(last.sort_values().index)


@pytest.mark.parametrize(
    ("args", "bad"),
    [(["--agents", "random", "greedy"], "'greedy'"), (["--runs", "0"], "runs must be >= 1")],
)
def test_cli_bad_input_is_one_line_exit_2_and_writes_nothing(args, bad, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--out", str(tmp_path / "bandit"), "--steps", "5", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("selfref: error:") and bad in err
    assert not any(tmp_path.iterdir())


def test_cli_out_directory_gets_bandit_files(tmp_path):
    main(["--out", str(tmp_path), "--runs", "1", "--steps", "5", "--agents", "lsq"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bandit.csv", "bandit.pdf", "bandit.png"]
