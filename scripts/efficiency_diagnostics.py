"""What lies behind issue 13's verdicts: descriptive figures, computed after the results were in,
that no verdict depends on (the verdicts are efficiency_verdicts.py's, by rules fixed before).

    python scripts/efficiency_diagnostics.py results/efficiency_quadruped/runs \
        --normaliser results/efficiency_quadruped/snapshot_normaliser.csv \
        --out results/efficiency_quadruped/diagnostics.md

Three questions docs/results.md's discussion asks of the committed runs:

- How much of an arm's spread is its pretraining seed? The four finetunes of one seed share a
  snapshot (and, from scratch, the initial networks), so the 12 runs of an arm are not 12
  independent draws. Per seed: the mean expert-normalised score over the four tasks; and the
  seed's share of the spread left after removing each task's mean, Σ 4·e_s² / Σ r², which is
  1/4 in expectation (2 of the 8 degrees of freedom) if a run's score did not depend on its seed.
- When does the policy move? The mean `forget/kl` of each finetuning episode over the arm's runs
  (the first acting episode, the next five, …): a jump at the first acting episode is the
  fresh Q heads pulling the actor, not a slow forgetting.
- What does the intrinsic return under the snapshot's model measure? The same per-episode
  `train/intr_return` in the seed frames (uniform actions), the first acting episode, the probe's
  episode and the last ten, next to what the frozen pretrained policy scores under that model
  (the snapshot normaliser) and the pretraining mean (the primary normaliser).

Also the within-arm Pearson correlation of score with mean KL, and a figure (--out's stem
+ `.png`): KL and intrinsic return by finetuning episode, both arms.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from efficiency_verdicts import (
    ARMS,
    INCONCLUSIVE,
    NOT_REPRODUCED,
    REPRODUCED,
    TASKS,
    _is_arm,
    _table,
    checked_report,
    mean_se,
    normaliser_rows,
    verdict_difference,
)

from selfref.report.model import Result, normalised

SEEDS = (0, 1, 2)
#: Episode blocks (1-based, inclusive) of the KL and intrinsic-return tables.
PHASES = (("1–4 (seed frames)", 1, 4), ("5 (first acting)", 5, 5), ("6–10", 6, 10),
          ("11–50", 11, 50), ("51–100", 51, 100))  # fmt: skip


@dataclass(frozen=True)
class Episodes:
    """One run's per-episode columns of train.csv, indexed by episode number − 1."""

    kl: np.ndarray  # NaN where the episode logged none (the seed frames)
    intr: np.ndarray


def episodes(run_dir: Path) -> Episodes | None:
    """The run's per-episode KL and intrinsic return; None without a train.csv."""
    path = run_dir / "train.csv"
    if not path.is_file():
        return None
    with path.open(newline="") as f:
        data = list(csv.DictReader(f))
    # Placed by the episode column, not the row's position: a missing row leaves a NaN gap.
    numbers = [int(row["episode"]) for row in data]
    if len(set(numbers)) != len(numbers) or min(numbers, default=1) < 1:
        raise ValueError(f"{path}: an episode number repeats or is below 1")
    kl = np.full(max(numbers, default=0), math.nan)
    intr = kl.copy()
    for e, row in zip(numbers, data, strict=True):
        kl[e - 1] = float(row["forget/kl"]) if row.get("forget/kl") else math.nan
        intr[e - 1] = float(row["train/intr_return"]) if row.get("train/intr_return") else math.nan
    return Episodes(kl, intr)


def arm_results(results: list[Result], arm: str) -> dict[tuple[str, int], Result]:
    return {(r.task, r.seed): r for r in results if _is_arm(r.group, arm) and r.task in TASKS}


def seed_effect(scores: np.ndarray) -> float:
    """(seeds × tasks) scores → the seed's share of the spread after each task's mean."""
    residual = scores - scores.mean(axis=0)
    effect = residual.mean(axis=1)
    total = float((residual**2).sum())
    return float(scores.shape[1] * (effect**2).sum() / total) if total > 0 else math.nan


def seed_rows(results: list[Result]) -> list[list[str]]:
    rows = []
    for arm in ARMS:
        runs = arm_results(results, arm)
        cells = [arm]
        full = all((t, s) in runs for t in TASKS for s in SEEDS)
        for seed in SEEDS:
            values = [normalised(t, runs[t, seed].score) for t in TASKS if (t, seed) in runs]
            values = [v for v in values if v is not None]
            cells.append(f"{np.mean(values):.3f} [{len(values)}]" if values else "–")
        if full:
            grid = np.array([[normalised(t, runs[t, s].score) for t in TASKS] for s in SEEDS])
            cells.append(f"{seed_effect(grid):.2f}")
        else:
            cells.append("–")
        for key in ("kl_mean", "intr_return_norm"):
            cells.append(_correlation(runs, key))
        rows.append(cells)
    return rows


def _correlation(runs: dict[tuple[str, int], Result], key: str) -> str:
    """Pearson's r of the expert-normalised score with forgetting[key] over the runs [n]."""
    pairs = [
        (normalised(task, r.score), r.forgetting.get(key))
        for (task, _), r in runs.items()
        if r.forgetting
    ]
    pairs = [(s, v) for s, v in pairs if s is not None and isinstance(v, int | float)]
    if len(pairs) < 3:
        return "–"
    a = np.array(pairs, dtype=float)
    return f"{np.corrcoef(a[:, 0], a[:, 1])[0, 1]:.2f} [{len(pairs)}]"


#: The policy-change claims and the direction the paper claims for SR (−1: lower).
CLAIMS = (("2a", "kl_mean", -1.0), ("2a′", "kl_mean_to_probe", -1.0),
          ("2b", "intr_return_norm", 1.0), ("2b′", "intr_return_norm_snapshot", 1.0))  # fmt: skip


#: The verdicts' words as this table says them (a difference beyond or within 2·SE).
SIDES = {REPRODUCED: "beyond, as the paper", NOT_REPRODUCED: "beyond, against the paper",
         INCONCLUSIVE: "within"}  # fmt: skip


def seed_means(values: dict[tuple[str, int], float]) -> list[float]:
    """Each pretraining seed's mean over the four tasks (seeds with every task only)."""
    return [float(np.mean([values[t, s] for t in TASKS])) for s in SEEDS
            if all((t, s) in values for t in TASKS)]  # fmt: skip


def _claim_values(
    results: list[Result], normaliser: Path | None, arm: str, key: str
) -> dict[tuple[str, int], float]:
    """(task, seed) → the arm's measure: from the normaliser CSV for 2b′, else result.json."""
    if key == "intr_return_norm_snapshot":
        rows = normaliser_rows(normaliser, arm) if normaliser is not None else []
        return {(row["task"], int(row["seed"])): float(row[key]) for row in rows}
    return {
        k: float(r.forgetting[key])
        for k, r in arm_results(results, arm).items()
        if r.forgetting and isinstance(r.forgetting.get(key), int | float)
    }


def seed_level_rows(results: list[Result], normaliser: Path | None) -> list[list[str]]:
    """The 2-SE test of claims 2a–2b′ with one draw per pretraining seed (its four tasks'
    mean) instead of one per run: post hoc, since the seed decides most of a run's spread."""
    rows = []
    for claim, key, sign in CLAIMS:
        per_arm = []
        for arm in ("RND", "RND + SR"):
            values = _claim_values(results, normaliser, arm, key)
            per_arm.append(seed_means(values))
        (a, b) = per_arm
        if len(a) < 2 or len(b) < 2:
            rows.append([claim, "–", "–", "–", "–"])
            continue
        # One draw per seed: the verdicts' own 2-SE test, over 3 "runs" an arm.
        ma, mb = (mean_se({("seed", i): v for i, v in enumerate(x)}) for x in (a, b))
        assert ma is not None and mb is not None
        claimed = sign * (mb.mean - ma.mean)
        threshold, verdict = verdict_difference(claimed, ma, mb)
        rows.append([claim, f"{ma.mean:.4g} ± {ma.se:.2g} [{len(a)}]",
                     f"{mb.mean:.4g} ± {mb.se:.2g} [{len(b)}]",
                     f"{claimed:.3g}; 2·SE = {threshold:.3g}", SIDES[verdict]])  # fmt: skip
    return rows


def by_episode(results: list[Result], arm: str) -> list[Episodes]:
    found = [episodes(r.path.parent) for r in arm_results(results, arm).values()]
    return [e for e in found if e is not None]


def _phase_mean(runs: list[Episodes], column: str, first: int, last: int) -> str:
    """Mean over runs of each run's mean over episodes first…last (1-based), ± SE over runs."""
    values = []
    for e in runs:
        block = getattr(e, column)[first - 1 : last]
        block = block[~np.isnan(block)]
        if block.size:
            values.append(float(block.mean()))
    return _mean_se(values)


def probe_intr(results: list[Result], arm: str) -> str:
    values = [
        float(r.forgetting["intr_return"])
        for r in arm_results(results, arm).values()
        if r.forgetting and isinstance(r.forgetting.get("intr_return"), int | float)
    ]
    return _mean_se(values)


def _mean_se(values: list[float]) -> str:
    if not values:
        return "–"
    se = np.std(values, ddof=1) / math.sqrt(len(values)) if len(values) > 1 else math.nan
    return f"{np.mean(values):.0f} ± {se:.0f} [{len(values)}]"


def normaliser_values(path: Path | None, results: list[Result], arm: str) -> tuple[str, str]:
    """(the frozen pretrained policy's intrinsic return under its snapshot's model, the
    pretraining mean), one value per pretraining seed (each seed's rows are equal over tasks)."""
    pretrain = {
        r.seed: float(r.forgetting["pretrain_intr_return"])
        for r in arm_results(results, arm).values()
        if r.forgetting and isinstance(r.forgetting.get("pretrain_intr_return"), int | float)
    }
    snapshot: dict[int, float] = {}
    for row in _normaliser(path, arm):
        seed, value = int(row["seed"]), float(row["snapshot_intr_return"])
        if snapshot.setdefault(seed, value) != value:
            raise ValueError(f"{path}: {arm} seed {seed}'s rows give two snapshot returns")
    return _mean_se(list(snapshot.values())), _mean_se(list(pretrain.values()))


def _normaliser(path: Path | None, arm: str) -> list[dict[str, str]]:
    """The normaliser CSV's rows of the arm that carry the pretrained policy's own return."""
    if path is None:
        return []
    return [row for row in normaliser_rows(path, arm) if row.get("snapshot_intr_return")]


def figure(results: list[Result], normaliser: Path | None, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for arm, colour in (("RND", "tab:blue"), ("RND + SR", "tab:red")):
        runs = by_episode(results, arm)
        if not runs:
            continue
        for ax, column in zip(axes, ("kl", "intr"), strict=True):
            n = min(len(getattr(e, column)) for e in runs)
            data = np.array([getattr(e, column)[:n] for e in runs])
            with warnings.catch_warnings():  # the seed frames have no KL: NaN is right there
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(data, axis=0)
                se = np.nanstd(data, axis=0, ddof=1) / math.sqrt(len(runs))
            x = np.arange(1, n + 1)
            ax.plot(x, mean, color=colour, label=f"{arm} ({len(runs)} runs)")
            ax.fill_between(x, mean - se, mean + se, color=colour, alpha=0.2, linewidth=0)
        own = [float(r["snapshot_intr_return"]) for r in _normaliser(normaliser, arm)]
        if own:
            axes[1].axhline(np.mean(own), color=colour, linestyle="--", linewidth=1,
                            label=f"{arm}: the pretrained policy itself")  # fmt: skip
    axes[0].set(xlabel="finetuning episode (1000 frames)", ylabel="KL from the pretrained policy",
                title="Policy change per episode (sum over action dims)")  # fmt: skip
    axes[1].set(xlabel="finetuning episode (1000 frames)", ylabel="intrinsic return",
                title="Intrinsic return under the snapshot's model")  # fmt: skip
    for ax in axes:
        ax.axvspan(0.5, 4.5, color="0.9", zorder=0)
        ax.legend(frameon=False)
    axes[1].text(2.5, axes[1].get_ylim()[0], "seed\nframes", ha="center", va="bottom", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def render(results: list[Result], normaliser: Path | None, dirs: list[Path]) -> str:
    out = [
        "# Issue 13: what lies behind the verdicts (descriptive: no verdict depends on it)",
        "",
        "From the finetuning results under "
        + ", ".join(f"`{d}`" for d in dirs)
        + (f" and `{normaliser}`" if normaliser else "")
        + " (`scripts/efficiency_diagnostics.py`).",
        "",
        "Scores by pretraining seed: the mean expert-normalised score over the four tasks "
        "(runs in brackets); the seed's share of the spread after each task's mean (1/4 in "
        "expectation if a run's score did not depend on its seed); the Pearson correlation of "
        "normalised score with the mean KL and with the normalised intrinsic return at 10k over "
        "the arm's runs.",
        "",
        *_table(
            [
                "arm",
                "seed 0",
                "seed 1",
                "seed 2",
                "seed's share",
                "corr(score, KL)",
                "corr(score, intr. return)",
            ],
            seed_rows(results),
        ),
        "",
    ]
    out += [
        "Post hoc, the 2-SE test of claims 2a–2b′ with each pretraining seed's mean over its "
        "four tasks as one draw (3 per arm) instead of each run: the verdicts (verdicts.md) "
        "use the 12 runs, as fixed before the results; this asks whether they survive the "
        "seeds' weight. The difference is in the paper's direction (SR's KL lower, its return "
        "higher): negative is against it.",
        "",
        *_table(
            ["claim", "RND", "RND + SR", "difference; threshold", "beyond 2·SE?"],
            seed_level_rows(results, normaliser),
        ),
        "",
    ]
    header = ["arm", *[p[0] for p in PHASES]]
    for title, column in (("Mean KL from the pretrained policy (sum over the action dimensions) "
                           "by finetuning episode", "kl"),
                          ("Intrinsic return under the snapshot's reward model by finetuning "
                           "episode", "intr")):  # fmt: skip
        rows = []
        for arm in ("RND", "RND + SR"):
            runs = by_episode(results, arm)
            rows.append([arm, *[_phase_mean(runs, column, a, b) for _, a, b in PHASES]])
        out += [f"{title}: mean ± SE over runs [runs].", "", *_table(header, rows), ""]
    rows = []
    for arm in ("RND", "RND + SR"):
        snapshot, pretrain = normaliser_values(normaliser, results, arm)
        rows.append([arm, probe_intr(results, arm), snapshot, pretrain])
    out += [
        "The intrinsic return's references (mean ± SE; the probe over runs, the other two over "
        "pretraining seeds [n]): the probe's episode (the numerator of 2b and 2b′), the frozen "
        "pretrained policy's own episodes under the same model (2b′'s normaliser), the "
        "pretraining mean (2b's).",
        "",
        *_table(
            [
                "arm",
                "probe episode (10k)",
                "pretrained policy, snapshot's model",
                "pretraining mean",
            ],
            rows,
        ),
        "",
    ]
    return "\n".join(out)


#: The split of the SR KL (`forgetting_own_retrieval`) and what each part compares.
OWN_PARTS = (("forget/kl", "reported: both actors on the finetuning references"),
             ("forget/kl_own", "from the pretrained agent with its own retrieval"),
             ("forget/kl_refs", "the frozen actor: finetuning references vs its own"))  # fmt: skip


def own_retrieval_rows(root: Path) -> list[list[str]]:
    """Per rerun under `root` that recorded `forgetting_own_retrieval` (scripts/rerun.py
    --measure): each part's mean over the acting episodes up to the 10k probe (5–10: after the
    4000 seed frames every step of those episodes acts) and over the later ones it has."""
    rows = []
    for path in sorted(root.rglob("train.csv")):
        with path.open(newline="") as f:
            data = list(csv.DictReader(f))
        if not data or "forget/kl_own" not in data[0]:
            continue
        run = path.parent.relative_to(root).as_posix()
        last = int(data[-1]["episode"])
        cells = [run]
        for column, _ in OWN_PARTS:
            blocks = []
            for first, end in ((5, 10), (11, last)):
                v = [float(r[column]) for r in data
                     if first <= int(r["episode"]) <= end and r.get(column)]  # fmt: skip
                blocks.append(f"{np.mean(v):.0f}" if v else "–")
            cells.append(" / ".join(blocks))
        rows.append(cells)
    return rows


def render_own(root: Path) -> str:
    rows = own_retrieval_rows(root)
    header = ["run", *[f"`{c}`: {what}" for c, what in OWN_PARTS]]
    return "\n".join([
        f"The SR KL split (`forgetting_own_retrieval`, reruns under `{root}`): each part's mean "
        "over episodes 5–10 (up to the 10k probe) / the later episodes rerun.", "",
        *_table(header, rows), "",
    ])  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, help="the grid's finetuning results (result.json files)")
    parser.add_argument("--normaliser", type=Path, help="scripts/snapshot_normaliser.py's CSV")
    parser.add_argument("--own-retrieval", type=Path, metavar="ROOT",
                        help="also the SR KL split of the reruns under ROOT that recorded "
                             "forgetting_own_retrieval (scripts/rerun.py --measure)")  # fmt: skip
    parser.add_argument("--out", type=Path, help="also write the tables here (markdown) and the "
                        "figure beside it (.png)")  # fmt: skip
    args = parser.parse_args(argv)
    # The results only: no intervals are used here, so few bootstrap samples.
    report = checked_report("efficiency_diagnostics", args.runs, args.normaliser, 10, 0)
    if report is None:
        return 2
    if args.own_retrieval is not None and not args.own_retrieval.is_dir():
        print(f"efficiency_diagnostics: --own-retrieval {str(args.own_retrieval)!r} is not "
              "a directory", file=sys.stderr)  # fmt: skip
        return 2
    try:
        text = render(report.results, args.normaliser, report.dirs)
        if args.own_retrieval is not None:
            text += "\n" + render_own(args.own_retrieval)
    except KeyError as exc:
        print(f"efficiency_diagnostics: a CSV has no column {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # a malformed cell, a repeated episode
        print(f"efficiency_diagnostics: {exc!s}".splitlines()[0], file=sys.stderr)
        return 2
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        figure(report.results, args.normaliser, args.out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
