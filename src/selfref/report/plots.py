"""The report's figures: aggregates, profiles, per-task curves, per-run curves and videos."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from selfref.report.model import (
    METRICS,
    Aggregate,
    Group,
    Report,
    Result,
    frames_text,
    scope_name,
)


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


def plot_aggregates(report: Report, out: Path, scope: str) -> list[str]:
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
        xlabel=f"Expert-normalised score ({scope_name(scope)})",
        xlabel_y_coordinate=-max(0.1, 1.5 / len(chosen)),  # ~0.55 in below the axes
    )
    files = _save(fig, out, f"aggregates_{scope}")
    plt.close(fig)
    return files


def budget_lines(report: Report, scope: str) -> dict[str, list[Aggregate]]:
    """The sample-efficiency curves (the paper's "pretraining steps vs performance"): per
    method and SR setting, its aggregates in `scope` ordered by pretraining frames, starting
    from the 0-frame point, which is DDPG from scratch with the same SR setting. Only lines with
    two budgets or more."""
    chosen = [a for a in report.aggregates if a.scope == scope]
    scratch = {(a.group.sr, a.group.sr_mode, a.group.variant): a for a in chosen
               if a.group.agent == "ddpg"}  # fmt: skip
    lines: dict[str, list[Aggregate]] = {}
    for agent in sorted({a.group.agent for a in chosen} - {"ddpg"}):
        settings = {(a.group.sr, a.group.sr_mode, a.group.variant) for a in chosen
                    if a.group.agent == agent}  # fmt: skip
        for sr, mode, variant in sorted(settings, key=lambda s: (s[0], s[1] or "", s[2])):
            setting = (sr, mode, variant)
            own = [
                a
                for a in chosen
                if a.group.agent == agent
                and (a.group.sr, a.group.sr_mode, a.group.variant) == setting
            ]
            points = sorted(own, key=lambda a: a.group.pretrain_frames)
            if (sr, mode, variant) in scratch:
                points.insert(0, scratch[sr, mode, variant])
            if len(points) >= 2:
                label = Group(agent, sr, mode, 0, variant).label(with_frames=False)
                lines[label] = points
    return lines


def plot_budgets(report: Report, out: Path, scope: str) -> list[str]:
    """IQM (95% bootstrap CI) against pretraining frames, one line per method and SR setting;
    the 0-frame point is DDPG from scratch (with SR for the SR lines). Nothing when no setting
    has two budgets."""
    import matplotlib.pyplot as plt

    lines = budget_lines(report, scope)
    if not lines:
        return []
    iqm = METRICS.index("IQM")
    budgets = sorted({a.group.pretrain_frames for pts in lines.values() for a in pts})
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    for label, points in lines.items():
        dodge = 0.04 if points[-1].group.sr else -0.04  # both intervals visible at a budget
        x = [budgets.index(a.group.pretrain_frames) + dodge for a in points]
        y = [float(a.point[iqm]) for a in points]
        low = [y_ - float(a.interval[0, iqm]) for a, y_ in zip(points, y, strict=True)]
        high = [float(a.interval[1, iqm]) - y_ for a, y_ in zip(points, y, strict=True)]
        sr = points[-1].group.sr
        ax.errorbar(x, y, yerr=[low, high], marker="o", capsize=4, label=label,
                    linestyle="-" if sr else "--", color="C3" if sr else "C0")  # fmt: skip
    ax.set_xticks(range(len(budgets)), [frames_text(b) if b else "0" for b in budgets])
    ax.set_xlabel("Pretraining frames (0: DDPG from scratch)")
    ax.set_ylabel(f"IQM, expert-normalised ({scope_name(scope)})")
    ax.grid(alpha=0.3)
    # Below the axes: a variant's label (its settings) can be long.
    ax.legend(frameon=False, loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize="small")
    files = _save(fig, out, f"budgets_{scope}")
    plt.close(fig)
    return files


Curve = tuple[list[float], list[float], list[float]]  # steps, mean, standard error


def forgetting_curves(report: Report) -> dict[str, dict[str, Curve]]:
    """Per method setting, over its `forgetting=true` runs (tasks × seeds pooled): the KL from
    the pretrained policy of each finetuning episode (`forget/kl`) and its intrinsic return over
    the run's pretraining normaliser (`train/intr_return` / `pretrain_intr_return`), mean and
    standard error at each episode end that every run has, from each run's train.csv."""
    per: dict[str, dict[str, list[dict[float, float]]]] = {}
    for r in report.results:
        train = r.path.parent / "train.csv"
        if r.forgetting is None or not train.is_file():
            continue
        norm = r.forgetting.get("pretrain_intr_return")
        kl: dict[float, float] = {}
        ret: dict[float, float] = {}
        with train.open(newline="") as f:
            for row in csv.DictReader(f):
                step = float(row["step"])
                if row.get("forget/kl"):
                    kl[step] = float(row["forget/kl"])
                if row.get("train/intr_return") and norm:
                    ret[step] = float(row["train/intr_return"]) / norm
        runs = per.setdefault(report.labels[r.group], {"kl": [], "intr_return": []})
        runs["kl"].append(kl)
        runs["intr_return"].append(ret)
    curves: dict[str, dict[str, Curve]] = {}
    for label, measures in per.items():
        for measure, series in measures.items():
            steps = sorted(set.intersection(*(set(run) for run in series))) if series else []
            if not steps:
                continue
            mean, se = [], []
            n = len(series)
            for step in steps:
                values = [run[step] for run in series]
                m = sum(values) / n
                var = sum((v - m) ** 2 for v in values) / (n - 1) if n > 1 else 0.0
                mean.append(m)
                se.append(math.sqrt(var / n))
            curves.setdefault(label, {})[measure] = (steps, mean, se)
    return curves


def plot_forgetting(report: Report, out: Path) -> list[str]:
    """The policy change during finetuning, episode by episode: KL from the pretrained policy
    and the normalised intrinsic return (mean ± standard error over runs), one line per method
    setting, the probe step marked. Nothing without `forgetting=true` runs."""
    import matplotlib.pyplot as plt

    curves = forgetting_curves(report)
    if not curves:
        return []
    probe = next(
        (r.forgetting.get("intr_return_step") for r in report.results if r.forgetting), None
    )
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    titles = {
        "kl": "KL from the pretrained policy",
        "intr_return": "intrinsic return / pretraining",
    }
    for ax, (measure, title) in zip(axes, titles.items(), strict=True):
        for label, by_measure in sorted(curves.items()):
            if measure not in by_measure:
                continue
            steps, mean, se = by_measure[measure]
            line = "-" if "+SR" in label else "--"
            ax.plot(steps, mean, line, label=label)
            low = [m - e for m, e in zip(mean, se, strict=True)]
            high = [m + e for m, e in zip(mean, se, strict=True)]
            ax.fill_between(steps, low, high, alpha=0.2)
        if isinstance(probe, int | float):
            ax.axvline(probe, color="grey", linewidth=0.8, linestyle=":")
        ax.set_xlabel("finetuning steps")
        ax.set_title(title, fontsize="medium")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    legend: dict[str, Any] = {}  # one entry per setting, from whichever panel has its line
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    columns = max(1, min(2, len(legend)))
    fig.legend(list(legend.values()), list(legend), frameon=False, fontsize="small",
               loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=columns)  # fmt: skip
    files = _save(fig, out, "forgetting")
    plt.close(fig)
    return files


def plot_profiles(report: Report, out: Path) -> list[str]:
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
        ax.set_title(scope_name(scope))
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


def plot_tasks(report: Report, out: Path) -> list[str]:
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


def last_video(result: Result) -> Path | None:
    """The run's last evaluation video (`save_video`), if it saved any: the highest frame."""
    videos = [p for p in (result.path.parent / "eval_video").glob("*.mp4") if p.stem.isdigit()]
    return max(videos, key=lambda p: int(p.stem)) if videos else None


def plot_run_curves(report: Report, out: Path) -> list[tuple[Result, str, str]]:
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
