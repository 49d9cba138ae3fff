"""Where a DDPG + RND update's time goes, phase by phase, against each phase's matmul floor.

    python benchmarks/update_phases.py                      # walker and quadruped, 2 threads
    python benchmarks/update_phases.py --domains walker --threads 1 --repeats 5

One agent at the paper's settings (hidden 256, batch 512, RND's 512-wide representation) updates
on a fixed random batch; each phase — RND's own step and reward (`update_and_reward`), the
critic's step (`update_critic`), the actor's (`update_actor`) — is timed inside the real update
(wall clock, `--updates` updates per repeat, the median of `--repeats`), and its matmul FLOPs are
counted once with torch's FLOP counter. The floor of a phase is its FLOPs at the measured peak of
a 512×256 by 256×512 product on the same threads: the phase's time above its floor is
elementwise work, optimiser, autograd and Python (the README's speed section). For the side by
side with URLB see vs_urlb.py; for whole-frame timings, train_speed.py.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from sr_overhead import OBS_DIM, rnd_update_setup  # the same settings as its benchmarks
from torch.utils.flop_counter import FlopCounterMode

from selfref.utils import flush_denormals, keep_freed_memory

PHASES = ("update_and_reward", "update_critic", "update_actor")


def matmul_peak(repeats: int = 300) -> float:
    """GFLOP/s of a 512×256 by 256×512 product, the size of the update's largest ones."""
    a, b = torch.randn(512, 256), torch.randn(256, 512)
    for _ in range(20):
        a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * 512 * 256 * 512 * repeats / (time.perf_counter() - t0) / 1e9


def phases(domain: str, updates: int, repeats: int) -> dict[str, Any]:
    agent, batch = rnd_update_setup(domain)
    calls: dict[str, Callable[[], Any]] = {
        "update_and_reward": lambda: agent.method.update_and_reward(batch, 10_000),
        "update_critic": lambda: agent.update_critic(batch, batch.reward, None, 10_000),
        "update_actor": lambda: agent.update_actor(batch.obs, None, 10_000),
    }
    gflop = {}
    for name, call in calls.items():
        with FlopCounterMode(display=False) as counter:
            call()
        gflop[name] = counter.get_total_flops() / 1e9
    spent: dict[str, float] = defaultdict(float)
    owners = {"update_and_reward": agent.method, "update_critic": agent, "update_actor": agent}
    for name, owner in owners.items():
        inner = getattr(owner, name)

        def timed(*args: Any, _inner: Callable[..., Any] = inner, _name: str = name) -> Any:
            t0 = time.perf_counter()
            out = _inner(*args)
            spent[_name] += time.perf_counter() - t0
            return out

        setattr(owner, name, timed)
    for _ in range(30):  # warm-up
        agent.update(batch, 10_000, reward_free=True)
    totals: list[float] = []
    per: dict[str, list[float]] = defaultdict(list)
    for _ in range(repeats):
        spent.clear()
        t0 = time.perf_counter()
        for _ in range(updates):
            agent.update(batch, 10_000, reward_free=True)
        totals.append((time.perf_counter() - t0) / updates * 1e3)
        for name in PHASES:
            per[name].append(spent[name] / updates * 1e3)
    peak = matmul_peak()
    out: dict[str, Any] = {"update_ms": statistics.median(totals), "peak_gflops": peak}
    for name in PHASES:
        ms = statistics.median(per[name])
        floor = gflop[name] / peak * 1e3
        out[name] = {"ms": ms, "gflop": gflop[name], "floor_ms": floor, "over_floor": ms / floor}
    out["gflop"] = sum(gflop.values())
    out["floor_ms"] = out["gflop"] / peak * 1e3
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+", default=["walker", "quadruped"], choices=OBS_DIM)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--updates", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = parser.parse_args()
    flush_denormals()
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    results = {}
    for domain in args.domains:
        r = results[domain] = phases(domain, args.updates, args.repeats)
        print(f"{domain}: update {r['update_ms']:.1f} ms, {r['gflop']:.2f} GFLOP of matmul, "
              f"floor {r['floor_ms']:.1f} ms at {r['peak_gflops']:.0f} GFLOP/s")  # fmt: skip
        for name in PHASES:
            p = r[name]
            print(f"  {name:18s} {p['ms']:6.2f} ms  {p['gflop']:.2f} GFLOP  floor "
                  f"{p['floor_ms']:5.2f} ms  ×{p['over_floor']:.2f}")  # fmt: skip
    if args.out:
        meta = {"machine": platform.processor() or platform.machine(), "threads": args.threads,
                "torch": torch.__version__, "date": time.strftime("%Y-%m-%d")}  # fmt: skip
        args.out.write_text(json.dumps({"meta": meta, **results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
