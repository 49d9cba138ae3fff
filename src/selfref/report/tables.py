"""The report's tables: Markdown, HTML, LaTeX and CSV."""

from __future__ import annotations

import csv
import html
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from selfref.envs import DOMAINS, domain_of
from selfref.report.model import (
    DOMAIN_TITLE,
    EXPERT_SCORES,
    METRICS,
    Aggregate,
    Group,
    Report,
    TaskStat,
    scope_name,
)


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
                scope_name(a.scope),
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


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    return "\n".join([line(header), line(["---"] * len(header)), *(line(r) for r in rows)]) + "\n"


def html_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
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
        rf"\multicolumn{{{len(s)}}}{{c{'|' if i < len(spans) - 1 else ''}}}{{{DOMAIN_TITLE[d]}}}"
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


def write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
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


def scores_csv(report: Report, path: Path) -> None:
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
    write_csv(path, [*_GROUP_COLUMNS, *extra, "normalised_mean", "normalised_se"], rows)


def _blank(value: float | None) -> float | str:
    return "" if value is None else float(value)


def aggregates_csv(report: Report, path: Path) -> None:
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
    write_csv(path, ["scope", *_GROUP_COLUMNS, *extra], rows)


def profiles_csv(report: Report, path: Path) -> None:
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
    write_csv(path, ["scope", "method", "tau", "fraction", "ci_low", "ci_high"], rows)


# ------------------------------------------------------------------------------------ plots


def _mean_se(values: Sequence[float]) -> str:
    if not values:
        return "–"
    mean = float(np.mean(values))
    if len(values) < 2:
        return f"{mean:.3g}"
    return f"{mean:.3g} ± {float(np.std(values, ddof=1)) / math.sqrt(len(values)):.2g}"


#: Printed under the policy-change table: which KL it is, for a comparison with the paper's.
FORGETTING_NOTE = (
    "KL: of the policy's whole action distribution, N(μ(s), σ² I), so a sum over the A action "
    "dimensions; divided by A (12 at quadruped) it is a per-dimension value. The paper does not "
    "say which of the two its table gives."
)


def forgetting_rows(report: Report) -> tuple[list[str], list[list[str]]]:
    """The paper's policy-change table from `forgetting=true` finetunes: per method setting and
    task, the mean KL from the pretrained policy over finetuning and up to the probe's episode
    (`forgetting_step`, from train.csv), and the intrinsic return at `forgetting_step` over the
    mean pretraining one (mean ± standard error over seeds)."""
    cells: dict[tuple[Group, str], list[dict[str, Any]]] = {}
    for r in report.results:
        if r.forgetting is not None:
            cells.setdefault((r.group, r.task), []).append(r.forgetting)
    header = [
        "method",
        "task",
        "seeds",
        "KL from pretrained",
        "KL to the probe step",
        "norm. intrinsic return",
    ]
    rows = []
    overall: dict[Group, list[dict[str, Any]]] = {}
    for (g, task), fs in sorted(cells.items(), key=lambda kv: (kv[0][1], kv[0][0].pair_key)):
        rows.append([report.labels[g], task, str(len(fs)), *_forgetting_cells(fs)])
        overall.setdefault(g, []).extend(fs)
    if len({task for _, task in cells}) > 1:  # every task of a setting: runs pooled
        for g, fs in sorted(overall.items(), key=lambda kv: kv[0].pair_key):
            tasks = len({task for gg, task in cells if gg == g})
            rows.append([report.labels[g], f"all ({tasks} tasks)", str(len(fs)),
                         *_forgetting_cells(fs)])  # fmt: skip
    return header, rows


def _forgetting_cells(fs: list[dict[str, Any]]) -> list[str]:
    """Mean ± standard error over the runs (seeds; in an `all` row, tasks × seeds)."""

    def values(key: str) -> list[float]:
        return [f[key] for f in fs if isinstance(f.get(key), int | float)]

    return [_mean_se(values(k)) for k in ("kl_mean", "kl_mean_to_probe", "intr_return_norm")]
