"""Training speed of `selfref pretrain agent=rnd` at the paper's settings, with its floor.

For each domain, in one process and one run:
  * env step time (random actions, resets included),
  * one DDPG+RND update (batch 512, hidden 256) on a replay filled by random play,
  * steady-state FPS of the real training loop after the seed frames (the `fps` column of
    train.csv for episodes wholly past the seed frames),
and the ratio of the achieved frame time to the floor `env step + update / update_every`:
everything above 1 is loop, acting, buffer and logging overhead.

    python benchmarks/train_speed.py                       # walker and quadruped, ~4 min
    python benchmarks/train_speed.py --domains walker --episodes 3 --matmul-precision medium

URLB's own code pretrains RND on walker at ~29 FPS on the 2-core reference machine
(DEVELOPERS.md); the table reports our FPS against that figure.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from hydra import compose, initialize_config_dir

from selfref import envs
from selfref.cli import CONFIG_PATH
from selfref.train.workspace import Workspace

URLB_WALKER_RND_FPS = 29.0


def env_step_time(domain: str, steps: int) -> float:
    env = envs.make(envs.PRIMAL_TASK[domain], seed=0)
    rng = np.random.default_rng(0)
    env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        if env.step(rng.uniform(-1, 1, env.action_dim).astype(np.float32)).last():
            env.reset()
    return (time.perf_counter() - start) / steps


def loop_and_update(domain: str, episodes: int, updates: int, overrides: list[str]) -> dict:
    with (
        tempfile.TemporaryDirectory() as tmp,
        initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"),
    ):
        seed_frames = 4000
        cfg = compose(
            config_name="pretrain",
            overrides=[
                "agent=rnd",
                f"domain={domain}",
                f"num_seed_frames={seed_frames}",
                f"num_train_frames={seed_frames + episodes * 1000}",
                "snapshots=[]",
                "checkpoint_every_frames=0",
                "tensorboard=true",
                f"root_dir={tmp}",
                *overrides,
            ],
        )
        ws = Workspace(cfg, Path(tmp) / "run")
        t0 = time.perf_counter()
        ws.run()
        wall = time.perf_counter() - t0
        train = pd.read_csv(ws.run_dir / "train.csv")
        steady = train[train["frame"] > seed_frames + 1000]  # episodes wholly past the seeds
        fps = float(len(steady) * 1000 / (steady["fps"].rdiv(1000).sum()))
        # One update, timed on the run's own agent and replay (warm caches, real data).
        agent, replay = ws.agent, ws.replay
        batch_size = cfg.ddpg.batch_size
        for _ in range(5):
            agent.update(replay.sample(batch_size), 10**6, True)
        start = time.perf_counter()
        for _ in range(updates):
            agent.update(replay.sample(batch_size), 10**6, True)
        update = (time.perf_counter() - start) / updates
        start = time.perf_counter()
        for _ in range(updates):
            replay.sample(batch_size)
        sample = (time.perf_counter() - start) / updates
        return {
            "fps": fps,
            "update_s": update,
            "sample_s": sample,
            "update_every": cfg.ddpg.update_every_steps,
            "wall_s": wall,
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domains", nargs="+", default=["walker", "quadruped"])
    parser.add_argument("--episodes", type=int, default=5, help="timed episodes after seeding")
    parser.add_argument("--updates", type=int, default=100)
    parser.add_argument("--env-steps", type=int, default=5000)
    parser.add_argument("--matmul-precision", default="highest")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/train_speed.json"))
    args = parser.parse_args()

    rows = []
    for domain in args.domains:
        env_s = env_step_time(domain, args.env_steps)
        m = loop_and_update(
            domain, args.episodes, args.updates, [f"matmul_precision={args.matmul_precision}"]
        )
        floor = env_s + m["update_s"] / m["update_every"]
        achieved = 1.0 / m["fps"]
        rows.append(
            {
                "domain": domain,
                "fps": m["fps"],
                "env_step_ms": env_s * 1e3,
                "update_ms": m["update_s"] * 1e3,
                "sample_ms": m["sample_s"] * 1e3,
                "floor_ms": floor * 1e3,
                "frame_ms": achieved * 1e3,
                "overhead_ratio": achieved / floor,
                "vs_urlb_walker": m["fps"] / URLB_WALKER_RND_FPS,
            }
        )
        print(f"{domain}: {rows[-1]}", flush=True)

    table = pd.DataFrame(rows)
    print()
    print(
        f"matmul_precision={args.matmul_precision}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, {platform.processor() or platform.machine()}"
    )
    print(markdown(table))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "command": " ".join(sys.argv),
                "matmul_precision": args.matmul_precision,
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "rows": rows,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"\nwritten: {args.out}")


def markdown(table: pd.DataFrame) -> str:
    cells = [[f"{v:.2f}" if isinstance(v, float) else str(v) for v in row] for row in table.values]
    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in cells])


if __name__ == "__main__":
    main()
