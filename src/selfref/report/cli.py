"""`selfref report DIR...`: the command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from selfref.errors import ConfigError, fail
from selfref.report.html import check_out, issue_lines, write_report
from selfref.report.model import DEFAULT_REPS
from selfref.report.stats import build_report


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
    issues = issue_lines(report)
    if issues:
        print(f"Missing or partial ({len(issues)}):")
        for line in issues:
            print(f"  {line}")
    print(f"report: {page}  (also {out / 'report.md'})")


if __name__ == "__main__":
    main(sys.argv[1:])
