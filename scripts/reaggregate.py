"""Re-aggregate finetuning results without selfref: the check that `selfref report`'s numbers are
what plain rliable gives on the same result.json files (issue 13: "the committed per-run results
are re-aggregated independently; the CIs must match").

    python scripts/reaggregate.py results/efficiency_quadruped/runs [--reps 2000] [--seed 0]

Reads every result.json under the directory with json alone, groups the runs by (agent, SR,
pretraining frames), and per group builds the (seeds × tasks) matrix of scores over URLB's expert
returns (written out below from URLB's published table, not imported), rows in seed order and
tasks in `selfref report`'s order (domains walker, quadruped, jaco; tasks by name). Then IQM,
optimality gap (γ = 1), mean and median with 95% stratified-bootstrap intervals from rliable,
seeding numpy's global RNG before each group as the report does (rliable 1.2 resamples from it).
Only seeds that have every task of the group count, as in the report. With `forgetting=true`
runs it also prints the policy-change pair per group: mean KL over finetuning and the
normalised intrinsic return, mean ± standard error over all the group's runs pooled.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

#: URLB's expert returns (DDPG from scratch, 2M frames, states), from URLB's issue tracker.
EXPERT = {
    "walker_stand": 984,
    "walker_walk": 971,
    "walker_run": 796,
    "walker_flip": 799,
    "quadruped_walk": 866,
    "quadruped_run": 888,
    "quadruped_stand": 920,
    "quadruped_jump": 888,
    "jaco_reach_top_left": 191,
    "jaco_reach_top_right": 223,
    "jaco_reach_bottom_left": 193,
    "jaco_reach_bottom_right": 203,
}
DOMAIN_ORDER = ("walker", "quadruped", "jaco")
METRICS = ("IQM", "Optimality gap", "Mean", "Median")


Key = tuple[str, bool, int, str]  # agent, SR, pretraining frames, the run's other settings


def load(root: Path) -> dict[Key, list[dict[str, Any]]]:
    """result.json files with an expert score, by (agent, sr, pretraining frames, setting): the
    setting is the run name (SR's mode and settings) and network size, so that variants (the
    ablation grids') stay apart, as in the report. A second result of one (group, seed, task)
    is left out, with a line on stderr."""
    groups: dict[Key, list[dict[str, Any]]] = defaultdict(list)
    seen: set[tuple[Key, int, str]] = set()
    for path in sorted(root.rglob("result.json")):
        data = json.loads(path.read_text())
        if data.get("task") not in EXPERT:
            continue
        setting = (
            f"{data.get('run_name') or ''}/{data.get('sr_mode') or ''}/{data.get('hidden_dim')}"
        )
        key = (data["agent"], bool(data["sr"]), int(data["pretrain_frames"]), setting)
        if (key, data["seed"], data["task"]) in seen:
            print(f"reaggregate: {path}: a second result of its setting, seed and task; left out",
                  file=sys.stderr)  # fmt: skip
            continue
        seen.add((key, data["seed"], data["task"]))
        groups[key].append(data)
    return groups


def task_order(task: str) -> tuple[int, str]:
    return DOMAIN_ORDER.index(task.split("_")[0]), task


def matrix(runs: list[dict[str, Any]]) -> tuple[np.ndarray, list[int], list[str]]:
    """(seeds × tasks) expert-normalised scores over the seeds that have every task."""
    tasks = sorted({r["task"] for r in runs}, key=task_order)
    score = {(r["seed"], r["task"]): r["score"] / EXPERT[r["task"]] for r in runs}
    seeds = sorted(s for s in {r["seed"] for r in runs} if all((s, t) in score for t in tasks))
    return np.array([[score[(s, t)] for t in tasks] for s in seeds], float), seeds, tasks


def intervals(scores: np.ndarray, reps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points (4,) and 95% intervals (2, 4) in METRICS order."""
    from rliable import library, metrics

    def aggregate(x: np.ndarray) -> np.ndarray:
        return np.array(
            [
                metrics.aggregate_iqm(x),
                metrics.aggregate_optimality_gap(x, 1.0),
                metrics.aggregate_mean(x),
                metrics.aggregate_median(x),
            ]
        )

    np.random.seed(seed)
    point, interval = library.get_interval_estimates({"x": scores}, aggregate, reps=reps)
    return point["x"], interval["x"]


def mean_se(values: list[float]) -> str:
    """Mean ± standard error (sample std, ddof 1, over √n); "–" for no value."""
    if not values:
        return "–"
    n = len(values)
    mean = sum(values) / n
    if n == 1:
        return f"{mean:.3g}"
    se = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1) / n)
    return f"{mean:.3g} ± {se:.2g}"


def label(key: Key, keys: list[Key]) -> str:
    """agent [+ SR] @ frames, with the setting where other settings share those."""
    agent, sr, frames, setting = key
    shared = sum(k[:3] == key[:3] for k in keys) > 1
    return f"{agent}{' + SR' if sr else ''} @ {frames // 1000}k{f' ({setting})' if shared else ''}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path)
    parser.add_argument("--reps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    groups = load(args.root)
    if not groups:
        print(f"reaggregate: no result.json with an expert score in {args.root}", file=sys.stderr)
        return 1
    print("| group | runs | " + " | ".join(METRICS) + " |")
    print("|---|---|" + "---|" * len(METRICS))
    for key in sorted(groups):
        scores, seeds, _ = matrix(groups[key])
        if not seeds:
            print(f"| {label(key, list(groups))} | 0 | no seed has every task |")
            continue
        point, interval = intervals(scores, args.reps, args.seed)
        cells = [f"{p:.3f} [{lo:.3f}, {hi:.3f}]"
                 for p, lo, hi in zip(point, *interval, strict=True)]  # fmt: skip
        print(f"| {label(key, list(groups))} | {scores.size} | " + " | ".join(cells) + " |")
    rows = []
    for key in sorted(groups):
        pairs = [r["forgetting"] for r in groups[key] if isinstance(r.get("forgetting"), dict)]
        kl = [p["kl_mean"] for p in pairs if p.get("kl_mean") is not None]
        ret = [p["intr_return_norm"] for p in pairs if p.get("intr_return_norm") is not None]
        if kl or ret:
            rows.append(
                f"| {label(key, list(groups))} | {len(pairs)} | {mean_se(kl)} | {mean_se(ret)} |"
            )
    if rows:
        print("\n| group | runs | mean KL | intrinsic return / pretraining |\n|---|---|---|---|")
        print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
