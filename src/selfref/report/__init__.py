"""`selfref report <dir>...`: finetune results → rliable aggregates, the paper's table, plots, HTML.

Every `result.json` under the given directories is one run (method × SR setting × task × seed).
Scores are normalised by URLB's expert scores and aggregated with rliable over (seeds × tasks)
matrices, overall and per domain; the per-task table (mean ± standard error of the raw score) is
the paper's numerical table. Anything missing or partial is listed, never silently dropped.
See docs/report.md for the choices made.

The package, in the order data flows: `model` (runs, groups, statistics, expert scores),
`collect` (finding and parsing result.json files), `stats` (rliable aggregates, intervals,
profiles), `tables` and `plots` (what a report shows), `html` (writing it), `cli`.
"""

from selfref.report.cli import main
from selfref.report.collect import collect, parse_result
from selfref.report.html import check_out, write_report
from selfref.report.model import (
    EXPERT_SCORES,
    METRICS,
    Aggregate,
    Group,
    Issue,
    Profile,
    Report,
    Result,
    TaskStat,
    normalised,
)
from selfref.report.plots import last_video
from selfref.report.stats import (
    aggregate_metrics,
    build_report,
    interval_estimates,
    performance_profile,
)

__all__ = [
    "EXPERT_SCORES",
    "METRICS",
    "Aggregate",
    "Group",
    "Issue",
    "Profile",
    "Report",
    "Result",
    "TaskStat",
    "aggregate_metrics",
    "build_report",
    "check_out",
    "collect",
    "interval_estimates",
    "last_video",
    "main",
    "normalised",
    "parse_result",
    "performance_profile",
    "write_report",
]
