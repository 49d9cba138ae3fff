"""rliable aggregates, stratified-bootstrap intervals and performance profiles, per scope."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from selfref.envs import DOMAINS, TASKS, domain_of
from selfref.errors import ConfigError
from selfref.report.collect import collect
from selfref.report.model import (
    ALL_SCOPE,
    DEFAULT_REPS,
    EXPERT_SCORES,
    Aggregate,
    Group,
    Issue,
    Profile,
    Report,
    Result,
    TaskStat,
    frames_text,
    normalised,
    scope_name,
    score_of,
)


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


def _one_per_seed(found: list[Result], issues: list[Issue]) -> list[Result]:
    """One result per (group, task, seed): a second one is listed, not averaged in."""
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
    return results


def _coverage_issues(
    groups: list[Group],
    tasks: list[str],
    stats: dict[tuple[Group, str], TaskStat],
    labels: dict[Group, str],
) -> list[Issue]:
    """Missing tasks and thin cells, against what the other groups have."""
    issues = []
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
    return issues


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

    results = _one_per_seed(found, issues)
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
            "Pretraining budgets differ (" + ", ".join(frames_text(b) for b in budgets) + "): "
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

    issues += _coverage_issues(groups, tasks, stats, labels)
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
                        f"no seed has every task of {scope_name(scope)}: no aggregate there",
                    )
                )
                continue
            extra = tuple(sorted(set.union(*seed_sets) - set(common)))
            if extra:
                left_out.setdefault(extra, []).append(scope_name(scope))
            matrix = np.array(
                [[normalised(t, score_of(report.stats[(g, t)], s)) for t in tasks] for s in common],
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
