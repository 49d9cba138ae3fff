"""State-space coverage of reward-free pretraining on point_mass_maze (issue 3's learning evidence).

Pretrains each method for `--frames` frames (keeping the final checkpoint, whose replay holds every
visited state), then reports the fraction of a 20 × 20 grid over the ±0.3 arena visited, against a
uniform-random policy over the same number of frames, and draws the visitation maps.

    python experiments/maze_coverage.py --methods rnd apt diayn --frames 100000 torch_threads=1

Writes results/maze_coverage.{csv,png}. Runs resume if interrupted and are skipped if finished.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch

from selfref import envs

ARENA = 0.3
GRID = 20


def visited_cells(xy: np.ndarray, grid: int = GRID) -> np.ndarray:
    """(grid, grid) boolean map of the cells of [-ARENA, ARENA]² that hold a visited position."""
    cells = np.clip(((xy + ARENA) / (2 * ARENA) * grid).astype(int), 0, grid - 1)
    seen = np.zeros((grid, grid), bool)
    seen[cells[:, 1], cells[:, 0]] = True
    return seen


def random_policy_positions(frames: int, seed: int) -> np.ndarray:
    env = envs.make("point_mass_maze_reach_top_left", seed)
    rng = np.random.default_rng(seed)
    out = []
    ts = env.reset()
    for _ in range(frames):
        out.append(ts.observation[:2])
        ts = env.step(rng.uniform(-1, 1, env.action_dim).astype(np.float32))
        if ts.last():
            out.append(ts.observation[:2])
            ts = env.reset()
    return np.asarray(out)


def pretrain_positions(method: str, frames: int, seed: int, root: Path, extra: list[str]):
    run = root / "pretrain" / "point_mass_maze" / method / f"seed{seed}"
    if not (run / "summary.json").exists():
        cmd = [
            sys.executable, "-m", "selfref", "pretrain", f"agent={method}",
            "domain=point_mass_maze", f"num_train_frames={frames}", f"snapshots=[{frames}]",
            f"seed={seed}", f"root_dir={root}", "keep_checkpoint=true", *extra,
        ]  # fmt: skip
        print("$", " ".join(cmd[2:]), flush=True)
        subprocess.run(cmd, check=True)
    ckpt = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)
    return ckpt["replay"]["arrays"]["obs"].numpy()[:, :2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["rnd", "apt", "diayn"])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--root", type=Path, default=Path("runs/maze_coverage"))
    parser.add_argument("--out", type=Path, default=Path("results/maze_coverage"))
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()

    positions = {"random policy": random_policy_positions(args.frames, args.seed)}
    for method in args.methods:
        positions[method] = pretrain_positions(
            method, args.frames, args.seed, args.root, args.overrides
        )
    rows = []
    fig, axes = plt.subplots(1, len(positions), figsize=(3.2 * len(positions), 3.4))
    for ax, (name, xy) in zip(np.atleast_1d(axes), positions.items(), strict=True):
        seen = visited_cells(xy)
        rows.append({"method": name, "frames": args.frames, "seed": args.seed,
                     "coverage": float(seen.mean()), "cells": int(seen.sum())})  # fmt: skip
        ax.hist2d(xy[:, 0], xy[:, 1], bins=60, range=[[-ARENA, ARENA]] * 2, cmap="viridis",
                  norm=matplotlib.colors.LogNorm())  # fmt: skip
        for bar in ((-0.18, 0.18, 0, 0), (0, 0, -0.18, 0.18)):  # the cross-shaped wall
            ax.plot(bar[:2], bar[2:], color="white", lw=3)
        ax.set(title=f"{name}: {seen.mean():.0%} of cells", xticks=[], yticks=[], aspect="equal")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out.with_suffix(".png"), dpi=110)
    table = pd.DataFrame(rows)
    table.to_csv(args.out.with_suffix(".csv"), index=False)
    print(table.to_string(index=False))
    print(f"written: {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
