"""Writing a report: the output directory, report.md and the self-contained report.html."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from pathlib import Path

from selfref.errors import ConfigError
from selfref.report.model import ISSUE_KINDS, MARKER, Report, Result, scope_name
from selfref.report.plots import (
    last_video,
    plot_aggregates,
    plot_budgets,
    plot_forgetting,
    plot_profiles,
    plot_run_curves,
    plot_tasks,
)
from selfref.report.tables import (
    FORGETTING_NOTE,
    aggregate_rows,
    aggregates_csv,
    aggregates_latex,
    forgetting_rows,
    html_table,
    markdown_table,
    profiles_csv,
    score_rows,
    scores_csv,
    scores_latex,
    write_csv,
)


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


def issue_lines(report: Report) -> list[str]:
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


@dataclass
class _Tables:
    score: tuple[list[str], list[list[str]]]
    aggregate: tuple[list[str], list[list[str]]]
    forgetting: tuple[list[str], list[list[str]]]


def _write_tables(report: Report, out: Path, files: list[str]) -> _Tables:
    tables = _Tables(score_rows(report), aggregate_rows(report), forgetting_rows(report))
    (out / "scores.md").write_text(markdown_table(*tables.score))
    (out / "scores.tex").write_text(scores_latex(report))
    scores_csv(report, out / "scores.csv")
    files += ["scores.md", "scores.tex", "scores.csv"]
    if report.aggregates:
        (out / "aggregates.md").write_text(markdown_table(*tables.aggregate))
        (out / "aggregates.tex").write_text(aggregates_latex(report))
        aggregates_csv(report, out / "aggregates.csv")
        profiles_csv(report, out / "profiles.csv")
        files += ["aggregates.md", "aggregates.tex", "aggregates.csv", "profiles.csv"]
    if tables.forgetting[1]:
        (out / "forgetting.md").write_text(
            markdown_table(*tables.forgetting) + "\n" + FORGETTING_NOTE + "\n"
        )
        write_csv(out / "forgetting.csv", *tables.forgetting)
        files += ["forgetting.md", "forgetting.csv"]
    return tables


def _write_plots(report: Report, out: Path, files: list[str]) -> list[tuple[str, str]]:
    """Every figure; returns (title, png) of those the pages show."""
    plots: list[tuple[str, str]] = []

    def add(title: str, made: list[str]) -> None:
        files.extend(made)
        if made:
            plots.append((title, made[0]))

    for scope in report.scopes:
        name = scope_name(scope)
        add(f"Aggregate metrics, {name} (95% bootstrap CIs)", plot_aggregates(report, out, scope))
    for scope in report.scopes:
        title = f"IQM vs pretraining frames, {scope_name(scope)} (95% bootstrap CIs)"
        add(title, plot_budgets(report, out, scope))
    add("Performance profiles (95% bootstrap bands)", plot_profiles(report, out))
    add("Per-task scores, SR vs no SR (mean ± standard error)", plot_tasks(report, out))
    title = "Policy change during finetuning, per episode (mean ± standard error over runs)"
    add(title, plot_forgetting(report, out))
    return plots


def _markdown(report: Report, method: str, tables: _Tables, plots: list[tuple[str, str]]) -> str:
    issues = issue_lines(report)
    inputs = ", ".join(f"`{d}`" for d in report.dirs)
    md = ["# selfref report", "", f"Inputs: {inputs}", "", method, ""]
    md += [f"- {n}" for n in report.notes] + [""]
    md += ["## Missing or partial", ""]
    md += [f"- {line}" for line in issues] if issues else ["None."]
    md += ["", "## Aggregates", ""]
    md += (
        [markdown_table(*tables.aggregate)] if tables.aggregate[1] else ["No normalised tasks.", ""]
    )
    md += ["## Per-task scores", "", markdown_table(*tables.score)]
    if tables.forgetting[1]:
        md += ["## Policy change during finetuning", "", markdown_table(*tables.forgetting)]
        md += [FORGETTING_NOTE, ""]
    md += ["## Plots", ""]
    md += [f"![{title}]({png})\n" for title, png in plots]
    return "\n".join(md)


def _page(
    report: Report,
    method: str,
    tables: _Tables,
    plots: list[tuple[str, str]],
    runs_with_video: list[tuple[Result, str, str]],
    out: Path,
) -> str:
    issues = issue_lines(report)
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
        html_table(*tables.aggregate) if tables.aggregate[1] else "<p>No normalised tasks.</p>",
        "<h2>Per-task scores</h2>",
        html_table(*tables.score),
    ]
    if tables.forgetting[1]:
        page += ["<h2>Policy change during finetuning</h2>", html_table(*tables.forgetting)]
        page += [f"<p>{html.escape(FORGETTING_NOTE)}</p>"]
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
    return "\n".join(page) + "\n"


def write_report(report: Report, out: Path) -> Path:
    """All files of the report under `out`; returns the HTML page."""
    import matplotlib

    matplotlib.use("Agg")
    _prepare_out(out)
    files: list[str] = []
    tables = _write_tables(report, out, files)
    plots = _write_plots(report, out, files)
    runs_with_video = plot_run_curves(report, out)
    files += [f for _, png, mp4 in runs_with_video for f in (png, mp4)]
    method = (
        f"Expert-normalised scores; rliable stratified bootstrap, {report.reps} repetitions, "
        f"seed {report.seed}; optimality gap with γ = 1. Per-task table: mean ± standard error "
        "(sample std, ddof = 1, / √n) of the raw score over seeds."
    )
    (out / "report.md").write_text(_markdown(report, method, tables, plots))
    files.append("report.md")
    (out / "report.html").write_text(_page(report, method, tables, plots, runs_with_video, out))
    files.append("report.html")
    (out / MARKER).write_text("\n".join(files) + "\n")
    return out / "report.html"
