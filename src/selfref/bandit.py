"""`selfref bandit`: the paper's appendix counts bandit (Appendix A, Figure "mab-regret").

Pulling an arm lowers its reward: arm k pays `r^k = -n^k + N(0, noise_std²)`, where `n^k` is how
often k was pulled before. To an agent that ignores its own history the arms drift (the reward is
nonstationary, like a count-based intrinsic reward during URL pretraining); to an agent that
regresses reward on counts it is a fixed function, which is the paper's case for Self-Reference.
Everything is vectorised over independent runs: arrays are `(runs,)` or `(runs, n_arms)`.

    selfref bandit --out results/bandit --runs 10 --steps 1000 --seed 0

Library use: `run(agents, runs, steps, seed)` gives per-run, per-step regret; `summarize` averages
it over runs; `plot` and `write_results` draw and save it. docs/bandit.md says how the paper's
definitions are read.
"""

from __future__ import annotations

import argparse
import re
import sys
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import pandas as pd

from selfref.errors import ConfigError

#: The paper's agents, in its order: random, exponential averages with α ∈ {0.0, 0.1, 0.9}, and the
#: counts-aware least-squares agent.
PAPER_AGENTS: tuple[str, ...] = ("random", "ema-0.0", "ema-0.1", "ema-0.9", "lsq")
N_ARMS = 10
NOISE_STD = 10.0
EPSILON = 0.1
#: The paper does not state its horizon; 1000 pulls (100 per arm) is our choice (docs/bandit.md).
STEPS = 1000
RUNS = 10
AGENT_CHOICES = "random, mean, lsq, ema-<alpha> with 0 <= alpha <= 1 (e.g. ema-0.1)"
_EMA = re.compile(r"ema-(\d+(?:\.\d*)?|\.\d+)")


class CountsBandit:
    """The environment: `runs` independent copies of the K-armed bandit whose arms wear out."""

    def __init__(
        self,
        runs: int,
        n_arms: int = N_ARMS,
        noise_std: float = NOISE_STD,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.n_arms = n_arms
        self.noise_std = noise_std
        self.rng = rng if rng is not None else np.random.default_rng()
        self.counts = np.zeros((runs, n_arms), dtype=np.int64)

    def expected_rewards(self) -> np.ndarray:
        """Mean reward of every arm given the history so far, `(runs, n_arms)`."""
        return -self.counts.astype(float)

    def step(self, arms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pull `arms[i]` in run i; return (rewards, regrets), each `(runs,)`.

        The regret is the pseudo-regret `max_k μ_k − μ_{a}` = `n_a − min_k n_k`, with counts taken
        before the pull: the paper's `μ*(ν(Λ_t)) − X_t` with `X_t` replaced by its conditional mean,
        which has the same expectation and none of the reward noise.
        """
        rows = np.arange(len(arms))
        mean = self.expected_rewards()
        pulled = mean[rows, arms]
        regrets = mean.max(axis=1) - pulled
        rewards = pulled + self.noise_std * self.rng.standard_normal(len(arms))
        self.counts[rows, arms] += 1
        return rewards, regrets


class Agent(Protocol):
    """What the loop needs: choose one arm per run, then learn from what it paid."""

    def act(self, rng: np.random.Generator) -> np.ndarray: ...

    def update(self, arms: np.ndarray, rewards: np.ndarray) -> None: ...


def epsilon_greedy(values: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """Argmax per row with uniformly random tie-breaking, replaced by a uniform arm w.p. ε.

    Random tie-breaking matters here: estimates start equal, and the least-squares agent's
    predictions tie for every arm with the same count.
    """
    runs, n_arms = values.shape
    # Draw the same numbers every step, whatever is chosen, so a run's stream never shifts.
    tie_break = rng.random((runs, n_arms))
    explore = rng.random(runs) < epsilon
    uniform = rng.integers(n_arms, size=runs)
    is_best = values == values.max(axis=1, keepdims=True)
    greedy = np.where(is_best, tie_break, -1.0).argmax(axis=1)
    return np.where(explore, uniform, greedy)


class RandomAgent:
    """Uniformly random arms: the baseline every learner must beat."""

    def __init__(self, runs: int, n_arms: int = N_ARMS) -> None:
        self.runs, self.n_arms = runs, n_arms

    def act(self, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(self.n_arms, size=self.runs)

    def update(self, arms: np.ndarray, rewards: np.ndarray) -> None:
        pass


class ExponentialAverageAgent:
    """ε-greedy on `r̂ ← α r̂ + (1 − α) r` for the pulled arm (the paper's form: α weighs the *old*
    estimate). α = 0 keeps only the last reward; α = 1 never learns. Estimates start at 0."""

    def __init__(
        self, runs: int, n_arms: int = N_ARMS, alpha: float = 0.0, epsilon: float = EPSILON
    ) -> None:
        self.alpha, self.epsilon = alpha, epsilon
        self.estimates = np.zeros((runs, n_arms))

    def act(self, rng: np.random.Generator) -> np.ndarray:
        return epsilon_greedy(self.estimates, self.epsilon, rng)

    def update(self, arms: np.ndarray, rewards: np.ndarray) -> None:
        rows = np.arange(len(arms))
        old = self.estimates[rows, arms]
        self.estimates[rows, arms] = self.alpha * old + (1.0 - self.alpha) * rewards


class SampleAverageAgent:
    """ε-greedy on each arm's sample mean (step size 1/n). Not in the paper: it shows what the
    textbook reading of "α = 0" would give, for comparison with the paper's last-reward α = 0."""

    def __init__(self, runs: int, n_arms: int = N_ARMS, epsilon: float = EPSILON) -> None:
        self.epsilon = epsilon
        self.estimates = np.zeros((runs, n_arms))
        self.pulls = np.zeros((runs, n_arms), dtype=np.int64)

    def act(self, rng: np.random.Generator) -> np.ndarray:
        return epsilon_greedy(self.estimates, self.epsilon, rng)

    def update(self, arms: np.ndarray, rewards: np.ndarray) -> None:
        rows = np.arange(len(arms))
        self.pulls[rows, arms] += 1
        old = self.estimates[rows, arms]
        self.estimates[rows, arms] = old + (rewards - old) / self.pulls[rows, arms]


class CountRegressionAgent:
    """ε-greedy on `r̂^k = w n^k + b`, one (w, b) shared by all arms, least squares over every
    (count-at-pull, reward) pair seen, refitted before every decision.

    The agent keeps its own counts (its summary of its history, the paper's `Λ`): with them the
    reward is a stationary function and the fit only sharpens. Five running sums make the refit an
    exact O(1) least-squares solve. While every pull so far was at the same count the slope is not
    identified; the fit is then intercept-only (w = 0), so all arms tie and are chosen at random.
    """

    def __init__(self, runs: int, n_arms: int = N_ARMS, epsilon: float = EPSILON) -> None:
        self.epsilon = epsilon
        self.counts = np.zeros((runs, n_arms), dtype=np.int64)
        self._m = np.zeros(runs)  # number of pulls, Σn, Σn², Σr, Σnr
        self._sn, self._snn = np.zeros(runs), np.zeros(runs)
        self._sr, self._snr = np.zeros(runs), np.zeros(runs)

    def coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """The current least-squares (w, b), each `(runs,)`."""
        m = self._m
        spread = m * self._snn - self._sn**2  # m² · Var(n); exact, counts are integers
        identified = spread > 0
        safe = np.where(identified, spread, 1.0)
        w = np.where(identified, (m * self._snr - self._sn * self._sr) / safe, 0.0)
        b = np.where(m > 0, (self._sr - w * self._sn) / np.maximum(m, 1), 0.0)
        return w, b

    def act(self, rng: np.random.Generator) -> np.ndarray:
        w, b = self.coefficients()
        return epsilon_greedy(w[:, None] * self.counts + b[:, None], self.epsilon, rng)

    def update(self, arms: np.ndarray, rewards: np.ndarray) -> None:
        rows = np.arange(len(arms))
        n = self.counts[rows, arms].astype(float)
        self._m += 1
        self._sn += n
        self._snn += n * n
        self._sr += rewards
        self._snr += n * rewards
        self.counts[rows, arms] += 1


def make_agent(name: str, runs: int, n_arms: int = N_ARMS, epsilon: float = EPSILON) -> Agent:
    """Build an agent from its name (`random`, `mean`, `lsq`, `ema-<alpha>`)."""
    if name == "random":
        return RandomAgent(runs, n_arms)
    if name == "lsq":
        return CountRegressionAgent(runs, n_arms, epsilon)
    if name == "mean":
        return SampleAverageAgent(runs, n_arms, epsilon)
    match = _EMA.fullmatch(name)
    if match and float(match.group(1)) <= 1.0:
        return ExponentialAverageAgent(runs, n_arms, float(match.group(1)), epsilon)
    raise ConfigError(f"unknown bandit agent {name!r}; valid choices: {AGENT_CHOICES}")


def label(name: str) -> str:
    """Legend text for an agent name."""
    if name.startswith("ema-"):
        return f"ε-greedy, exp. average α={name[4:]}"
    return {
        "random": "random",
        "mean": "ε-greedy, sample average",
        "lsq": "ε-greedy, least squares on counts",
    }.get(name, name)


def _check(
    agents: Sequence[str],
    runs: int,
    steps: int,
    seed: int,
    n_arms: int,
    noise_std: float,
    epsilon: float,
) -> None:
    if seed < 0:
        raise ConfigError(f"seed must be >= 0, got {seed}")  # numpy's SeedSequence refuses it
    if runs < 1:
        raise ConfigError(f"runs must be >= 1, got {runs}")
    if steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    if n_arms < 1:
        raise ConfigError(f"arms must be >= 1, got {n_arms}")
    if not noise_std >= 0:
        raise ConfigError(f"noise_std must be >= 0, got {noise_std}")
    if not 0.0 <= epsilon <= 1.0:
        raise ConfigError(f"epsilon must be in [0, 1], got {epsilon}")
    if not agents:
        raise ConfigError(f"no bandit agents given; valid choices: {AGENT_CHOICES}")
    for name in agents:
        make_agent(name, 1, n_arms, epsilon)  # raises on an unknown name
    repeated = sorted({name for name in agents if list(agents).count(name) > 1})
    if repeated:
        raise ConfigError(f"bandit agent {repeated[0]!r} given more than once")


def simulate(
    agent: Agent,
    runs: int,
    steps: int,
    env_rng: np.random.Generator,
    agent_rng: np.random.Generator,
    n_arms: int = N_ARMS,
    noise_std: float = NOISE_STD,
) -> tuple[np.ndarray, np.ndarray]:
    """Play `steps` rounds in `runs` parallel bandits; return (arms, regrets), `(runs, steps)`."""
    env = CountsBandit(runs, n_arms, noise_std, env_rng)
    arms = np.zeros((runs, steps), dtype=np.int64)
    regrets = np.zeros((runs, steps))
    for t in range(steps):
        arms[:, t] = agent.act(agent_rng)
        rewards, regrets[:, t] = env.step(arms[:, t])
        agent.update(arms[:, t], rewards)
    return arms, regrets


def run(
    agents: Sequence[str] = PAPER_AGENTS,
    runs: int = RUNS,
    steps: int = STEPS,
    seed: int = 0,
    n_arms: int = N_ARMS,
    noise_std: float = NOISE_STD,
    epsilon: float = EPSILON,
) -> pd.DataFrame:
    """The experiment: one row per (agent, run, step) with the arm, its regret and the running sum.

    All agents see the same reward noise (common random numbers, so differences between agents are
    not noise draws), and each agent's own stream is keyed by its name, so adding or reordering
    agents never changes another agent's results.
    """
    _check(agents, runs, steps, seed, n_arms, noise_std, epsilon)
    frames = []
    for name in agents:
        env_rng = np.random.default_rng([seed, 0])
        agent_rng = np.random.default_rng([seed, 1, zlib.crc32(name.encode())])
        arms, regrets = simulate(
            make_agent(name, runs, n_arms, epsilon),
            runs,
            steps,
            env_rng,
            agent_rng,
            n_arms,
            noise_std,
        )
        frames.append(
            pd.DataFrame(
                {
                    "agent": name,
                    "run": np.repeat(np.arange(runs), steps),
                    "step": np.tile(np.arange(1, steps + 1), runs),
                    "arm": arms.ravel(),
                    "regret": regrets.ravel(),
                    "cumulative_regret": regrets.cumsum(axis=1).ravel(),
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


def summarize(results: pd.DataFrame) -> pd.DataFrame:
    """Mean and standard error over runs of the cumulative regret, per (agent, step)."""
    grouped = results.groupby(["agent", "step"], sort=False)["cumulative_regret"]
    summary = grouped.agg(["mean", "sem", "count"]).reset_index()
    return summary.rename(
        columns={"mean": "mean_cumulative_regret", "sem": "sem_cumulative_regret", "count": "runs"}
    )


def final_regret(summary: pd.DataFrame) -> pd.DataFrame:
    """The last step of each agent, lowest regret first."""
    last = summary[summary["step"] == summary["step"].max()]
    return last.sort_values("mean_cumulative_regret", kind="stable").reset_index(drop=True)


COLORS = {"random": "tab:gray", "lsq": "tab:purple", "mean": "tab:brown"}


def plot(summary: pd.DataFrame, path_stem: Path) -> list[Path]:
    """Mean ± standard error of cumulative regret per agent, to `<stem>.png` and `<stem>.pdf`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    others = iter(["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:olive", "tab:cyan"])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, group in summary.groupby("agent", sort=False):
        color = COLORS.get(str(name)) or next(others, None)
        mean = group["mean_cumulative_regret"].to_numpy()
        sem = group["sem_cumulative_regret"].fillna(0.0).to_numpy()
        steps = group["step"].to_numpy()
        ax.plot(steps, mean, color=color, label=label(str(name)))
        ax.fill_between(steps, mean - sem, mean + sem, color=color, alpha=0.25, linewidth=0)
    runs = int(summary["runs"].max())
    ax.set(
        xlabel="step",
        ylabel="cumulative regret",
        title=f"Counts bandit: mean ± s.e. over {runs} run{'s' * (runs > 1)}",
    )
    ax.grid(alpha=0.3)
    ax.legend(frameon=False)
    fig.tight_layout()
    paths = [path_stem.with_name(path_stem.name + suffix) for suffix in (".png", ".pdf")]
    for path in paths:
        fig.savefig(path, dpi=130)
    plt.close(fig)
    return paths


def write_results(summary: pd.DataFrame, out: Path) -> list[Path]:
    """`<out>.csv` (the per-step summary that is plotted), `<out>.png`, `<out>.pdf`."""
    out.parent.mkdir(parents=True, exist_ok=True)
    csv = out.with_name(out.name + ".csv")
    summary.to_csv(csv, index=False, float_format="%.8g")
    return [csv, *plot(summary, out)]


def format_table(final: pd.DataFrame) -> str:
    """The final-regret table printed by the command."""
    width = max(len("agent"), *(len(name) for name in final["agent"]))
    lines = [f"{'agent':<{width}}  final cumulative regret (mean ± s.e.)"]
    for row in final.itertuples():
        mean, sem = row.mean_cumulative_regret, row.sem_cumulative_regret
        lines.append(f"{row.agent:<{width}}  {mean:10.1f} ± {sem:.1f}")
    return "\n".join(lines)


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="selfref bandit",
        description="The paper's appendix counts bandit: cumulative regret of each agent.",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("results/bandit"),
        help="path stem: writes <out>.csv, <out>.png, <out>.pdf; an existing directory gets "
        "bandit.csv, … inside it (default %(default)s)",
    )
    parser.add_argument(
        "--runs", type=int, default=RUNS, help="independent runs (default %(default)s)"
    )
    parser.add_argument(
        "--steps", type=int, default=STEPS, help="pulls per run (default %(default)s)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed (default %(default)s)")
    parser.add_argument(
        "--agents",
        nargs="+",
        default=list(PAPER_AGENTS),
        help=f"agents to compare (default: the paper's; choices: {AGENT_CHOICES})",
    )
    parser.add_argument(
        "--arms", type=int, default=N_ARMS, help="number of arms (default %(default)s)"
    )
    parser.add_argument(
        "--noise-std",
        type=float,
        default=NOISE_STD,
        help="reward noise standard deviation (default %(default)s)",
    )
    parser.add_argument(
        "--epsilon",
        type=float,
        default=EPSILON,
        help="exploration rate of the ε-greedy agents (default %(default)s)",
    )
    return parser.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        results = run(
            args.agents, args.runs, args.steps, args.seed, args.arms, args.noise_std, args.epsilon
        )
    except ConfigError as exc:
        print(f"selfref: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    summary = summarize(results)
    stem = args.out / "bandit" if args.out.is_dir() else args.out
    paths = write_results(summary, stem)
    print(
        f"selfref bandit: {args.runs} runs × {args.steps} steps, {args.arms} arms, seed {args.seed}"
    )
    print(format_table(final_regret(summary)))
    print("wrote " + ", ".join(str(path) for path in paths))


if __name__ == "__main__":
    main()
