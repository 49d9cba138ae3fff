"""`selfref demo`: the main job on its small embedded default.

RND pretrains briefly on point_mass_maze, then finetunes from its snapshot on
point_mass_maze_reach_top_left, and DDPG finetunes from scratch on the same task for comparison.
It uses the same configs and loop as `selfref pretrain/finetune`; only the frame budgets are small.
Extra `key=value` arguments override both phases (e.g. `root_dir=/tmp/demo seed=1`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir

from selfref.cli import CONFIG_PATH
from selfref.train.workspace import Workspace

PRETRAIN_FRAMES = 10_000
FINETUNE_FRAMES = 10_000
DEMO_OVERRIDES = [
    "root_dir=runs/demo",
    "num_seed_frames=2000",
    "checkpoint_every_frames=0",
]


def _workspace(config: str, overrides: list[str]) -> Workspace:
    with initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"):
        cfg = compose(config_name=config, overrides=overrides)
    return Workspace(cfg, cfg.run_dir)


def run_demo(
    extra: list[str],
    pretrain_frames: int = PRETRAIN_FRAMES,
    finetune_frames: int = FINETUNE_FRAMES,
) -> dict[str, dict[str, Any]]:
    """Run the demo; `extra` overrides apply to every phase (tests pass tiny networks)."""
    start = time.perf_counter()
    common = [*DEMO_OVERRIDES, *extra]
    task = "point_mass_maze_reach_top_left"
    pretrain = _workspace(
        "pretrain",
        [
            "agent=rnd",
            "domain=point_mass_maze",
            f"num_train_frames={pretrain_frames}",
            f"snapshots=[{pretrain_frames}]",
            *common,
        ],
    )
    print(f"selfref demo: 1/3 pretraining RND on point_mass_maze ({pretrain_frames:,} frames)")
    pretrain.run()
    finetune_common = [
        f"task={task}",
        f"num_train_frames={finetune_frames}",
        f"eval_every_frames={finetune_frames // 2}",
        "num_eval_episodes=5",
        *common,
    ]
    runs: dict[str, dict[str, Any]] = {}
    print(f"selfref demo: 2/3 finetuning RND on {task} ({finetune_frames:,} frames)")
    rnd = _workspace("finetune", ["agent=rnd", f"snapshot_ts={pretrain_frames}", *finetune_common])
    runs["rnd"] = {"result": rnd.run(), "run_dir": str(rnd.run_dir)}
    print(f"selfref demo: 3/3 DDPG from scratch on {task} ({finetune_frames:,} frames)")
    ddpg = _workspace("finetune", ["agent=ddpg", *finetune_common])
    runs["ddpg"] = {"result": ddpg.run(), "run_dir": str(ddpg.run_dir)}

    minutes = (time.perf_counter() - start) / 60
    print(f"\nselfref demo finished in {minutes:.1f} min")
    print(f"  pretraining run:  {pretrain.run_dir}  (snapshots/, train.csv, tb/)")
    for name, run in runs.items():
        score = run["result"]["score"] if run["result"] else float("nan")
        print(
            f"  finetune {name:5s}:  {run['run_dir']}  score {score:.1f}  (result.json, eval.csv)"
        )
    summary = Path(pretrain.cfg.root_dir) / "demo_summary.json"
    summary.write_text(json.dumps(runs, indent=2) + "\n")
    print(f"  summary:          {summary}")
    print(f"  TensorBoard:      tensorboard --logdir {pretrain.cfg.root_dir}")
    return runs
