"""Training speed of `selfref pretrain` (RND by default) at the paper's settings, with its floor.

For each domain, one real pretraining run (4000 seed frames, then `--episodes` episodes of
updates) is timed from the inside: the loop logs, per episode, the mean time of an env step, an
act, a replay sample and a DDPG+RND update (batch 512, hidden 256) next to its FPS. From the
episodes wholly past the seed frames (medians, to damp noisy neighbours on a shared VM) we report
the ratio of the achieved frame time to its floor `env step + update / update_every`: everything
above 1 is acting, buffer, logging and loop overhead. All figures come from the same frames.

    python benchmarks/train_speed.py                       # walker and quadruped, ~4 min
    python benchmarks/train_speed.py --domains walker --episodes 3 --matmul-precision medium
    python benchmarks/train_speed.py --domains walker --episodes 3 \
        --agents icm disagreement rnd apt proto diayn smm aps cic moss   # all ten, ~9 min
    python benchmarks/train_speed.py --sr off on          # Self-Reference vs none, same run
    python benchmarks/train_speed.py --compile off on     # compile=true vs the eager update

With `--sr on` the reference memory is first filled with `--sr-prefill` synthetic states (default
100k, the paper's window), so retrieval is timed at its paper-setting size from the first frame.

For the comparison with URLB's own code, side by side on the same machine, see
`benchmarks/vs_urlb.py`: a figure taken on another machine or at another time is no baseline.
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

from selfref.cli import CONFIG_PATH
from selfref.train.workspace import Workspace
from selfref.utils import flush_denormals


class PrefilledWorkspace(Workspace):
    """A workspace whose SR reference memory starts full (synthetic states: search and gather
    costs depend only on how many states there are and their width)."""

    prefill = 0

    def _build(self) -> None:
        super()._build()
        if self.sr is not None and self.prefill:
            rng = np.random.default_rng(0)
            for start in range(0, self.prefill, 1001):
                n = min(1001, self.prefill - start)
                self.sr.memory.add_episode(rng.standard_normal((n, self.env.obs_dim), np.float32))


def loop_timings(
    agent: str, domain: str, episodes: int, overrides: list[str], prefill: int = 0
) -> dict:
    with (
        tempfile.TemporaryDirectory() as tmp,
        initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"),
    ):
        seed_frames = 4000
        cfg = compose(
            config_name="pretrain",
            overrides=[
                f"agent={agent}",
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
        PrefilledWorkspace.prefill = prefill
        ws = PrefilledWorkspace(cfg, Path(tmp) / "run")
        t0 = time.perf_counter()
        ws.run()
        wall = time.perf_counter() - t0
        train = pd.read_csv(ws.run_dir / "train.csv")
        # Episodes wholly past the seed frames; medians damp a noisy neighbour on a shared VM.
        steady = train[train["frame"] > seed_frames + 1000]
        return {
            "fps": float(steady["fps"].median()),
            "env_step_ms": float(steady["time/env_step_ms"].median()),
            "act_ms": float(steady["time/act_ms"].median()),
            "sample_ms": float(steady["time/sample_ms"].median()),
            "update_ms": float(steady["time/update_ms"].median()),
            "update_every": int(cfg.ddpg.update_every_steps),
            "retrieval_ms": float(steady["sr/retrieval_ms"].median())
            if "sr/retrieval_ms" in steady
            else 0.0,
            "wall_s": wall,
        }


def main() -> None:
    flush_denormals()  # as `selfref` does, before torch starts its worker threads
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=["rnd"], help="e.g. all ten methods")
    parser.add_argument("--domains", nargs="+", default=["walker", "quadruped"])
    parser.add_argument(
        "--episodes", type=int, default=5, help="episodes after seeding; the first is a warm-up"
    )
    parser.add_argument("--matmul-precision", default="highest")
    parser.add_argument("--sr", nargs="+", default=["off"], choices=["off", "on"])
    parser.add_argument("--sr-prefill", type=int, default=100_000)
    parser.add_argument("--compile", nargs="+", default=["off"], choices=["off", "on"])
    parser.add_argument(
        "--rounds", type=int, default=1, help="repeat all runs, interleaved; report medians"
    )
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/train_speed.json"))
    args = parser.parse_args()
    if args.episodes < 2:
        parser.error(
            f"--episodes {args.episodes}: at least 2 (the first after seeding is not timed)"
        )

    rows = []
    combos = [
        (a, d, sr, c)
        for a in args.agents
        for d in args.domains
        for sr in args.sr
        for c in args.compile
    ]
    measured: dict[tuple[str, str, str, str], list[dict]] = {c: [] for c in combos}
    for _ in range(args.rounds):  # interleaved, so a noisy neighbour hits every variant alike
        for agent, domain, sr, comp in combos:
            measured[(agent, domain, sr, comp)].append(
                loop_timings(
                    agent,
                    domain,
                    args.episodes,
                    [
                        f"matmul_precision={args.matmul_precision}",
                        f"sr={sr}",
                        f"compile={'true' if comp == 'on' else 'false'}",
                    ],
                    prefill=args.sr_prefill if sr == "on" else 0,
                )
            )
    for (agent, domain, sr, comp), runs in measured.items():
        m = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
        floor = m["env_step_ms"] + m["update_ms"] / m["update_every"]
        frame = 1e3 / m["fps"]
        rows.append(
            {
                "agent": agent,
                "domain": domain,
                "sr": sr,
                "compile": comp,
                "fps": m["fps"],
                "retrieval_ms": m["retrieval_ms"],
                "env_step_ms": m["env_step_ms"],
                "act_ms": m["act_ms"],
                "sample_ms": m["sample_ms"],
                "update_ms": m["update_ms"],
                "floor_ms": floor,
                "frame_ms": frame,
                "frame/floor": frame / floor,
            }
        )
        print(f"{agent} {domain}: {rows[-1]}", flush=True)

    table = pd.DataFrame(rows)
    if "on" in args.sr and "off" in args.sr:
        base = table[table.sr == "off"].set_index(["agent", "domain", "compile"])["fps"]
        table["fps/fps_no_sr"] = [
            r.fps / base[(r.agent, r.domain, r.compile)] for r in table.itertuples()
        ]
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
                "rows": table.to_dict(orient="records"),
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
