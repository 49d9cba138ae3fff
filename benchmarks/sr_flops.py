"""Where Self-Reference's extra matmul FLOPs go: one batch-512 RND update with and without SR
(the paper's k 10, D 5, 100k window, as `sr_overhead.py` builds it), every matmul's FLOPs summed
by operand shapes, and the difference per shape. A FLOP count, not a timing: it may run beside
anything.

    python benchmarks/sr_flops.py [--domain quadruped] [--out benchmarks/results/sr_flops.json]
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path
from typing import Any

import torch
from sr_overhead import rnd_update_setup, sr_update_setup
from torch.utils._python_dispatch import TorchDispatchMode

MATMULS = {"mm": (0, 1), "addmm": (1, 2), "bmm": (0, 1), "baddbmm": (1, 2)}


class ShapeFlops(TorchDispatchMode):
    """Sums each matmul's FLOPs (2·m·k·n per product) by (op, shape of A, shape of B)."""

    def __init__(self) -> None:
        super().__init__()
        self.flops: collections.Counter[str] = collections.Counter()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        name = func.overloadpacket.__name__
        if name in MATMULS:
            i, j = MATMULS[name]
            a, b = args[i].shape, args[j].shape
            self.flops[f"{name} {tuple(a)} @ {tuple(b)}"] += 2 * a.numel() * b[-1]
        return func(*args, **(kwargs or {}))


def count(agent: Any, batch: Any) -> collections.Counter[str]:
    with ShapeFlops() as mode:
        agent.update(batch, 10**6, reward_free=True)
    return mode.flops


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", default="quadruped", choices=["walker", "quadruped"])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/sr_flops.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    agent, batch = rnd_update_setup(args.domain)
    off = count(agent, batch)
    agent, replay = sr_update_setup(args.domain)
    agent.update(replay.sample(512), 10**6, reward_free=True)  # past the first-update paths
    on = count(agent, replay.sample(512))
    extra = {k: on[k] - off[k] for k in set(on) | set(off) if on[k] != off[k]}
    extra = dict(sorted(extra.items(), key=lambda kv: -kv[1]))
    result = {
        "domain": args.domain,
        "gflop_off": sum(off.values()) / 1e9,
        "gflop_on": sum(on.values()) / 1e9,
        "extra_mflop_by_shape": {k: round(v / 1e6, 1) for k, v in extra.items()},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{args.domain}: {result['gflop_off']:.2f} GFLOP without SR, "
          f"{result['gflop_on']:.2f} with; the extra by operand shapes (MFLOP):")  # fmt: skip
    for k, v in result["extra_mflop_by_shape"].items():
        print(f"  {v:8.1f}  {k}")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
