"""Rerun committed runs of a grid from their commands and check that they match (issue 13: "a
few runs are rerun from their commands and must match their committed scores on CPU").

    python scripts/rerun.py efficiency_quadruped results/efficiency_quadruped/runs \
        finetune/quadruped_walk/rnd/pt100000/seed0 --root /tmp/rerun torch_threads=1

Each RUN is a path below the committed directory (as `scripts/collect_runs.py` filed it:
below root_dir, or below root_dir/<grid> for grids filed there). The commands are the grid's
own (`selfref sweep <grid> --dry-run` prints them), with `root_dir` set to `--root` and the
key=value overrides the grid ran with; a finetune whose snapshot is not under `--root` yet gets
its pretraining run first (snapshots are never committed). Before anything runs, each run's
composed settings are checked against its committed config.yaml (a forgotten override is one
line, not hours of rerun). Each run then goes through `selfref <phase>` in a process of its
own, and its config.yaml, train.csv, eval.csv and score are compared with the committed ones
cell for cell, the wall-clock columns aside. Exit status 1 when a run differs (the first
difference is named), 0 when all match.

`--frames N` reruns only each named run's first N frames (`stop_at_frame=N`: the run itself,
its schedules planned for its full length, stopped there) and compares the train.csv and
eval.csv rows up to frame N: minutes instead of hours. A snapshot a finetune needs is still
made by its pretraining in full.

    python scripts/rerun.py efficiency_quadruped results/efficiency_quadruped/runs \
        pretrain/quadruped/rnd_sr/seed0 --root /tmp/rerun --frames 12010 torch_threads=1

`--measure KEY=VALUE` adds a setting that only measures (MEASURES: `forgetting_own_retrieval`,
the split of the SR KL) to the named runs; the comparison leaves it and its columns out, so the
rerun both checks the run and records the measure.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import sys
from pathlib import Path

#: Columns that time the machine, not the run (as scripts/equivalence.py leaves them out).
CLOCK = re.compile(r"^(fps|total_time|time/.*|.*_ms)$")
COMPARED = ("train.csv", "eval.csv")


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if not CLOCK.match(k)} for r in csv.DictReader(f)]


#: Settings that name where a run lives or when it stops (`--frames`), not what it computes.
PLACES = ("root_dir", "run_dir", "pretrain_dir", "stop_at_frame")
#: Settings that only measure (`--measure`), with the train.csv columns they add: a rerun with
#: one must still match, those columns aside (each is tested to leave the run unchanged).
MEASURES = {"forgetting_own_retrieval": ("forget/kl_own", "forget/kl_refs")}
#: What a run must have for each measure (checked before anything runs).
NEEDS = {"forgetting_own_retrieval": {"phase": "finetune", "forgetting": True, "sr.enabled": True}}


def flatten(node: object, prefix: str = "") -> dict[str, object]:
    """A nested config as {dotted key: leaf}."""
    if not isinstance(node, dict):
        return {prefix[:-1]: node}
    flat: dict[str, object] = {}
    for k, v in node.items():
        flat.update(flatten(v, f"{prefix}{k}."))
    return flat


def settings(path: Path) -> dict[str, object]:
    """config.yaml flattened to dotted keys, without the paths."""
    import yaml

    return {k: v for k, v in flatten(yaml.safe_load(path.read_text())).items() if k not in PLACES}


def difference(
    committed: Path, rerun: Path, frames: int | None = None, measures: tuple[str, ...] = ()
) -> str | None:
    """The first way `rerun`'s outputs differ from `committed`'s (None when they match): each
    CSV cell as written (floats as repr writes them, so equal means bit-equal), and the score.
    With `frames`, only the CSV rows up to that frame (a rerun's first frames, `--frames`);
    `measures` (MEASURES' keys the rerun set) and their columns are left out."""
    added = {column for key in measures for column in MEASURES[key]}
    if (committed / "config.yaml").exists() and (rerun / "config.yaml").exists():
        a, b = settings(committed / "config.yaml"), settings(rerun / "config.yaml")
        # A key only the rerun has is a setting added since, at its default (the old behaviour).
        changed = sorted(k for k in a if a[k] != b.get(k) and k not in measures)
        if changed:
            k = changed[0]
            return f"config.yaml: {k}={b.get(k)!r}, committed {a.get(k)!r} (set it as the grid ran)"
    for name in COMPARED:
        if not (committed / name).exists():
            continue
        if not (rerun / name).exists():
            return f"the rerun wrote no {name}"
        a, b = rows(committed / name), rows(rerun / name)
        b = [{k: v for k, v in r.items() if k not in added} for r in b]
        if frames is not None:
            a, b = ([r for r in x if float(r["frame"]) <= frames] for x in (a, b))
        if len(a) != len(b):
            return f"{name}: {len(b)} rows, committed {len(a)}"
        for i, (ra, rb) in enumerate(zip(a, b, strict=True), 1):
            if ra.keys() != rb.keys():
                return f"{name} row {i}: columns {sorted(set(ra) ^ set(rb))} in only one"
            for key, value in ra.items():
                if rb[key] != value:
                    return f"{name} row {i} ({key}): {rb[key]}, committed {value}"
    if frames is None and (committed / "result.json").exists():
        if not (rerun / "result.json").exists():
            return "the rerun wrote no result.json"
        a, b = (json.loads((d / "result.json").read_text())["score"] for d in (committed, rerun))
        if a != b:
            return f"score {b!r}, committed {a!r}"
    return None


def planned_settings(run: object) -> dict[str, object]:
    """The run's config as its command composes it (what its config.yaml will hold), flattened;
    {} where it cannot be composed here."""
    import yaml
    from omegaconf import OmegaConf

    from selfref import sweep

    try:
        text = OmegaConf.to_yaml(sweep.run_config(run), resolve=True)  # type: ignore[arg-type]
    except Exception:  # e.g. an interpolation only a Hydra app resolves: checked afterwards
        return {}
    return flatten(yaml.safe_load(text))


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("grid", help="the grid the runs belong to, e.g. efficiency_quadruped")
    p.add_argument("committed", type=Path, help="where they were committed: results/<grid>/runs")
    p.add_argument("items", nargs="+", metavar="RUN|key=value",
                   help="runs below COMMITTED (pretrain/quadruped/rnd/seed0) and the overrides "
                        "the grid ran with (torch_threads=1)")  # fmt: skip
    p.add_argument("--root", type=Path, required=True, help="root_dir for the reruns")
    p.add_argument("--frames", type=int, metavar="N",
                   help="rerun only the named runs' first N frames and compare their rows up "
                        "to frame N")  # fmt: skip
    p.add_argument("--measure", action="append", default=[], metavar="KEY=VALUE",
                   help=f"a setting that only measures, for the named runs: {', '.join(MEASURES)} "
                        "(its columns are left out of the comparison)")  # fmt: skip
    args, rest = p.parse_known_args(argv)  # items after --root come back here
    if any(r.startswith("-") for r in rest):
        p.error(f"unrecognized arguments: {' '.join(r for r in rest if r.startswith('-'))}")
    runs = [i for i in [*args.items, *rest] if "=" not in i]
    overrides = [i for i in [*args.items, *rest] if "=" in i]
    placed = [o for o in overrides if o.split("=", 1)[0].lstrip("+~").endswith("root_dir")]
    if placed:
        sys.exit(f"rerun: error: {placed[0]!r}: the reruns' root_dir is --root")
    if not runs:
        sys.exit("rerun: error: name at least one committed run, e.g. pretrain/quadruped/rnd/seed0")
    if args.frames is not None and args.frames < 1:
        sys.exit(f"rerun: error: --frames {args.frames}: a number of frames >= 1")
    if any(o.split("=", 1)[0].lstrip("+~") == "stop_at_frame" for o in overrides):
        sys.exit("rerun: error: stop_at_frame is set by --frames")
    measures: list[str] = []
    for item in args.measure:
        key = item.split("=", 1)[0]
        if "=" not in item or key not in MEASURES:
            sys.exit(f"rerun: error: --measure {item!r}: one of {', '.join(MEASURES)} as KEY=VALUE")
        measures.append(key)
    missing = [r for r in runs if not (args.committed / r).is_dir()]
    if missing:
        sys.exit(f"rerun: error: no committed run {args.committed / missing[0]}")

    from selfref import sweep  # after the argument checks: it imports torch and Hydra

    # Absolute, not resolved: a symlink under --root stays where the plan puts it.
    root = Path(os.path.abspath(args.root))
    plan = sweep.plan(args.grid, [f"root_dir={root}", *overrides])
    # Grids file their runs under root_dir/<grid>/ (efficiency_quadruped) or root_dir/ (main).
    by_rel: dict[Path, sweep.Run] = {}
    for run in plan.runs:
        rel = Path(os.path.abspath(run.run_dir)).relative_to(root)
        by_rel[rel] = run
        if rel.parts[0] == plan.grid:
            by_rel[Path(*rel.parts[1:])] = run
    committed_rel = {id(run): rel for rel, run in by_rel.items() if (args.committed / rel).is_dir()}
    producers = {os.path.abspath(path): run for run in plan.runs for path in run.produces}
    todo: list[tuple[str, sweep.Run]] = []
    for rel in runs:
        run = by_rel.get(Path(rel))
        if run is None:
            sys.exit(f"rerun: error: {rel} is not a run of {plan.grid} (selfref sweep --dry-run)")
        if run.snapshot is not None and not run.snapshot.exists():
            producer = producers.get(os.path.abspath(run.snapshot))
            if producer is None:
                sys.exit(
                    f"rerun: error: {rel} needs {run.snapshot}, which no run of {plan.grid} "
                    "writes: name the whole grid, or put the snapshot there"
                )
            todo.append(("for its snapshot", producer))
        if measures:  # a run the measure does not fit fails at once, not after its pretraining
            planned = planned_settings(run)
            for key in measures:
                for need, value in NEEDS[key].items():
                    have = planned.get(need)
                    if have != value:
                        sys.exit(f"rerun: error: --measure {key}: {rel} has {need}={have!r}, "
                                 f"the measure needs {need}={value}")  # fmt: skip
        extra = [*args.measure]
        if args.frames is not None:  # the named run itself, stopped at that frame
            extra.append(f"stop_at_frame={args.frames}")
        for item in extra:
            changed = run.with_override(item)
            if id(run) in committed_rel:
                committed_rel[id(changed)] = committed_rel[id(run)]
            run = changed
        todo.append(("", run))
    if args.frames is not None:
        cut = {r.key for why, r in todo if not why}
        full = [r for why, r in todo if why and r.key in cut]
        if full:
            sys.exit(f"rerun: error: --frames: {full[0].run_dir} makes a snapshot another named "
                     "run needs, so it must run in full: rerun them separately")  # fmt: skip
    reasons: dict[sweep.Run, str] = {}
    for why, run in todo:  # a snapshot two finetunes share is made once
        reasons.setdefault(run, why)
    # The settings first: a forgotten override found after hours of rerunning is hours lost.
    for run in reasons:
        if id(run) not in committed_rel or run.done:
            continue
        old = settings(args.committed / committed_rel[id(run)] / "config.yaml")
        new = planned_settings(run)
        changed = [k for k in old if k in new and old[k] != new[k] and k not in measures]
        # A setting the committed run did not have ran at its default: setting it is a change.
        for item in overrides:
            key = item.split("=", 1)[0].lstrip("+~").removeprefix(f"{run.phase}.")
            if key not in old and any(k == key or k.startswith(f"{key}.") for k in new):
                sys.exit(f"rerun: error: {committed_rel[id(run)]} ran before {key} existed (at "
                         f"its default): leave {item!r} out")  # fmt: skip
        if changed:
            k = changed[0]
            sys.exit(
                f"rerun: error: {committed_rel[id(run)]} ran with {k}={old[k]!r}, the rerun "
                f"would have {new[k]!r}: pass {k}={old[k]}"
            )
    failed = 0
    for run, why in reasons.items():
        print(f"rerun: {run.command()}  {why}".rstrip(), flush=True)
        if run.done:
            print(f"rerun: {run.run_dir} is finished already: compared as it is", flush=True)
        elif sweep.run_process(run, sweep.log_path(run)) != 0:
            sys.exit(f"rerun: error: the run failed; its log: {sweep.log_path(run)}")
        rel = committed_rel.get(id(run))
        if rel is None:
            continue  # a pretraining run that was not asked for and is not committed
        frames = args.frames if run.sets("stop_at_frame") else None
        found = difference(args.committed / rel, run.run_dir, frames, tuple(measures))
        same = "matches the committed run" + (f" up to frame {frames:,}" if frames else "")
        print(f"rerun: {rel}: {same if found is None else found}")
        failed += found is not None
    if failed:
        sys.exit(f"rerun: {failed} run(s) differ from their committed outputs")


if __name__ == "__main__":
    main(sys.argv[1:])
