"""Rerun committed runs of a grid from their commands and check that they match (issue 13: "a
few runs are rerun from their commands and must match their committed scores on CPU").

    python scripts/rerun.py efficiency_quadruped results/efficiency_quadruped/runs \
        finetune/quadruped_walk/rnd/pt100000/seed0 --root /tmp/rerun torch_threads=1

Each RUN is a path below the committed directory (as `scripts/collect_runs.py` filed it). The
commands are the grid's own (`selfref sweep <grid> --dry-run` prints them), with `root_dir` set
to `--root` and the key=value overrides the grid ran with; a finetune whose snapshot is not
under `--root` yet gets its pretraining run first (snapshots are never committed). Each run
then goes through `selfref <phase>` in a process of its own, and its train.csv, eval.csv and
score are compared with the committed ones cell for cell, the wall-clock columns aside. Exit
status 1 when a run differs (the first differing cell is named), 0 when all match.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from pathlib import Path

#: Columns that time the machine, not the run (as scripts/equivalence.py leaves them out).
CLOCK = re.compile(r"^(fps|total_time|time/.*|.*_ms)$")
COMPARED = ("train.csv", "eval.csv")


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if not CLOCK.match(k)} for r in csv.DictReader(f)]


#: Settings that name where a run lives, not what it computes.
PLACES = ("root_dir", "run_dir", "pretrain_dir")


def settings(path: Path) -> dict[str, object]:
    """config.yaml flattened to dotted keys, without the paths."""
    import yaml

    flat: dict[str, object] = {}

    def walk(node: object, prefix: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        else:
            flat[prefix[:-1]] = node

    walk(yaml.safe_load(path.read_text()), "")
    return {k: v for k, v in flat.items() if k not in PLACES}


def difference(committed: Path, rerun: Path) -> str | None:
    """The first way `rerun`'s outputs differ from `committed`'s (None when they match): each
    CSV cell as written (floats as repr writes them, so equal means bit-equal), and the score."""
    if (committed / "config.yaml").exists() and (rerun / "config.yaml").exists():
        a, b = settings(committed / "config.yaml"), settings(rerun / "config.yaml")
        # A key only the rerun has is a setting added since, at its default (the old behaviour).
        changed = sorted(k for k in a if a[k] != b.get(k))
        if changed:
            k = changed[0]
            return f"config.yaml: {k}={b.get(k)!r}, committed {a.get(k)!r} (set it as the grid ran)"
    for name in COMPARED:
        if not (committed / name).exists():
            continue
        if not (rerun / name).exists():
            return f"the rerun wrote no {name}"
        a, b = rows(committed / name), rows(rerun / name)
        if len(a) != len(b):
            return f"{name}: {len(b)} rows, committed {len(a)}"
        for i, (ra, rb) in enumerate(zip(a, b, strict=True), 1):
            if ra.keys() != rb.keys():
                return f"{name} row {i}: columns {sorted(set(ra) ^ set(rb))} in only one"
            for key, value in ra.items():
                if rb[key] != value:
                    return f"{name} row {i} ({key}): {rb[key]}, committed {value}"
    if (committed / "result.json").exists():
        if not (rerun / "result.json").exists():
            return "the rerun wrote no result.json"
        a, b = (json.loads((d / "result.json").read_text())["score"] for d in (committed, rerun))
        if a != b:
            return f"score {b!r}, committed {a!r}"
    return None


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("grid", help="the grid the runs belong to, e.g. efficiency_quadruped")
    p.add_argument("committed", type=Path, help="where they were committed: results/<grid>/runs")
    p.add_argument("runs", nargs="+", help="runs below it, e.g. pretrain/quadruped/rnd/seed0")
    p.add_argument("--root", type=Path, required=True, help="root_dir for the reruns")
    args, overrides = p.parse_known_args(argv)
    bad = [o for o in overrides if "=" not in o or o.startswith("root_dir=")]
    if bad:
        sys.exit(f"rerun: error: {bad[0]!r} is not a key=value override (root_dir is --root)")
    missing = [r for r in args.runs if not (args.committed / r).is_dir()]
    if missing:
        sys.exit(f"rerun: error: no committed run {args.committed / missing[0]}")

    from selfref import sweep  # after the argument checks: it imports torch and Hydra

    root = args.root.resolve()
    plan = sweep.plan(args.grid, [f"root_dir={root}", *overrides])
    by_dir = {run.run_dir.resolve(): run for run in plan.runs}
    producers = {path.resolve(): run for run in plan.runs for path in run.produces}
    todo: list[tuple[str, sweep.Run]] = []
    for rel in args.runs:
        run = by_dir.get((root / plan.grid / rel).resolve())
        if run is None:
            sys.exit(f"rerun: error: {rel} is not a run of {plan.grid} (selfref sweep --dry-run)")
        if run.snapshot is not None and not run.snapshot.exists():
            todo.append(("for its snapshot", producers[run.snapshot.resolve()]))
        todo.append(("", run))
    failed = 0
    reasons: dict[sweep.Run, str] = {}
    for why, run in todo:  # a snapshot two finetunes share is made once
        reasons.setdefault(run, why)
    for run, why in reasons.items():
        print(f"rerun: {run.command()}  {why}".rstrip(), flush=True)
        if run.done:
            print(f"rerun: {run.run_dir} is finished already: compared as it is", flush=True)
        elif sweep.run_process(run, sweep.log_path(run)) != 0:
            sys.exit(f"rerun: error: the run failed; its log: {sweep.log_path(run)}")
        rel = run.run_dir.resolve().relative_to(root / plan.grid)
        if not (args.committed / rel).is_dir():
            continue  # a pretraining run that was not asked for and is not committed
        found = difference(args.committed / rel, run.run_dir)
        print(f"rerun: {rel}: {'matches the committed run' if found is None else found}")
        failed += found is not None
    if failed:
        sys.exit(f"rerun: {failed} run(s) differ from their committed outputs")


if __name__ == "__main__":
    main(sys.argv[1:])
