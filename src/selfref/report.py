"""`selfref report <dir>...`: finetune results → rliable aggregates, the paper's table, plots, HTML.

Every `result.json` under the given directories is one run (method × SR setting × task × seed).
Scores are normalised by URLB's expert scores and aggregated with rliable over (seeds × tasks)
matrices, overall and per domain; the per-task table (mean ± standard error of the raw score) is
the paper's numerical table. Anything missing or partial is listed, never silently dropped.
See docs/report.md for the choices made.
"""

from __future__ import annotations

import argparse
import base64
import csv
import html
import json
import math
import os
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from selfref.envs import DOMAINS, TASKS, domain_of
from selfref.errors import ConfigError, fail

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
_DOMAIN_TITLE = {
    "walker": "Walker",
    "quadruped": "Quadruped",
    "jaco": "Jaco Reach",
    "point_mass_maze": "Point Mass Maze",
}


def normalised(task: str, score: float) -> float | None:
    """Score / expert score; None where no expert score is published (point_mass_maze)."""
    expert = EXPERT_SCORES.get(task)
    return None if expert is None else score / expert


def _frames_text(frames: int) -> str:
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
            name += f" @{_frames_text(self.pretrain_frames)}"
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
MAX_SCORE = 1e6


def _parse_result(path: Path) -> Result:
    """One result.json → Result; ValueError with the reason when it is not a usable result."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"not valid JSON ({exc})") from None
    except RecursionError:
        raise ValueError("nested too deeply to be a result") from None
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")

    def need(key: str, kinds: type | tuple[type, ...]) -> Any:
        if key not in data:
            raise ValueError(f"no {key!r}")
        value = data[key]
        # bool is an int to Python, not to us: `"seed": true` is a broken file.
        if not isinstance(value, kinds) or (isinstance(value, bool) and kinds is not bool):
            raise ValueError(f"{key!r} is {value!r}")
        return value

    agent = need("agent", str)
    sr = need("sr", bool)
    sr_mode = data.get("sr_mode")
    if sr_mode is not None and not isinstance(sr_mode, str):
        raise ValueError(f"'sr_mode' is {sr_mode!r}")
    task = need("task", str)
    try:
        domain = domain_of(task)
    except ConfigError:
        raise ValueError(f"unknown task {task!r}") from None
    if "domain" in data and data["domain"] != domain:
        raise ValueError(f"domain {data['domain']!r} does not match task {task!r}")
    seed = need("seed", int)
    frames = need("pretrain_frames", int)
    score = need("score", (int, float))
    # An episode return: at most 1000 steps of rewards in [0, 1] in every URLB task. Far past
    # that is a broken file, and would overflow the statistics into "± inf".
    if not math.isfinite(score) or abs(score) > MAX_SCORE:
        raise ValueError(f"'score' is {score!r} (valid: a finite return within ±{MAX_SCORE:g})")
    group = Group(agent, sr, (sr_mode or "query") if sr else None, frames, variant_of(data))
    forgetting = data.get("forgetting")
    forgetting = forgetting if isinstance(forgetting, dict) else None
    return Result(path, group, task, seed, float(score), forgetting)


def _run_description(run_dir: Path) -> str:
    """What an unfinished run was meant to be, from its config.yaml where readable."""
    import yaml

    try:
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return ""
    if not isinstance(cfg, dict):
        return ""
    agent = cfg.get("agent")
    sr = cfg.get("sr")
    parts = [
        f"phase={cfg.get('phase')}",
        f"agent={agent.get('name') if isinstance(agent, dict) else agent}",
        f"sr={'on' if isinstance(sr, dict) and sr.get('enabled') else 'off'}",
    ]
    where = cfg.get("task") if cfg.get("phase") == "finetune" else cfg.get("domain")
    parts += [f"{'task' if cfg.get('phase') == 'finetune' else 'domain'}={where}"]
    parts += [f"seed={cfg.get('seed')}"]
    return " (" + " ".join(parts) + ")"


def collect(
    dirs: Sequence[Path], exclude: Path | None = None
) -> tuple[list[Result], list[Issue], int]:
    """Every result.json under `dirs` (parsed), the problems met, and the number of pretraining
    summaries seen (complete pretraining runs, which are not finetune results)."""
    results: list[Result] = []
    issues: list[Issue] = []
    seen: set[Path] = set()
    pretrain = 0
    skip = exclude.resolve() if exclude is not None else None
    for root in dirs:
        for dirpath, dirnames, filenames in os.walk(root):
            here = Path(dirpath)
            dirnames.sort()
            if skip is not None:
                dirnames[:] = [d for d in dirnames if (here / d).resolve() != skip]
            if here.resolve() in seen:
                dirnames.clear()  # an input directory inside another one
                continue
            seen.add(here.resolve())
            names = set(filenames)
            if "result.json" in names:
                try:
                    results.append(_parse_result(here / "result.json"))
                except ValueError as exc:
                    issues.append(Issue("unparseable", str(here / "result.json"), str(exc)))
            elif "summary.json" in names:
                pretrain += 1
            elif names & {"config.yaml", "train.csv"}:
                found = ", ".join(sorted(names & {"config.yaml", "train.csv", "eval.csv"}))
                issues.append(
                    Issue(
                        "unfinished",
                        str(here),
                        f"{found} but no result.json{_run_description(here)}",
                    )
                )
    results.sort(key=lambda r: str(r.path))
    return results, issues, pretrain


# ---------------------------------------------------------------------------------- statistics
def aggregate_metrics(scores: np.ndarray) -> np.ndarray:
    """IQM, optimality gap (γ = 1), mean, median of a (runs × tasks) matrix, in METRICS order;
    one function so that the four intervals come from the same bootstrap resamples."""
    from rliable import metrics

    return np.array(
        [
            metrics.aggregate_iqm(scores),
            metrics.aggregate_optimality_gap(scores, 1.0),
            metrics.aggregate_mean(scores),
            metrics.aggregate_median(scores),
        ]
    )


def _score_distribution(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """rliable's default profile (fraction of runs × tasks above τ), vectorised over τ: its own
    `np.vectorize` loop dominates the bootstrap time."""
    return (scores.reshape(-1, 1) > taus.reshape(1, -1)).mean(axis=0)


@contextmanager
def _global_numpy_seed(seed: int) -> Iterator[None]:
    """rliable 1.2's StratifiedBootstrap draws from numpy's global RNG (its `random_state` is
    not used for the resampling indices), so seed that, and leave the caller's state as it was."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def interval_estimates(scores: np.ndarray, reps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Point estimates and stratified-bootstrap 95% intervals of METRICS, seeded per call so a
    group's intervals do not depend on which other groups are in the report."""
    from rliable import library as rly

    with _global_numpy_seed(seed):
        point, interval = rly.get_interval_estimates({"x": scores}, aggregate_metrics, reps=reps)
    return np.asarray(point["x"]), np.asarray(interval["x"])


def performance_profile(
    scores: np.ndarray, taus: np.ndarray, reps: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Score-distribution performance profile with stratified-bootstrap 95% bands."""
    from rliable import library as rly

    with _global_numpy_seed(seed):
        profile, interval = rly.create_performance_profile(
            {"x": scores}, taus, custom_profile_func=_score_distribution, reps=reps
        )
    return np.asarray(profile["x"]), np.asarray(interval["x"])


def _seeds_text(seeds: Sequence[int]) -> str:
    return ", ".join(str(s) for s in sorted(seeds))


def _scope_name(scope: str) -> str:
    return "all normalised tasks" if scope == ALL_SCOPE else scope


def build_report(
    dirs: Sequence[Path], reps: int = DEFAULT_REPS, seed: int = 0, exclude: Path | None = None
) -> Report:
    """Collect, check and aggregate; raises ConfigError on input that yields no report."""
    dirs = [Path(d) for d in dirs]
    for d in dirs:
        if not d.exists():
            raise ConfigError(f"report directory {str(d)!r} does not exist")
        if not d.is_dir():
            raise ConfigError(f"report input {str(d)!r} is not a directory")
    if reps < 1:
        raise ConfigError(f"--reps must be at least 1, got {reps}")
    found, issues, pretrain = collect(dirs, exclude)
    if not found:
        where = ", ".join(repr(str(d)) for d in dirs)
        unreadable = sum(i.kind == "unparseable" for i in issues)
        extra = f" ({unreadable} unparseable)" if unreadable else ""
        raise ConfigError(f"no usable result.json under {where}{extra}")

    # One result per (group, task, seed): a second one is listed, not averaged in.
    results: list[Result] = []
    kept: dict[tuple[Group, str, int], Result] = {}
    for r in found:
        key = (r.group, r.task, r.seed)
        if key in kept:
            issues.append(
                Issue(
                    "duplicate",
                    str(r.path),
                    f"same method, task and seed as {kept[key].path}; left out (results written "
                    "before result.json recorded run_name share a method setting when they "
                    "differ only in SR settings other than the mode)",
                )
            )
            continue
        kept[key] = r
        results.append(r)

    groups = sorted({r.group for r in results}, key=lambda g: g.table_key)
    budgets = sorted({g.pretrain_frames for g in groups if g.pretrain_frames > 0})
    labels = {g: g.label(with_frames=len(budgets) > 1) for g in groups}
    order = {t: i for i, t in enumerate(t for d in DOMAINS for t in sorted(TASKS[d]))}
    tasks = sorted({r.task for r in results}, key=order.__getitem__)

    by_cell: dict[tuple[Group, str], list[Result]] = {}
    for r in results:
        by_cell.setdefault((r.group, r.task), []).append(r)
    stats = {
        key: TaskStat(key[0], key[1], tuple(r.seed for r in rs), tuple(r.score for r in rs))
        for key, rs in ((k, sorted(v, key=lambda r: r.seed)) for k, v in by_cell.items())
    }

    notes = [f"{len(results)} results, {len(groups)} method settings, {len(tasks)} tasks."]
    if len(budgets) > 1:
        notes.append(
            "Pretraining budgets differ (" + ", ".join(_frames_text(b) for b in budgets) + "): "
            "each budget is its own row, labelled @<frames>."
        )
    unnormalised = [t for t in tasks if t not in EXPERT_SCORES]
    if unnormalised:
        notes.append(
            "No published expert score for " + ", ".join(unnormalised) + ": shown un-normalised "
            "in the per-task table and left out of the normalised aggregates and profiles."
        )
    if pretrain:
        notes.append(f"Skipped {pretrain} pretraining run(s) (summary.json, not finetune results).")

    # Missing tasks and thin cells, against what the other groups have.
    for g in groups:
        missing = [t for t in tasks if (g, t) not in stats]
        if missing:
            issues.append(Issue("missing", labels[g], "no results on " + ", ".join(missing)))
    for t in tasks:
        have = [stats[(g, t)] for g in groups if (g, t) in stats]
        most = max(s.n for s in have)
        every = {sd for s in have for sd in s.seeds}
        for s in have:
            if s.n < most:
                lacking = sorted(every - set(s.seeds))
                issues.append(
                    Issue(
                        "partial",
                        f"{labels[s.group]} on {t}",
                        f"{s.n} seed(s) where other methods have up to {most}; "
                        f"missing seeds {_seeds_text(lacking)}",
                    )
                )

    report = Report(
        dirs=dirs,
        reps=reps,
        seed=seed,
        results=results,
        groups=groups,
        labels=labels,
        tasks=tasks,
        stats=stats,
        scopes=[],
        with_frames=len(budgets) > 1,
        issues=issues,
        notes=notes,
    )
    _aggregate(report)
    return report


def _aggregate(report: Report) -> None:
    """rliable over (common seeds × tasks) per group and scope: a matrix needs every run on
    every task, so seeds missing from some task of the scope are left out and listed."""
    normal = [t for t in report.tasks if t in EXPERT_SCORES]
    if not normal:
        return
    domains = [d for d in DOMAINS if any(domain_of(t) == d for t in normal)]
    report.scopes = [ALL_SCOPE, *domains] if len(domains) > 1 else domains
    top = max(normalised(s.task, v) or 0.0 for s in report.stats.values() for v in s.scores)
    taus = np.linspace(0.0, max(1.0, math.ceil(top * 10) / 10), 101)
    for g in report.groups:
        left_out: dict[tuple[int, ...], list[str]] = {}
        for scope in report.scopes:
            tasks = [
                t
                for t in normal
                if (g, t) in report.stats and (scope == ALL_SCOPE or domain_of(t) == scope)
            ]
            if not tasks:
                continue
            seed_sets = [set(report.stats[(g, t)].seeds) for t in tasks]
            common = sorted(set.intersection(*seed_sets))
            if not common:
                report.issues.append(
                    Issue(
                        "partial",
                        report.labels[g],
                        f"no seed has every task of {_scope_name(scope)}: no aggregate there",
                    )
                )
                continue
            extra = tuple(sorted(set.union(*seed_sets) - set(common)))
            if extra:
                left_out.setdefault(extra, []).append(_scope_name(scope))
            matrix = np.array(
                [
                    [normalised(t, _score_of(report.stats[(g, t)], s)) for t in tasks]
                    for s in common
                ],
                dtype=float,
            )
            point, interval = interval_estimates(matrix, report.reps, report.seed)
            report.aggregates.append(
                Aggregate(g, scope, tuple(tasks), tuple(common), point, interval)
            )
            profile, band = performance_profile(matrix, taus, report.reps, report.seed)
            report.profiles.append(Profile(g, scope, taus, profile, band))
        for extra, scopes in left_out.items():
            report.issues.append(
                Issue(
                    "partial",
                    report.labels[g],
                    f"seed(s) {_seeds_text(extra)} not on every task, left out of the aggregate "
                    f"over {', '.join(scopes)}",
                )
            )


def _score_of(stat: TaskStat, seed: int) -> float:
    return stat.scores[stat.seeds.index(seed)]


# ------------------------------------------------------------------------------------ tables
def _cell(stat: TaskStat | None, most: int) -> str:
    """The paper's `mean±se`, rounded as in its table; a thinner cell says how many seeds."""
    if stat is None:
        return "–"
    se = stat.se
    text = f"{stat.mean:.0f} ± {se:.0f}" if se is not None else f"{stat.mean:.0f}"
    return text if stat.n == most else f"{text} (n={stat.n})"


def _most_seeds(report: Report, task: str) -> int:
    return max((s.n for (_, t), s in report.stats.items() if t == task), default=0)


def score_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    """The per-task table: one row per method setting, one column per task."""
    header = ["Method", *report.tasks]
    most = {t: _most_seeds(report, t) for t in report.tasks}
    rows = [
        [report.labels[g], *(_cell(report.stats.get((g, t)), most[t]) for t in report.tasks)]
        for g in report.groups
    ]
    return header, rows


def _ordered_aggregates(report: Report) -> list[Aggregate]:
    scope_rank = {scope: i for i, scope in enumerate(report.scopes)}
    return sorted(report.aggregates, key=lambda a: (scope_rank[a.scope], a.group.table_key))


def aggregate_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    header = ["Scope", "Method", "Tasks", "Seeds", *METRICS]
    rows = []
    for a in _ordered_aggregates(report):
        rows.append(
            [
                _scope_name(a.scope),
                report.labels[a.group],
                str(len(a.tasks)),
                str(len(a.seeds)),
                *(
                    f"{a.point[i]:.3f} [{a.interval[0, i]:.3f}, {a.interval[1, i]:.3f}]"
                    for i in range(len(METRICS))
                ),
            ]
        )
    return header, rows


def _markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    return "\n".join([line(header), line(["---"] * len(header)), *(line(r) for r in rows)]) + "\n"


def _html_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


_TEX_ESCAPES = str.maketrans(
    {"&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#", "$": r"\$", "±": r"$\pm$", "–": "--"}
)


def _tex(text: str) -> str:
    return text.translate(_TEX_ESCAPES)


def _task_title(task: str) -> str:
    suffix = task[len(domain_of(task)) + 1 :]
    return suffix.removeprefix("reach_").replace("_", " ").title()


def scores_latex(report: Report) -> str:
    """The paper's Table (numerical results): domains as column groups, baselines then +SR."""
    domains = [d for d in DOMAINS if any(domain_of(t) == d for t in report.tasks)]
    spans = [[t for t in report.tasks if domain_of(t) == d] for d in domains]
    cols = "l|" + "|".join("l" * len(s) for s in spans)
    head = " & ".join(
        rf"\multicolumn{{{len(s)}}}{{c{'|' if i < len(spans) - 1 else ''}}}{{{_DOMAIN_TITLE[d]}}}"
        for i, (d, s) in enumerate(zip(domains, spans, strict=True))
    )
    _, rows = score_rows(report)
    lines = [
        f"\\begin{{tabular}}{{{cols}}}",
        r"\hline",
        f"Domain & {head} \\\\",
        "Task & " + " & ".join(_task_title(t) for t in report.tasks) + r" \\",
        r"\hline",
    ]
    previous_sr: bool | None = None
    for g, row in zip(report.groups, rows, strict=True):
        if previous_sr is not None and g.sr != previous_sr:
            lines.append(r"\hline")
        previous_sr = g.sr
        lines.append(" & ".join(_tex(c) for c in row) + r" \\")
    lines += [r"\hline", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def aggregates_latex(report: Report) -> str:
    header, rows = aggregate_rows(report)
    lines = [
        f"\\begin{{tabular}}{{ll{'r' * (len(header) - 2)}}}",
        r"\hline",
        " & ".join(header) + r" \\",
        r"\hline",
    ]
    previous = None
    for row in rows:
        if previous is not None and row[0] != previous:
            lines.append(r"\hline")
        previous = row[0]
        lines.append(" & ".join(_tex(c) for c in row) + r" \\")
    lines += [r"\hline", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(rows)


_GROUP_COLUMNS = ["method", "agent", "sr", "sr_mode", "pretrain_frames"]


def _group_fields(report: Report, g: Group) -> list[Any]:
    return [report.labels[g], g.agent, g.sr, g.sr_mode or "", g.pretrain_frames]


def _cells(report: Report) -> Iterator[tuple[tuple[Group, str], TaskStat]]:
    for g in report.groups:
        for t in report.tasks:
            if (g, t) in report.stats:
                yield (g, t), report.stats[(g, t)]


def _scores_csv(report: Report, path: Path) -> None:
    """Long format, full precision; normalised columns empty where no expert score exists."""
    rows = []
    for (g, t), s in _cells(report):
        expert, se = EXPERT_SCORES.get(t), s.se
        norm_mean = None if expert is None else s.mean / expert
        norm_se = None if expert is None or se is None else se / expert
        seeds = " ".join(map(str, s.seeds))
        rows.append(
            [*_group_fields(report, g), domain_of(t), t, s.n, seeds, s.mean]
            + [_blank(v) for v in (se, expert, norm_mean, norm_se)]
        )
    extra = ["domain", "task", "n", "seeds", "mean", "se", "expert"]
    _write_csv(path, [*_GROUP_COLUMNS, *extra, "normalised_mean", "normalised_se"], rows)


def _blank(value: float | None) -> float | str:
    return "" if value is None else float(value)


def _aggregates_csv(report: Report, path: Path) -> None:
    rows = [
        [
            a.scope,
            *_group_fields(report, a.group),
            len(a.tasks),
            len(a.seeds),
            name,
            float(a.point[i]),
            *a.interval[:, i].tolist(),
        ]
        for a in _ordered_aggregates(report)
        for i, name in enumerate(METRICS)
    ]
    extra = ["n_tasks", "n_seeds", "metric", "estimate", "ci_low", "ci_high"]
    _write_csv(path, ["scope", *_GROUP_COLUMNS, *extra], rows)


def _profiles_csv(report: Report, path: Path) -> None:
    rows = [
        [
            p.scope,
            report.labels[p.group],
            float(tau),
            float(p.profile[i]),
            *p.interval[:, i].tolist(),
        ]
        for p in report.profiles
        for i, tau in enumerate(p.taus)
    ]
    _write_csv(path, ["scope", "method", "tau", "fraction", "ci_low", "ci_high"], rows)


# ------------------------------------------------------------------------------------ plots
def _colours(report: Report) -> dict[Group, tuple[float, float, float, float]]:
    """tab20's pairs: one hue per method, light without SR and dark with it."""
    import matplotlib

    tab20 = matplotlib.colormaps["tab20"]
    bases = sorted({(g.agent, g.pretrain_frames) for g in report.groups})
    index = {b: i % 10 for i, b in enumerate(bases)}
    return {
        g: tab20(2 * index[(g.agent, g.pretrain_frames)] + (0 if g.sr else 1))
        for g in report.groups
    }


def _save(fig: Any, out: Path, stem: str) -> list[str]:
    fig.savefig(out / f"{stem}.png", dpi=120, bbox_inches="tight")
    fig.savefig(out / f"{stem}.pdf", bbox_inches="tight", metadata={"CreationDate": None})
    return [f"{stem}.png", f"{stem}.pdf"]


def _plot_aggregates(report: Report, out: Path, scope: str) -> list[str]:
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    # rliable draws the first algorithm at the bottom: reverse, so the figure reads top-down.
    chosen = sorted(
        (a for a in report.aggregates if a.scope == scope),
        key=lambda a: a.group.pair_key,
        reverse=True,
    )
    if not chosen:
        return []
    colours = _colours(report)
    names = [report.labels[a.group] for a in chosen]
    fig, _ = plot_utils.plot_interval_estimates(
        {report.labels[a.group]: a.point for a in chosen},
        {report.labels[a.group]: a.interval for a in chosen},
        metric_names=list(METRICS),
        algorithms=names,
        colors={report.labels[a.group]: colours[a.group] for a in chosen},
        xlabel=f"Expert-normalised score ({_scope_name(scope)})",
        xlabel_y_coordinate=-max(0.1, 1.5 / len(chosen)),  # ~0.55 in below the axes
    )
    files = _save(fig, out, f"aggregates_{scope}")
    plt.close(fig)
    return files


def _plot_profiles(report: Report, out: Path) -> list[str]:
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    if not report.profiles:
        return []
    colours = _colours(report)
    fig, axes = plt.subplots(
        1, len(report.scopes), figsize=(4.5 * len(report.scopes), 3.8), squeeze=False
    )
    for ax, scope in zip(axes[0], report.scopes, strict=True):
        chosen = sorted(
            (p for p in report.profiles if p.scope == scope), key=lambda p: p.group.pair_key
        )
        plot_utils.plot_performance_profiles(
            {report.labels[p.group]: p.profile for p in chosen},
            chosen[0].taus,
            performance_profile_cis={report.labels[p.group]: p.interval for p in chosen},
            ax=ax,
            colors={report.labels[p.group]: colours[p.group] for p in chosen},
            linestyles={report.labels[p.group]: "-" if p.group.sr else "--" for p in chosen},
            xlabel=r"Expert-normalised score $\tau$",
            ylabel=r"Fraction of runs with score $> \tau$" if scope == report.scopes[0] else "",
            labelsize="medium",
            ticklabelsize="medium",
        )
        ax.set_title(_scope_name(scope))
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(
        handles,
        names,
        loc="upper center",
        bbox_to_anchor=(0.5, 0.0),
        ncol=min(6, len(names)),
        frameon=False,
    )
    files = _save(fig, out, "profiles")
    plt.close(fig)
    return files


def _plot_tasks(report: Report, out: Path) -> list[str]:
    """Raw scores per task, each method's SR settings side by side, standard-error bars."""
    import matplotlib.pyplot as plt

    colours = _colours(report)
    bases = sorted({(g.agent, g.pretrain_frames) for g in report.groups})
    variants = sorted(
        {(g.sr, g.sr_mode) for g in report.groups},
        key=lambda v: (v[0], v[1] != "query", v[1] or ""),
    )
    hatches = ["", "", "//", "..", "xx", "\\\\"]
    width = 0.8 / len(variants)
    panel_width = 0.35 * len(bases) * len(variants) + 1.5
    ncols = max(1, min(4, len(report.tasks), int(20 // panel_width)))  # at most ~20 in wide
    nrows = math.ceil(len(report.tasks) / ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(panel_width * ncols, 3.0 * nrows), squeeze=False
    )
    base_names = [Group(a, False, None, f).label(report.with_frames) for a, f in bases]
    for ax, task in zip(axes.flat, report.tasks, strict=False):
        for j, (sr, mode) in enumerate(variants):
            for i, (agent, frames) in enumerate(bases):
                g = Group(agent, sr, mode, frames)
                s = report.stats.get((g, task))
                if s is None:
                    continue
                ax.bar(
                    i + (j - (len(variants) - 1) / 2) * width,
                    s.mean,
                    width,
                    yerr=s.se or 0.0,
                    color=colours[g],
                    hatch=hatches[j % len(hatches)],
                    edgecolor="k",
                    linewidth=0.4,
                    capsize=2,
                )
        ax.set_title(task, fontsize="medium")
        ax.set_xticks(range(len(bases)))
        ax.set_xticklabels(base_names, rotation=60, ha="right", fontsize="small")
        ax.spines[["top", "right"]].set_visible(False)
    for ax in axes.flat[len(report.tasks) :]:
        ax.set_visible(False)
    for ax in axes[:, 0]:
        ax.set_ylabel("score (episode return)")
    from matplotlib.patches import Patch

    legend = [
        Patch(
            facecolor="0.85" if not sr else "0.45",
            hatch=hatches[j % len(hatches)],
            edgecolor="k",
            label="no SR" if not sr else ("SR" if mode == "query" else f"SR-{mode}"),
        )
        for j, (sr, mode) in enumerate(variants)
    ]
    fig.legend(
        handles=legend,
        loc="upper center",
        bbox_to_anchor=(0.5, 1.0),
        ncol=len(legend),
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.4 / fig.get_figheight()))  # room for the legend
    files = _save(fig, out, "tasks")
    plt.close(fig)
    return files


# ------------------------------------------------------------------------------------ output
def check_out(out: Path) -> None:
    """Refuse an output directory that this command did not make (before any work is done)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a file, not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise ConfigError(
            f"--out {str(out)!r} exists and is not a selfref report directory "
            f"(no {MARKER}); choose another --out or empty it"
        )


def _prepare_out(out: Path) -> None:
    """Clear the files an earlier report wrote, so none of them outlives its data."""
    check_out(out)
    marker = out / MARKER
    if marker.is_file():
        for name in marker.read_text().split():
            target = out / name
            if target.parent == out and target.is_file():
                target.unlink()
        marker.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _issue_lines(report: Report) -> list[str]:
    rank = {k: i for i, k in enumerate(ISSUE_KINDS)}
    return [str(i) for i in sorted(report.issues, key=lambda i: rank[i.kind])]


def _embed(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}">'


_CSS = """body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:13px}
th,td{border:1px solid #ccc;padding:3px 6px;text-align:right}
th:first-child,td:first-child,td:nth-child(2){text-align:left}
img{max-width:100%;margin:1em 0}code{background:#f4f4f4}
.run{display:flex;gap:1em;align-items:center}.run img{max-width:420px}"""


def _mean_se(values: Sequence[float]) -> str:
    if not values:
        return "–"
    mean = float(np.mean(values))
    if len(values) < 2:
        return f"{mean:.3g}"
    return f"{mean:.3g} ± {float(np.std(values, ddof=1)) / math.sqrt(len(values)):.2g}"


def forgetting_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    """The paper's policy-change table from `forgetting=true` finetunes: per method setting and
    task, the mean KL from the pretrained policy over finetuning and the intrinsic return at
    `forgetting_step` over the mean pretraining one (mean ± standard error over seeds)."""
    cells: dict[tuple[Group, str], list[dict[str, Any]]] = {}
    for r in report.results:
        if r.forgetting is not None:
            cells.setdefault((r.group, r.task), []).append(r.forgetting)
    header = ["method", "task", "seeds", "KL from pretrained", "norm. intrinsic return"]
    rows = []
    for (g, task), fs in sorted(cells.items(), key=lambda kv: (kv[0][1], kv[0][0].pair_key)):
        kl = [f["kl_mean"] for f in fs if isinstance(f.get("kl_mean"), int | float)]
        norm = [
            f["intr_return_norm"] for f in fs if isinstance(f.get("intr_return_norm"), int | float)
        ]
        rows.append([report.labels[g], task, str(len(fs)), _mean_se(kl), _mean_se(norm)])
    return header, rows


def last_video(result: Result) -> Path | None:
    """The run's last evaluation video (`save_video`), if it saved any: the highest frame."""
    videos = [p for p in (result.path.parent / "eval_video").glob("*.mp4") if p.stem.isdigit()]
    return max(videos, key=lambda p: int(p.stem)) if videos else None


def _plot_run_curves(report: Report, out: Path) -> list[tuple[Result, str, str]]:
    """For each run with an evaluation video: its evaluation curve (eval.csv) as a small PNG and
    the video copied beside it. Returns (run, curve png, video) by file name."""
    import shutil

    import matplotlib.pyplot as plt

    made = []
    for r in sorted(report.results, key=lambda r: (r.task, report.labels[r.group], r.seed)):
        video = last_video(r)
        if video is None:
            continue
        # finetune/<task>/<run name>/pt<frames>/seed<n>: unique per run in a sweep's layout
        name = "run_" + "_".join(r.path.parent.parts[-4:])
        name = "".join(c if c.isalnum() or c in "_-" else "_" for c in name)
        frames, returns = [], []
        eval_csv = r.path.parent / "eval.csv"
        if eval_csv.is_file():
            with eval_csv.open(newline="") as f:
                for row in csv.DictReader(f):
                    frames.append(float(row["frame"]))
                    returns.append(float(row["episode_reward"]))
        fig, ax = plt.subplots(figsize=(4.0, 2.6))
        ax.plot(frames, returns, marker="o", markersize=3)
        ax.set_xlabel("finetuning frames")
        ax.set_ylabel("evaluation return")
        ax.set_title(f"{report.labels[r.group]}, {r.task}, seed {r.seed}", fontsize="small")
        ax.spines[["top", "right"]].set_visible(False)
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=100)
        plt.close(fig)
        shutil.copyfile(video, out / f"{name}.mp4")
        made.append((r, f"{name}.png", f"{name}.mp4"))
    return made


def write_report(report: Report, out: Path) -> Path:
    """All files of the report under `out`; returns the HTML page."""
    import matplotlib

    matplotlib.use("Agg")
    _prepare_out(out)
    files: list[str] = []

    score_header, score_table = score_rows(report)
    agg_header, agg_table = aggregate_rows(report)
    (out / "scores.md").write_text(_markdown_table(score_header, score_table))
    (out / "scores.tex").write_text(scores_latex(report))
    _scores_csv(report, out / "scores.csv")
    files += ["scores.md", "scores.tex", "scores.csv"]
    if report.aggregates:
        (out / "aggregates.md").write_text(_markdown_table(agg_header, agg_table))
        (out / "aggregates.tex").write_text(aggregates_latex(report))
        _aggregates_csv(report, out / "aggregates.csv")
        _profiles_csv(report, out / "profiles.csv")
        files += ["aggregates.md", "aggregates.tex", "aggregates.csv", "profiles.csv"]

    plots: list[tuple[str, str]] = []  # (title, png)
    for scope in report.scopes:
        made = _plot_aggregates(report, out, scope)
        files += made
        if made:
            plots.append((f"Aggregate metrics, {_scope_name(scope)} (95% bootstrap CIs)", made[0]))
    made = _plot_profiles(report, out)
    files += made
    if made:
        plots.append(("Performance profiles (95% bootstrap bands)", made[0]))
    made = _plot_tasks(report, out)
    files += made
    plots.append(("Per-task scores, SR vs no SR (mean ± standard error)", made[0]))

    runs_with_video = _plot_run_curves(report, out)
    files += [f for _, png, mp4 in runs_with_video for f in (png, mp4)]

    forget_header, forget_table = forgetting_rows(report)
    if forget_table:
        (out / "forgetting.md").write_text(_markdown_table(forget_header, forget_table))
        _write_csv(out / "forgetting.csv", forget_header, forget_table)
        files += ["forgetting.md", "forgetting.csv"]

    issues = _issue_lines(report)
    inputs = ", ".join(f"`{d}`" for d in report.dirs)
    method = (
        f"Expert-normalised scores; rliable stratified bootstrap, {report.reps} repetitions, "
        f"seed {report.seed}; optimality gap with γ = 1. Per-task table: mean ± standard error "
        "(sample std, ddof = 1, / √n) of the raw score over seeds."
    )

    md = ["# selfref report", "", f"Inputs: {inputs}", "", method, ""]
    md += [f"- {n}" for n in report.notes] + [""]
    md += ["## Missing or partial", ""]
    md += [f"- {line}" for line in issues] if issues else ["None."]
    md += ["", "## Aggregates", ""]
    md += [_markdown_table(agg_header, agg_table)] if agg_table else ["No normalised tasks.", ""]
    md += ["## Per-task scores", "", _markdown_table(score_header, score_table)]
    if forget_table:
        md += [
            "## Policy change during finetuning",
            "",
            _markdown_table(forget_header, forget_table),
        ]
    md += ["## Plots", ""]
    md += [f"![{title}]({png})\n" for title, png in plots]
    (out / "report.md").write_text("\n".join(md))
    files.append("report.md")

    page = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8"><title>selfref report</title>',
        f"<style>{_CSS}</style></head><body>",
        "<h1>selfref report</h1>",
        "<p>Inputs: "
        + ", ".join(f"<code>{html.escape(str(d))}</code>" for d in report.dirs)
        + "</p>",
        f"<p>{html.escape(method)}</p>",
        "<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in report.notes) + "</ul>",
        "<h2>Missing or partial</h2>",
        ("<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in issues) + "</ul>")
        if issues
        else "<p>None.</p>",
        "<h2>Aggregates</h2>",
        _html_table(agg_header, agg_table) if agg_table else "<p>No normalised tasks.</p>",
        "<h2>Per-task scores</h2>",
        _html_table(score_header, score_table),
    ]
    if forget_table:
        page += [
            "<h2>Policy change during finetuning</h2>",
            _html_table(forget_header, forget_table),
        ]
    page += ["<h2>Plots</h2>"]
    for title, png in plots:
        page += [f"<h3>{html.escape(title)}</h3>", _embed(out / png)]
    if runs_with_video:
        page.append("<h2>Runs: evaluation curve and last evaluation video</h2>")
        for r, png, mp4 in runs_with_video:
            frame = html.escape(last_video(r).stem)  # type: ignore[union-attr]
            page += [
                f"<h3>{html.escape(f'{report.labels[r.group]}, {r.task}, seed {r.seed}')}</h3>",
                '<div class="run">' + _embed(out / png),
                f'<video controls muted loop width="256" height="256" src="{html.escape(mp4)}">'
                f"</video><p>frame {frame}: <code>{html.escape(str(r.path.parent))}</code></p>"
                "</div>",
            ]
    page.append("</body></html>")
    (out / "report.html").write_text("\n".join(page) + "\n")
    files.append("report.html")
    (out / MARKER).write_text("\n".join(files) + "\n")
    return out / "report.html"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="selfref report",
        description="Aggregate finetune results (result.json files) into tables, plots and an "
        "HTML page: rliable IQM / optimality gap / mean / median with stratified-bootstrap "
        "95%% intervals, performance profiles, and the paper's per-task table.",
    )
    parser.add_argument("dirs", nargs="+", type=Path, help="directories searched for result.json")
    parser.add_argument(
        "--out", type=Path, default=None, help="output directory (default: <first dir>/report)"
    )
    parser.add_argument(
        "--reps",
        type=int,
        default=DEFAULT_REPS,
        help=f"bootstrap repetitions (default {DEFAULT_REPS}; the paper-level "
        "rliable setting is 50000)",
    )
    parser.add_argument("--seed", type=int, default=0, help="bootstrap RNG seed (default 0)")
    return parser


def main(argv: Sequence[str]) -> None:
    args = _parser().parse_args(list(argv))
    out: Path = args.out if args.out is not None else args.dirs[0] / "report"
    try:
        check_out(out)
        report = build_report(args.dirs, reps=args.reps, seed=args.seed, exclude=out)
        page = write_report(report, out)
    except ConfigError as exc:
        fail(str(exc))
        return
    for note in report.notes:
        print(note)
    issues = _issue_lines(report)
    if issues:
        print(f"Missing or partial ({len(issues)}):")
        for line in issues:
            print(f"  {line}")
    print(f"report: {page}  (also {out / 'report.md'})")


if __name__ == "__main__":
    main(sys.argv[1:])
