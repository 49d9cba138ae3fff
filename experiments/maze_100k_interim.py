"""Coverage of the 100k-frame maze runs (seed 0) at the checkpoints both runs have reached.

A run still in progress keeps a checkpoint every `checkpoint_every_frames`, whose replay holds
every state visited so far; this draws `selfref maze`'s coverage and visitation figures from
those, up to the frames both runs have reached (docs/maze.md).

    python experiments/maze_100k_interim.py --root runs/maze --out results/maze_100k
"""

from __future__ import annotations

import argparse
from pathlib import Path

from selfref import maze


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("runs/maze"))
    parser.add_argument("--out", type=Path, default=Path("results/maze_100k"))
    parser.add_argument("--frames", type=int, default=100_000, help="the runs' budget")
    args = parser.parse_args()

    runs = args.root / "pretrain" / maze.DOMAIN
    visited = {
        maze.method_label("apt", sr): maze.load_visited(runs / f"apt{'_sr' if sr else ''}/seed0")
        for sr in (False, True)
    }
    reached = min(v.frames for v in visited.values())
    frames = [f for f in maze.quarters(args.frames) if f <= reached]
    print("frames reached:", {k: v.frames for k, v in visited.items()}, "->", frames)
    table = maze.coverage_table({(k, 0): v for k, v in visited.items()}, frames)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "coverage.csv", index=False)
    print(table.to_string(index=False))
    maze.plot_coverage(table, args.out / "coverage")
    positions = {k: {f: v.positions(f) for f in frames} for k, v in visited.items()}
    maze.plot_visitation(positions, args.out / "visitation")


if __name__ == "__main__":
    main()
