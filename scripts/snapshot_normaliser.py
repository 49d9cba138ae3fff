"""The forgetting measure's second normaliser, for finetuning runs with `forgetting=true`.

    python scripts/snapshot_normaliser.py /work/runs/efficiency/efficiency_quadruped \
        --out results/efficiency_quadruped/snapshot_normaliser.csv      # --episodes 10

The primary normaliser (`forgetting.pretrain_intr_return`) is the mean intrinsic return of the
pretraining episodes, each scored by the reward model of its own moment, while the 10k numerator
is scored by the snapshot's frozen model; RND's reward falls as its predictor learns, so the two
are not on one scale (docs/fidelity.md, "Forgetting measures"). This one is the pretrained
policy's own intrinsic return under the snapshot's model: for each run directory under ROOT
with a finetuning config.yaml and `forgetting=true`, the run's agent is built as its finetuning
starts (the snapshot loaded: the pretrained actor, with SR its query module and memory), plays
`--episodes` episodes on the run's task with the run's exploration noise (env seed: the run's
+ 20000, apart from its training and evaluation envs), and each episode is scored when it ends
by the snapshot's reward model, as the 10k numerator is. Nothing of the run is read but its
config and its snapshot, nor written; a CSV row per run, with the run's `intr_return` over
this normaliser where the run has finished.

Snapshots are never committed, so a machine may lack some (a grid's arms pretrained on machines
since lost). `--update` keeps the snapshot's figures of those runs' rows from the existing --out
file (their result.json's columns read again, so a run finished since gets them) and computes
the others; without it a missing snapshot is an error and nothing is written.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import tempfile
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from selfref import envs
from selfref.errors import SnapshotNotFound
from selfref.train.forgetting import policy_intrinsic_returns
from selfref.train.workspace import Workspace

FIELDS = [
    "agent",
    "sr",
    "task",
    "seed",
    "pretrain_frames",
    "sr_mode",
    "run_name",
    "hidden_dim",
    "episodes",
    "snapshot_intr_return",
    "snapshot_intr_return_se",
    "pretrain_intr_return",
    "intr_return",
    "intr_return_norm",
    "intr_return_norm_snapshot",
]


def snapshot_intrinsic_returns(cfg: DictConfig, episodes: int) -> list[float]:
    """The pretrained policy's intrinsic returns under its snapshot's reward model, for the
    finetuning run `cfg` describes (see the module doc)."""
    cfg = cfg.copy()
    cfg.tensorboard, cfg.save_video, cfg.use_wandb = False, False, False
    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace(cfg, tmp)
        if ws.pretrain or ws.snapshot is None:
            raise ValueError(f"{cfg.run_dir}: not a finetuning run from a snapshot")
        ws._build()
        seed_steps = ws.cfg.num_seed_frames // ws.action_repeat
        if ws.agent.method is not None:  # the finetuning skill, as the run's start sets it
            ws.agent.method.start_finetune(seed_steps)
        env = envs.make(ws.task, int(cfg.seed) + 20_000, ws.action_repeat)
        step = max(seed_steps, int(cfg.forgetting_step))
        return policy_intrinsic_returns(ws.agent, ws.sr, env, ws._probe_reward, episodes, step)


def mean_se(values: list[float]) -> tuple[float, float]:
    n = len(values)
    mean = sum(values) / n
    se = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1) / n) if n > 1 else math.nan
    return mean, se


def row(run_dir: Path, episodes: int) -> dict[str, object] | None:
    cfg = OmegaConf.load(run_dir / "config.yaml")
    if cfg.get("phase") != "finetune" or not cfg.get("forgetting"):
        return None
    assert isinstance(cfg, DictConfig)
    returns = snapshot_intrinsic_returns(cfg, episodes)
    mean, se = mean_se(returns)
    out: dict[str, object] = {
        "agent": cfg.agent.name,
        "sr": bool(cfg.sr.enabled),
        "task": cfg.task,
        "seed": int(cfg.seed),
        "pretrain_frames": int(cfg.snapshot_ts),
        "episodes": episodes,
        "snapshot_intr_return": mean,
        "snapshot_intr_return_se": se,
    }
    out.update(result_fields(run_dir, mean))
    return out


def result_fields(run_dir: Path, mean: float | None) -> dict[str, object]:
    """What the run's result.json adds to its row, where it has finished, with `mean` the
    snapshot normaliser."""
    result = run_dir / "result.json"
    if not result.is_file():
        return {}
    data = json.loads(result.read_text())
    # What tells the report's variants apart (SR mode, the run name's SR settings, size).
    out: dict[str, object] = {k: data.get(k) for k in ("sr_mode", "run_name", "hidden_dim")}
    forgetting = data.get("forgetting") or {}
    value = forgetting.get("intr_return")
    out["pretrain_intr_return"] = forgetting.get("pretrain_intr_return")
    out["intr_return"] = value
    out["intr_return_norm"] = forgetting.get("intr_return_norm")
    out["intr_return_norm_snapshot"] = value / mean if value is not None and mean else None
    return out


def _identity(run_dir: Path) -> dict[str, object]:
    """What names a run's row (its settings, not its results)."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    return {"agent": cfg.agent.name, "sr": bool(cfg.sr.enabled), "task": cfg.task,
            "seed": int(cfg.seed), "pretrain_frames": int(cfg.snapshot_ts)}  # fmt: skip


def _key(r: dict[str, object] | dict[str, str]) -> tuple[str, ...]:
    """A row's identity as the CSV writes it (a kept row's cells are strings)."""
    return tuple(str(r[k]) for k in ("agent", "sr", "task", "seed", "pretrain_frames"))


def _float(value: object) -> float | None:
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return None if math.isnan(out) else out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument(
        "--update", action="store_true", help="keep the --out rows of runs without a snapshot here"
    )
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes {args.episodes}: give at least 1")
    kept: dict[tuple[str, ...], dict[str, str]] = {}
    if args.update and args.out.is_file():
        with args.out.open(newline="") as f:
            kept = {_key(r): r for r in csv.DictReader(f)}
    runs = sorted(p.parent for p in args.root.rglob("config.yaml"))
    rows: list[dict[str, object]] = []
    for i, run_dir in enumerate(runs, 1):
        try:
            found = row(run_dir, args.episodes)
        except SnapshotNotFound as missing:  # the Workspace looks for it as the run starts
            old = kept.get(_key(_identity(run_dir)))
            if old is None:
                how = ("and --out has no row of it to keep" if args.update
                       else "pass --update to keep its row from an earlier --out")  # fmt: skip
                print(f"snapshot_normaliser: error: {run_dir}: its snapshot {missing.path} is "
                      f"not on this machine; {how}", file=sys.stderr)  # fmt: skip
                return 1
            # The snapshot's figures as computed where it was; the run's own from its result.
            kept_row: dict[str, object] = dict(old)
            kept_row.update(result_fields(run_dir, _float(old["snapshot_intr_return"])))
            rows.append(kept_row)
            print(f"[{i}/{len(runs)}] {run_dir}: kept from {args.out} (no snapshot here)")
            continue
        if found is not None:
            rows.append(found)
            print(f"[{i}/{len(runs)}] {run_dir}: {found['snapshot_intr_return']:.1f}", flush=True)
    if not rows:
        print(f"snapshot_normaliser: no forgetting=true finetuning run under {args.root}",
              file=sys.stderr)  # fmt: skip
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    print(f"{len(rows)} runs -> {args.out}")
    # The secondary measure per setting, all its runs pooled (tasks × seeds), as the report's
    # `all` rows are: mean ± standard error.
    groups: dict[tuple[object, object, object], list[float]] = {}
    for r in rows:
        value = _float(r.get("intr_return_norm_snapshot"))
        if value is not None:
            groups.setdefault(
                (r["agent"], str(r["sr"]) == "True", int(str(r["pretrain_frames"]))), []
            ).append(value)
    for (agent, sr, frames), values in sorted(groups.items(), key=str):
        mean, se = mean_se(values)
        name = f"{agent}{' + SR' if sr else ''} @ {frames}"
        print(f"{name}: intr_return / snapshot normaliser {mean:.3g} ± {se:.2g} ({len(values)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
