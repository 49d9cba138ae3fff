"""Issue 13's verdicts, by the rules docs/results.md fixed on 2026-12-20 before any finetuning
result existed, applied mechanically so that nobody chooses them after seeing the numbers.

    python scripts/efficiency_verdicts.py results/efficiency_quadruped/runs \
        --normaliser results/efficiency_quadruped/snapshot_normaliser.csv \
        --out results/efficiency_quadruped/verdicts.md

The IQMs and their 95% stratified-bootstrap intervals are `selfref report`'s (the same
`build_report` over the same result.json files, `--reps 2000 --seed 0` by default), so they are
the report's numbers to the last digit. The policy-change measures are pooled over every run of
an arm (4 tasks × 3 seeds), mean ± standard error, as the report's `all (4 tasks)` row:

- 1a  at 100k, RND + SR's IQM above RND's: reproduced if higher with disjoint intervals,
      inconclusive if higher with overlapping ones, not reproduced if equal or lower.
- 1b  at 0k, no significant gain from SR: not reproduced only if DDPG + SR's interval lies wholly
      above DDPG's.
- 2a  lower mean KL with SR (2a′: the KL up to the 10k probe), 2b more of the intrinsic return
      kept at 10k (2b′: over the snapshot normaliser): the difference in the claimed direction
      against 2·√(SE₁² + SE₂²): beyond it reproduced, within it inconclusive, beyond it the other
      way not reproduced.

An arm without all of its 12 runs (every task at seeds 0, 1 and 2; the IQM counts only seeds
that have every task, as the report does) gets the numbers and "pending": no verdict on part of
a grid. Runs of other settings (an SR mode, k, D or network-size ablation, another budget) are
left out as the report keeps them apart.
Beside the verdicts: whether the paper's IQM (0.83) lies in our RND + SR interval, and the
per-task policy-change table next to the paper's, our KL both as the sum over the 12 action
dimensions and per dimension, since the paper does not say which it gives.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from selfref.errors import ConfigError
from selfref.report import METRICS, Group, Report, build_report
from selfref.report.model import DEFAULT_REPS, variant_of

RUNS_PER_ARM = 12  # 4 tasks × 3 seeds
ACTION_DIM = 12  # quadruped
TASKS = ("quadruped_walk", "quadruped_run", "quadruped_stand", "quadruped_jump")
#: (agent, SR, pretraining frames) of each arm.
ARMS = {
    "RND": ("rnd", False, 100_000),
    "RND + SR": ("rnd", True, 100_000),
    "DDPG": ("ddpg", False, 0),
    "DDPG + SR": ("ddpg", True, 0),
}
PAPER_IQM_SR_100K = 0.83
#: The paper's Table "Policy change during finetuning": (KL, normalised intrinsic return).
PAPER_TABLE = {
    "RND": {
        "quadruped_walk": (18.9, 0.46),
        "quadruped_jump": (17.5, 0.55),
        "quadruped_run": (18.9, 0.59),
        "quadruped_stand": (18.3, 0.74),
    },
    "RND + SR": {
        "quadruped_walk": (16.9, 0.59),
        "quadruped_jump": (17.1, 0.66),
        "quadruped_run": (15.9, 0.64),
        "quadruped_stand": (18.3, 0.68),
    },
}
REPRODUCED, INCONCLUSIVE, NOT_REPRODUCED = "reproduced", "inconclusive at 3 seeds", "not reproduced"


Cover = frozenset[tuple[str, int]]  # the (task, seed) runs a figure is made of
#: What each arm must have before it gets a verdict: every task with seeds 0, 1, 2.
FULL: Cover = frozenset((task, seed) for task in TASKS for seed in range(3))


@dataclass(frozen=True)
class Interval:
    estimate: float
    low: float
    high: float
    cover: Cover

    @property
    def runs(self) -> int:
        return len(self.cover)

    def __str__(self) -> str:
        return f"{self.estimate:.3f} [{self.low:.3f}, {self.high:.3f}] ({_runs(self.runs)})"


@dataclass(frozen=True)
class MeanSE:
    mean: float
    se: float
    cover: Cover

    @property
    def runs(self) -> int:
        return len(self.cover)

    def __str__(self) -> str:
        return f"{self.mean:.4g} ± {self.se:.2g} ({_runs(self.runs)})"


def _runs(n: int) -> str:
    return f"{n} run" if n == 1 else f"{n} runs"


def mean_se(values: dict[tuple[str, int], float]) -> MeanSE | None:
    """Mean ± standard error (ddof 1) over runs (task, seed) → value, as the report's
    policy-change table."""
    if not values:
        return None
    v = list(values.values())
    se = float(np.std(v, ddof=1)) / math.sqrt(len(v)) if len(v) > 1 else math.nan
    return MeanSE(float(np.mean(v)), se, frozenset(values))


def verdict_1a(rnd: Interval, sr: Interval) -> str:
    if sr.estimate <= rnd.estimate:
        return NOT_REPRODUCED
    return REPRODUCED if sr.low > rnd.high else INCONCLUSIVE


def verdict_1b(ddpg: Interval, sr: Interval) -> str:
    return NOT_REPRODUCED if sr.low > ddpg.high else REPRODUCED


def verdict_difference(claimed: float, first: MeanSE, second: MeanSE) -> tuple[float, str]:
    """`claimed`, the difference in the direction the paper claims, against 2·√(SE₁² + SE₂²):
    (the threshold, the verdict)."""
    threshold = 2.0 * math.sqrt(first.se**2 + second.se**2)
    if claimed > threshold:
        return threshold, REPRODUCED
    if claimed < -threshold:
        return threshold, NOT_REPRODUCED
    return threshold, INCONCLUSIVE


def _is_arm(group: Group, arm: str) -> bool:
    """The arm's default settings only: no SR-mode, k/D/window or network-size ablation."""
    agent, sr, frames = ARMS[arm]
    default_mode = group.sr_mode in (None, "query")
    return (group.agent, group.sr, group.pretrain_frames) == (agent, sr, frames) and (
        default_mode and group.variant == ""
    )


def iqm(report: Report, arm: str) -> Interval | None:
    """The arm's IQM over quadruped, as the report's aggregates give it."""
    i = METRICS.index("IQM")
    for a in report.aggregates:
        if a.scope == "quadruped" and _is_arm(a.group, arm):
            cover = frozenset((t, s) for t in a.tasks for s in a.seeds)
            return Interval(
                float(a.point[i]), float(a.interval[0, i]), float(a.interval[1, i]), cover
            )
    return None


def forgetting(report: Report, arm: str, key: str, task: str | None = None) -> MeanSE | None:
    """A policy-change measure of the arm's `forgetting=true` runs, pooled (or one task's)."""
    values = {
        (r.task, r.seed): float(r.forgetting[key])
        for r in report.results  # one per (setting, task, seed): the report leaves out repeats
        if _is_arm(r.group, arm)
        and r.forgetting is not None
        and isinstance(r.forgetting.get(key), int | float)
        and (task is None or r.task == task)
    }
    return mean_se(values)


def normaliser_rows(path: Path, arm: str) -> Iterator[dict[str, str]]:
    """scripts/snapshot_normaliser.py's CSV rows of the arm's finished runs (its default
    settings, told apart from ablations as the report does)."""
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if not row.get("intr_return_norm_snapshot"):
                continue  # unfinished
            data = {
                "agent": row["agent"],
                "run_name": row.get("run_name") or None,
                "sr_mode": row.get("sr_mode") or None,
                "hidden_dim": int(row["hidden_dim"]) if row.get("hidden_dim") else None,
            }
            sr = row["sr"] == "True"
            mode = (data["sr_mode"] or "query") if sr else None
            group = Group(row["agent"], sr, mode, int(row["pretrain_frames"]), variant_of(data))
            if _is_arm(group, arm):
                yield row


def snapshot_normalised(path: Path, arm: str) -> MeanSE | None:
    """2b′: the arm's 10k intrinsic return over the snapshot normaliser, pooled.
    ValueError on two rows for one run."""
    values: dict[tuple[str, int], float] = {}
    for row in normaliser_rows(path, arm):
        key = (row["task"], int(row["seed"]))
        if key in values:
            raise ValueError(f"{path}: two rows for {arm} on {key[0]} seed {key[1]}")
        values[key] = float(row["intr_return_norm_snapshot"])
    return mean_se(values)


def _pending(arms: tuple[str, str], *parts: Interval | MeanSE | None) -> str | None:
    """Why no verdict is given yet, or None when both arms have every task at seeds 0–2."""
    covers = [p.cover if p is not None else frozenset() for p in parts]
    if all(c >= FULL for c in covers):
        return None
    have = ", ".join(f"{arm} {len(FULL & c)}" for arm, c in zip(arms, covers, strict=True))
    return f"pending ({have} of {RUNS_PER_ARM} runs)"


def _cell(x: Interval | MeanSE | None) -> str:
    return "–" if x is None else str(x)


def claim_rows(report: Report, normaliser: Path | None) -> tuple[list[list[str]], dict[str, str]]:
    """The claims table's rows and each claim's verdict."""
    rows: list[list[str]] = []
    verdicts: dict[str, str] = {}

    def add(claim: str, measure: str, first: Interval | MeanSE | None,
            second: Interval | MeanSE | None, test: str, verdict: str) -> None:  # fmt: skip
        verdicts[claim] = verdict
        rows.append([claim, measure, _cell(first), _cell(second), test, verdict])

    for claim, (base, arm), check in (
        ("1a", ("RND", "RND + SR"), verdict_1a),
        ("1b", ("DDPG", "DDPG + SR"), verdict_1b),
    ):
        a, b = iqm(report, base), iqm(report, arm)
        frames = "100k" if claim == "1a" else "0k"
        measure = f"IQM at {frames} pretraining frames, 95% CI"
        pending = _pending((base, arm), a, b)
        if pending or a is None or b is None:
            add(claim, measure, a, b, "–", pending or "pending")
            continue
        test = f"{arm}'s IQM {'higher' if b.estimate > a.estimate else 'not higher'}; "
        test += f"its interval {'wholly above' if b.low > a.high else 'not wholly above'}"
        if claim == "1b":
            test += " (a weak rule at 12 runs: the intervals are wide)"
        add(claim, measure, a, b, test, check(a, b))

    measures = [
        ("2a", "mean KL from the pretrained policy over finetuning", "kl_mean", -1.0),
        ("2a′", "mean KL up to the probe step (10k)", "kl_mean_to_probe", -1.0),
        ("2b", "intrinsic return at 10k over the pretraining mean", "intr_return_norm", 1.0),
    ]
    for claim, measure, key, sign in measures:
        a, b = forgetting(report, "RND", key), forgetting(report, "RND + SR", key)
        _difference_row(add, claim, measure, a, b, sign)
    if normaliser is not None:
        a, b = snapshot_normalised(normaliser, "RND"), snapshot_normalised(normaliser, "RND + SR")
        measure = "intrinsic return at 10k over the snapshot normaliser"
        _difference_row(add, "2b′", measure, a, b, 1.0)
    return rows, verdicts


def _difference_row(
    add: Callable[..., None],
    claim: str,
    measure: str,
    a: MeanSE | None,
    b: MeanSE | None,
    sign: float,
) -> None:
    """A 2-SE row: `sign` −1 where SR is claimed lower (KL), +1 where higher (return)."""
    pending = _pending(("RND", "RND + SR"), a, b)
    if pending or a is None or b is None:
        add(claim, measure, a, b, "–", pending or "pending")
        return
    claimed = sign * (b.mean - a.mean)
    threshold, verdict = verdict_difference(claimed, a, b)
    direction = "RND − RND + SR" if sign < 0 else "RND + SR − RND"
    add(claim, measure, a, b, f"{direction} = {claimed:.3g}; 2·SE = {threshold:.3g}", verdict)


def per_task_rows(report: Report) -> list[list[str]]:
    """Ours next to the paper's table, per task: KL (sum; ÷ 12) and normalised return."""
    rows = []
    for task in (*TASKS, None):
        row = [task or "all"]
        for arm in ("RND", "RND + SR"):
            kl = forgetting(report, arm, "kl_mean", task)
            norm = forgetting(report, arm, "intr_return_norm", task)
            kl_text = (
                "–" if kl is None else f"{kl.mean:.1f} ({kl.mean / ACTION_DIM:.1f}) [{kl.runs}]"
            )
            norm_text = "–" if norm is None else f"{norm.mean:.2f} [{norm.runs}]"
            ours = f"{kl_text} / {norm_text}"
            paper = PAPER_TABLE[arm].get(task) if task else None
            row += [ours, "–" if paper is None else f"{paper[0]} / {paper[1]}"]
        rows.append(row)
    return rows


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def render(report: Report, normaliser: Path | None) -> str:
    rows, verdicts = claim_rows(report, normaliser)
    out = [
        "# Issue 13: verdicts by the rules fixed before any result (docs/results.md)",
        "",
        f"From {len(report.results)} finetuning results under "
        + ", ".join(f"`{d}`" for d in report.dirs)
        + f" (intervals: `selfref report`'s, {report.reps} bootstrap samples, seed {report.seed})"
        + (f" and `{normaliser}`." if normaliser is not None else "."),
        "",
        *_table(["claim", "measure", "baseline", "with SR", "test", "verdict"], rows),
        "",
    ]
    for primary, secondary in (("2a", "2a′"), ("2b", "2b′")):
        p, s = verdicts.get(primary), verdicts.get(secondary)
        if p and s and not p.startswith("pending") and not s.startswith("pending") and p != s:
            out.append(
                f"- The secondary {secondary} ({s}) differs from its primary {primary} ({p})."
            )
    sr = iqm(report, "RND + SR")
    if sr is not None:
        inside = sr.low <= PAPER_IQM_SR_100K <= sr.high
        out.append(
            f"- The paper's IQM for RND + SR at 100k, {PAPER_IQM_SR_100K}, lies "
            f"{'inside' if inside else 'outside'} our interval, {sr}"
            + ("." if sr.cover >= FULL else " — pending, not all of the arm's runs yet.")
        )
    out += [
        "",
        "Policy change per task, ours next to the paper's: mean KL over finetuning as a sum over "
        f"the {ACTION_DIM} action dimensions (÷ {ACTION_DIM} in parentheses) / normalised "
        "intrinsic return at 10k, each with its number of runs in brackets; `all`: every run "
        "pooled.",
        "",
        *_table(
            ["task", "RND", "RND (paper)", "RND + SR", "RND + SR (paper)"], per_task_rows(report)
        ),
        "",
    ]
    if report.issues:
        out += ["What the report lists as missing or partial:", ""]
        out += [f"- {issue}" for issue in report.issues] + [""]
    return "\n".join(out)


def checked_report(
    prog: str, runs: Path, normaliser: Path | None, reps: int, seed: int
) -> Report | None:
    """The report of `runs`, or None after a one-line error (a missing --normaliser file, no
    results, a bad result.json)."""
    if normaliser is not None and not normaliser.is_file():
        print(f"{prog}: --normaliser {str(normaliser)!r} is not a file", file=sys.stderr)
        return None
    try:
        return build_report([runs], reps, seed)
    except (ConfigError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, help="the grid's finetuning results (result.json files)")
    parser.add_argument(
        "--normaliser", type=Path, help="scripts/snapshot_normaliser.py's CSV (2b′)"
    )
    parser.add_argument("--out", type=Path, help="also write the verdicts here (markdown)")
    parser.add_argument("--reps", type=int, default=DEFAULT_REPS)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    report = checked_report("efficiency_verdicts", args.runs, args.normaliser, args.reps, args.seed)
    if report is None:
        return 2
    try:
        text = render(report, args.normaliser)
    except ValueError as exc:
        print(f"efficiency_verdicts: {exc}", file=sys.stderr)
        return 2
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
