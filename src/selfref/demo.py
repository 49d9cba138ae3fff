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

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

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


def run_demo(extra: list[str]) -> dict[str, dict]:
    start = time.perf_counter()
    common = [*DEMO_OVERRIDES, *extra]
    task = "point_mass_maze_reach_top_left"
    pretrain = _workspace(
        "pretrain",
        [
            "agent=rnd",
            "domain=point_mass_maze",
            f"num_train_frames={PRETRAIN_FRAMES}",
            f"snapshots=[{PRETRAIN_FRAMES}]",
            *common,
        ],
    )
    print(f"selfref demo: 1/3 pretraining RND on point_mass_maze ({PRETRAIN_FRAMES:,} frames)")
    pretrain.run()
    finetune_common = [
        f"task={task}",
        f"num_train_frames={FINETUNE_FRAMES}",
        "eval_every_frames=5000",
        "num_eval_episodes=5",
        *common,
    ]
    runs = {}
    print(f"selfref demo: 2/3 finetuning RND on {task} ({FINETUNE_FRAMES:,} frames)")
    rnd = _workspace("finetune", ["agent=rnd", f"snapshot_ts={PRETRAIN_FRAMES}", *finetune_common])
    runs["rnd"] = {"result": rnd.run(), "run_dir": str(rnd.run_dir)}
    print(f"selfref demo: 3/3 DDPG from scratch on {task} ({FINETUNE_FRAMES:,} frames)")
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
    summary = Path(OmegaConf.to_container(_root(common))["root_dir"]) / "demo_summary.json"
    summary.parent.mkdir(parents=True, exist_ok=True)
    summary.write_text(json.dumps(runs, indent=2) + "\n")
    print(f"  summary:          {summary}")
    print("  TensorBoard:      tensorboard --logdir " + str(summary.parent))
    return runs


def _root(overrides: list[str]) -> OmegaConf:
    root = "runs/demo"
    for item in overrides:
        if item.startswith("root_dir="):
            root = item.split("=", 1)[1]
    return OmegaConf.create({"root_dir": root})
