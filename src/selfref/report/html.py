"""Writing a report: the output directory, report.md and the self-contained report.html."""

from __future__ import annotations

import base64
import html
from pathlib import Path

from selfref.errors import ConfigError
from selfref.report.model import ISSUE_KINDS, MARKER, Report, scope_name
from selfref.report.plots import (
    last_video,
    plot_aggregates,
    plot_budgets,
    plot_profiles,
    plot_run_curves,
    plot_tasks,
)
from selfref.report.tables import (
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


def write_report(report: Report, out: Path) -> Path:
    """All files of the report under `out`; returns the HTML page."""
    import matplotlib

    matplotlib.use("Agg")
    _prepare_out(out)
    files: list[str] = []

    score_header, score_table = score_rows(report)
    agg_header, agg_table = aggregate_rows(report)
    (out / "scores.md").write_text(markdown_table(score_header, score_table))
    (out / "scores.tex").write_text(scores_latex(report))
    scores_csv(report, out / "scores.csv")
    files += ["scores.md", "scores.tex", "scores.csv"]
    if report.aggregates:
        (out / "aggregates.md").write_text(markdown_table(agg_header, agg_table))
        (out / "aggregates.tex").write_text(aggregates_latex(report))
        aggregates_csv(report, out / "aggregates.csv")
        profiles_csv(report, out / "profiles.csv")
        files += ["aggregates.md", "aggregates.tex", "aggregates.csv", "profiles.csv"]

    plots: list[tuple[str, str]] = []  # (title, png)
    for scope in report.scopes:
        made = plot_aggregates(report, out, scope)
        files += made
        if made:
            plots.append((f"Aggregate metrics, {scope_name(scope)} (95% bootstrap CIs)", made[0]))
    for scope in report.scopes:
        made = plot_budgets(report, out, scope)
        files += made
        if made:
            title = f"IQM vs pretraining frames, {scope_name(scope)} (95% bootstrap CIs)"
            plots.append((title, made[0]))
    made = plot_profiles(report, out)
    files += made
    if made:
        plots.append(("Performance profiles (95% bootstrap bands)", made[0]))
    made = plot_tasks(report, out)
    files += made
    plots.append(("Per-task scores, SR vs no SR (mean ± standard error)", made[0]))

    runs_with_video = plot_run_curves(report, out)
    files += [f for _, png, mp4 in runs_with_video for f in (png, mp4)]

    forget_header, forget_table = forgetting_rows(report)
    if forget_table:
        (out / "forgetting.md").write_text(markdown_table(forget_header, forget_table))
        write_csv(out / "forgetting.csv", forget_header, forget_table)
        files += ["forgetting.md", "forgetting.csv"]

    issues = issue_lines(report)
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
    md += [markdown_table(agg_header, agg_table)] if agg_table else ["No normalised tasks.", ""]
    md += ["## Per-task scores", "", markdown_table(score_header, score_table)]
    if forget_table:
        md += [
            "## Policy change during finetuning",
            "",
            markdown_table(forget_header, forget_table),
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
        html_table(agg_header, agg_table) if agg_table else "<p>No normalised tasks.</p>",
        "<h2>Per-task scores</h2>",
        html_table(score_header, score_table),
    ]
    if forget_table:
        page += [
            "<h2>Policy change during finetuning</h2>",
            html_table(forget_header, forget_table),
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
