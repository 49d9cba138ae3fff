"""Record, or compare, what a fixed set of tiny seeded runs log: the check that a refactor left
behaviour unchanged (issue 14). On CPU with one torch thread a seeded run is deterministic, so
two recordings of the same code agree cell for cell, and a refactor that changes nothing the
runs compute must too.

    python scripts/equivalence.py record results/equivalence/before.json [--root DIR]
    python scripts/equivalence.py compare results/equivalence/before.json after.json

The runs: pretraining of knowledge- (RND), data- (APT, ProtoRL) and competence-based (DIAYN,
APS) methods, each plain and with Self-Reference, on point_mass_maze, then a finetune from each
snapshot, and DDPG / DDPG + SR from scratch. Then RND and RND + SR at the efficiency grid's
sizes (quadruped, hidden 256, batch 512; 3000 frames, 1000 of them seed frames) and a finetune
from the SR snapshot with the forgetting probes: a product's summation order can depend on its
shape, so a change can keep the tiny runs identical and still move the grid's floats (two did,
2026-12-25: docs/results.md). Every train.csv and eval.csv cell is recorded as written (floats
as repr writes them) except the wall-clock ones (fps, time, ms).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

TASK = "point_mass_maze_reach_top_left"
#: Tiny networks and buffers (tests/conftest.py's TINY and TINY_SR).
COMMON = [
    "ddpg.hidden_dim=32",
    "ddpg.batch_size=32",
    "num_seed_frames=500",
    "replay.capacity=20000",
    "tensorboard=false",
    "device=cpu",
    "torch_threads=1",
    "action_repeat=2",
]
SR = [
    "sr=on",
    "sr.window=600",
    "sr.ppo.num_steps=128",
    "sr.ppo.update_epochs=2",
    "sr.ppo.num_minibatches=4",
    "sr.ref_dim=16",
    "sr.heads=2",
]
#: Knowledge- (RND), data- (APT, ProtoRL: its queue) and competence-based (DIAYN; APS: its task
#: regression, which fits after `num_init_steps` finetuning transitions) methods.
METHODS = {
    "rnd": ["agent.rep_dim=16"],
    "apt": ["agent.rep_dim=16"],
    "proto": [
        "agent.pred_dim=16",
        "agent.proj_dim=16",
        "agent.num_protos=16",
        "agent.queue_size=64",
    ],
    "diayn": [],
    "aps": ["agent.num_init_steps=200"],
}
#: Wall-clock columns: they differ between any two runs.
CLOCK = re.compile(r"^(fps|total_time|time/.*|.*_ms)$")


def runs() -> list[tuple[str, list[str]]]:
    """(name, `selfref` arguments) in the order they must run (pretraining before finetuning)."""
    out = []
    for method, extra in METHODS.items():
        for sr in (False, True):
            args = [f"agent={method}", *COMMON, *extra, *(SR if sr else [])]
            name = f"{method}{'_sr' if sr else ''}"
            out.append((f"pretrain/{name}", ["pretrain", "domain=point_mass_maze",
                        "num_train_frames=2000", "snapshots=[2000]", *args]))  # fmt: skip
            out.append((f"finetune/{name}", ["finetune", f"task={TASK}", "snapshot_ts=2000",
                        "num_train_frames=2000", "eval_every_frames=1000",
                        "num_eval_episodes=2", *args]))  # fmt: skip
    for sr in (False, True):
        out.append((f"finetune/ddpg{'_sr' if sr else ''}", ["finetune", "agent=ddpg",
                    f"task={TASK}", "num_train_frames=2000", "eval_every_frames=1000",
                    "num_eval_episodes=2", *COMMON, *(SR if sr else [])]))  # fmt: skip
    # The efficiency grid's networks, batch and states (its settings but the length and seed
    # frames); the SR rollout is halved so that the query module steps within the run.
    grid = ["num_seed_frames=1000", "num_train_frames=3010", "tensorboard=false", "device=cpu",
            "torch_threads=1"]  # fmt: skip
    grid_sr = ["sr=on", "sr.ppo.num_steps=1024"]
    for sr in (False, True):
        name = f"pretrain/rnd{'_sr' if sr else ''}_quadruped"
        out.append((name, ["pretrain", "agent=rnd", "domain=quadruped", "snapshots=[3000]",
                           *grid, *(grid_sr if sr else [])]))  # fmt: skip
    out.append(("finetune/rnd_sr_quadruped", ["finetune", "agent=rnd", "task=quadruped_walk",
                "snapshot_ts=3000", "forgetting=true", "eval_every_frames=3000",
                "num_eval_episodes=1", *grid, *grid_sr]))  # fmt: skip
    return out


def read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [
            {k: v for k, v in row.items() if not CLOCK.match(k) and v != ""}
            for row in csv.DictReader(f)
        ]


def record(out: Path, root: Path) -> None:
    result: dict[str, dict[str, list[dict[str, str]]]] = {}
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    for name, args in runs():
        argv = [sys.executable, "-m", "selfref", *args, f"root_dir={root}"]
        argv.append(f"run_dir={root}/{name}")
        if args[0] == "finetune" and "agent=ddpg" not in args:
            ts = next(a.split("=", 1)[1] for a in args if a.startswith("snapshot_ts="))
            snapshot = root / name.replace("finetune/", "pretrain/") / f"snapshots/snapshot_{ts}.pt"
            argv.append(f"snapshot={snapshot}")
        print(f"[equivalence] {name}", flush=True)
        proc = subprocess.run(argv, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            sys.exit(f"{name} failed:\n{proc.stderr[-2000:]}")
        run = root / name
        result[name] = {"train": read_rows(run / "train.csv"), "eval": read_rows(run / "eval.csv")}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    cells = sum(len(r) for run in result.values() for rows in run.values() for r in rows)
    print(f"[equivalence] {len(result)} runs, {cells} cells -> {out}")


def compare(a_path: Path, b_path: Path) -> int:
    a, b = json.loads(a_path.read_text()), json.loads(b_path.read_text())
    differ = 0
    for name in sorted(set(a) | set(b)):
        if name not in a or name not in b:
            print(f"{name}: only in {a_path if name in a else b_path}")
            differ += 1
            continue
        first = None
        for kind in ("train", "eval"):
            ra, rb = a[name][kind], b[name][kind]
            if len(ra) != len(rb):
                first = f"{kind}.csv has {len(ra)} vs {len(rb)} rows"
                break
            for i, (x, y) in enumerate(zip(ra, rb, strict=True)):
                keys = sorted(set(x) | set(y))
                bad = [k for k in keys if x.get(k) != y.get(k)]
                if bad:
                    k = bad[0]
                    first = f"{kind}.csv row {i} {k}: {x.get(k)} vs {y.get(k)} ({len(bad)} cells)"
                    break
            if first:
                break
        print(f"{name}: {'identical' if first is None else 'DIFFERS, ' + first}")
        differ += first is not None
    print(f"{len(set(a) | set(b)) - differ} identical, {differ} different")
    return 1 if differ else 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="run the fixed runs and record what they log")
    rec.add_argument("out", type=Path)
    rec.add_argument("--root", type=Path, help="where the runs go (default: a temp dir)")
    cmp_ = sub.add_parser("compare", help="compare two recordings cell by cell")
    cmp_.add_argument("a", type=Path)
    cmp_.add_argument("b", type=Path)
    args = parser.parse_args()
    if args.command == "compare":
        sys.exit(compare(args.a, args.b))
    if args.root is not None:
        record(args.out, args.root)
        return
    with tempfile.TemporaryDirectory(prefix="selfref-equivalence-") as tmp:
        record(args.out, Path(tmp))


if __name__ == "__main__":
    main()
