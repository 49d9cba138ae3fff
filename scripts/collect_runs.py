"""Copy the small outputs of finished runs into the repository, and count them.

    python scripts/collect_runs.py /work/runs/efficiency/efficiency_quadruped \
        results/efficiency_quadruped/runs --expect 54

A run is finished when its `summary.json` (pretraining) or `result.json` (finetuning) exists.
Its small files (that marker, `config.yaml`, `train.csv`, `eval.csv`) are copied to the same
path below the destination; snapshots, checkpoints, replay, logs and videos never are. A run
already collected is copied again only if its marker changed. `COUNT.md` in the destination
says how many runs are finished, per stage directory, out of `--expect`, and how long each
ran (`training_hours`): every finished run the destination holds, whether or not the runs'
directory still has it (a new machine starts without them), each timed by the train.csv first
collected (a run made again elsewhere, with the same marker, is not copied again).
"""

from __future__ import annotations

import argparse
import csv
import filecmp
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

SMALL = ("summary.json", "result.json", "config.yaml", "train.csv", "eval.csv")
MARKERS = ("summary.json", "result.json")


def finished_runs(root: Path) -> list[Path]:
    return sorted(
        p.parent for name in MARKERS for p in root.rglob(name) if "sweep_logs" not in p.parts
    )


def continuity_problem(train_csv: Path) -> str | None:
    """Whether a run's train.csv reads as one uninterrupted run, resumes included: episodes
    1, 2, 3, … each once, and each row's frame the previous one's plus its episode length (a
    resume that lost or repeated an episode breaks one of the two). None when it does."""
    if not train_csv.is_file():
        return "no train.csv"
    with train_csv.open(newline="") as f:
        rows = list(csv.DictReader(f))
    frame = 0  # episode_length counts frames, as `frame` does (steps × action repeat)
    for i, row in enumerate(rows, 1):
        if int(row["episode"]) != i:
            return f"row {i} is episode {row['episode']}"
        frame += int(row["episode_length"])
        if int(row["frame"]) != frame:
            return f"episode {i} ends at frame {row['frame']}, not {frame}"
    return None


def training_hours(train_csv: Path) -> float | None:
    """A run's wall-clock time in hours, resumes included: each train.csv row's episode frames
    over the FPS logged with it, summed. The logger's FPS is the frames since the previous row
    over the time since it (after a resume, the frames since the resume: that part's rate then
    stands for the whole episode), so a finetune's evaluations, which run between rows, are in
    it; what a stop lost after the last checkpoint is not. None without the columns."""
    if not train_csv.is_file():
        return None
    with train_csv.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "fps" not in rows[0]:
        return None
    return sum(int(r["episode_length"]) / float(r["fps"]) for r in rows) / 3600


def collect(root: Path, dest: Path) -> list[Path]:
    """Returns the finished runs copied now, as paths relative to `root`."""
    copied = []
    for run in finished_runs(root):
        rel = run.relative_to(root)
        target = dest / rel
        marker = next(run / m for m in MARKERS if (run / m).exists())
        if (target / marker.name).exists() and filecmp.cmp(marker, target / marker.name, False):
            continue
        target.mkdir(parents=True, exist_ok=True)
        for name in SMALL:
            if (run / name).exists():
                shutil.copy2(run / name, target / name)
        copied.append(rel)
    return copied


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path, help="the runs' directory (below root_dir)")
    p.add_argument("dest", type=Path, help="where their small outputs go, e.g. results/<grid>/runs")
    p.add_argument("--expect", type=int, default=None, help="the grid's number of runs")
    args = p.parse_args(argv)
    if not args.root.is_dir():
        sys.exit(f"collect_runs: error: {args.root} is not a directory")
    copied = collect(args.root, args.dest)
    runs = [r.relative_to(args.dest) for r in finished_runs(args.dest)]  # what is committed
    stages = Counter(r.parts[0] for r in runs)
    total = f" of {args.expect}" if args.expect else ""
    lines = [f"# Finished runs: {len(runs)}{total}", ""]
    lines += [f"- `{stage}/`: {n}" for stage, n in sorted(stages.items())]
    hours = {r: training_hours(args.dest / r / "train.csv") for r in runs}
    lines += ["", "| run | hours |", "|---|---|"]
    lines += [f"| {r} | {'' if h is None else f'{h:.2f}'} |" for r, h in hours.items()]
    known = [h for h in hours.values() if h is not None]
    lines += [
        "",
        f"Time so far: {sum(known):.1f} h of one core (each run's episode frames over its "
        "logged FPS, summed over train.csv: its wall-clock time with evaluations and resumes, "
        "without what stops lost after a checkpoint; the grid runs two side by side).",
        "",
    ]
    problems = {r: continuity_problem(args.dest / r / "train.csv") for r in runs}
    continuous = sum(why is None for why in problems.values())
    lines += [
        f"{continuous} of {len(runs)} runs' train.csv read as one continuous run (episodes 1, "
        "2, … once each, frames adding up), resumes included (`continuity_problem`).",
        "",
    ]
    args.dest.mkdir(parents=True, exist_ok=True)
    (args.dest / "COUNT.md").write_text("\n".join(lines))
    print(f"collect_runs: {len(runs)}{total} finished, {len(copied)} copied now")
    for r in copied:
        print(f"  {r}")
    for r, why in problems.items():
        if why is not None:
            print(f"collect_runs: {r}: train.csv is not one continuous run: {why}", file=sys.stderr)
    # The point is to commit them: say so at once if git would silently leave them out.
    try:
        ignored = subprocess.run(["git", "check-ignore", "-q", "COUNT.md"], cwd=args.dest,
                                 capture_output=True).returncode == 0  # fmt: skip
    except FileNotFoundError:  # no git: nothing to check
        ignored = False
    if ignored:
        sys.exit(f"collect_runs: error: {args.dest} is ignored by git (.gitignore): "
                 "nothing copied there can be committed")  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1:])
