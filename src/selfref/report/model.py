"""The report's data model: runs, groups, per-task statistics, aggregates, expert scores."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from selfref.envs import domain_of

#: DDPG from scratch, 2M frames, states (published by a URLB author in the URLB issue tracker).
EXPERT_SCORES: dict[str, float] = {
    "walker_stand": 984.0,
    "walker_walk": 971.0,
    "walker_run": 796.0,
    "walker_flip": 799.0,
    "quadruped_walk": 866.0,
    "quadruped_run": 888.0,
    "quadruped_stand": 920.0,
    "quadruped_jump": 888.0,
    "jaco_reach_top_left": 191.0,
    "jaco_reach_top_right": 223.0,
    "jaco_reach_bottom_left": 193.0,
    "jaco_reach_bottom_right": 203.0,
}

METRICS: tuple[str, ...] = ("IQM", "Optimality gap", "Mean", "Median")
ALL_SCOPE = "all"
DEFAULT_REPS = 2000
DEFAULT_HIDDEN = 256  # the paper's network size: other sizes are labelled as variants
MARKER = ".selfref-report"  # lists the files a report wrote, so a rerun may replace them
ISSUE_KINDS: tuple[str, ...] = ("unparseable", "unfinished", "duplicate", "missing", "partial")

_DISPLAY = {"disagreement": "Disagreement", "proto": "Proto"}
DOMAIN_TITLE = {
    "walker": "Walker",
    "quadruped": "Quadruped",
    "jaco": "Jaco Reach",
    "point_mass_maze": "Point Mass Maze",
}


def normalised(task: str, score: float) -> float | None:
    """Score / expert score; None where no expert score is published (point_mass_maze)."""
    expert = EXPERT_SCORES.get(task)
    return None if expert is None else score / expert


def frames_text(frames: int) -> str:
    if frames % 1_000_000 == 0 and frames:
        return f"{frames // 1_000_000}M"
    if frames % 1000 == 0 and frames:
        return f"{frames // 1000}k"
    return str(frames)


# ------------------------------------------------------------------------------------ records
@dataclass(frozen=True)
class Group:
    """One method setting: what the paper's table has a row for."""

    agent: str
    sr: bool
    sr_mode: str | None
    pretrain_frames: int
    #: Settings beyond the mode that change results (`sr.k` 5 → "k5", hidden 1024 →
    #: "hidden1024"), from the run name and network size a result.json records; "" = defaults.
    variant: str = ""

    @property
    def table_key(self) -> tuple[bool, bool, str, str, str, int]:
        """Baselines first, then SR (default mode first), as in the paper's table."""
        return (
            self.sr,
            self.sr_mode != "query",
            self.sr_mode or "",
            self.variant,
            self.agent,
            self.pretrain_frames,
        )

    @property
    def pair_key(self) -> tuple[str, int, str, bool, bool, str]:
        """Each method's SR settings next to each other, for plots."""
        return (
            self.agent,
            self.pretrain_frames,
            self.variant,
            self.sr,
            self.sr_mode != "query",
            self.sr_mode or "",
        )

    def label(self, with_frames: bool) -> str:
        name = _DISPLAY.get(self.agent, self.agent.upper())
        if self.sr:
            name += "+SR" if self.sr_mode in (None, "query") else f"+SR-{self.sr_mode}"
        if self.variant:
            name += f" ({self.variant})"
        if with_frames and self.pretrain_frames > 0:
            name += f" @{frames_text(self.pretrain_frames)}"
        return name


def variant_of(data: dict[str, Any]) -> str:
    """The settings a result.json's run name carries beyond agent and mode (its SR tag,
    `_sr[-mode][-<key><value>…]`), plus a non-default network size."""
    parts: list[str] = []
    agent, name = data.get("agent"), data.get("run_name")
    if isinstance(name, str) and isinstance(agent, str) and name.startswith(agent + "_sr"):
        parts = [p for p in name[len(agent) + 3 :].split("-") if p]
        if parts and parts[0] == data.get("sr_mode"):
            parts = parts[1:]
    hidden = data.get("hidden_dim")
    if isinstance(hidden, int) and hidden != DEFAULT_HIDDEN:
        parts.append(f"hidden{hidden}")
    return "-".join(parts)


@dataclass(frozen=True)
class Result:
    path: Path
    group: Group
    task: str
    seed: int
    score: float
    #: The forgetting measures of a `forgetting=true` finetune (selfref.train.forgetting).
    forgetting: dict[str, Any] | None = None

    @property
    def domain(self) -> str:
        return domain_of(self.task)


@dataclass(frozen=True)
class Issue:
    """A missing or partial input: listed in the report and on stdout."""

    kind: str  # one of ISSUE_KINDS
    subject: str
    detail: str

    def __str__(self) -> str:
        return f"[{self.kind}] {self.subject}: {self.detail}"


@dataclass(frozen=True)
class TaskStat:
    group: Group
    task: str
    seeds: tuple[int, ...]
    scores: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.scores)

    @property
    def mean(self) -> float:
        return float(np.mean(self.scores))

    @property
    def se(self) -> float | None:
        """Sample std (ddof=1) / √n, the paper's error bars; undefined for one seed."""
        if self.n < 2:
            return None
        return float(np.std(self.scores, ddof=1) / math.sqrt(self.n))


@dataclass(frozen=True)
class Aggregate:
    group: Group
    scope: str
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    point: np.ndarray  # (len(METRICS),)
    interval: np.ndarray  # (2, len(METRICS)): lower, upper


@dataclass(frozen=True)
class Profile:
    group: Group
    scope: str
    taus: np.ndarray
    profile: np.ndarray
    interval: np.ndarray  # (2, len(taus))


@dataclass
class Report:
    dirs: list[Path]
    reps: int
    seed: int
    results: list[Result]
    groups: list[Group]
    labels: dict[Group, str]
    tasks: list[str]
    stats: dict[tuple[Group, str], TaskStat]
    scopes: list[str]
    with_frames: bool = False  # labels carry the pretraining budget (several in the inputs)
    aggregates: list[Aggregate] = field(default_factory=list)
    profiles: list[Profile] = field(default_factory=list)
    issues: list[Issue] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------- collecting
#: Larger returns than any episode can earn (1000 steps, rewards in [0, 1]) by a wide margin.


def scope_name(scope: str) -> str:
    return "all normalised tasks" if scope == ALL_SCOPE else scope


def score_of(stat: TaskStat, seed: int) -> float:
    return stat.scores[stat.seeds.index(seed)]
