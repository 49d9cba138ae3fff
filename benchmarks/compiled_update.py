"""`compile=true` against the eager update: time per update, and both against the matmul floor.

    python benchmarks/compiled_update.py                          # walker and quadruped, ~5 min
    python benchmarks/compiled_update.py --domains walker --rounds 7 --cpp-wrapper
    python benchmarks/compiled_update.py --mode max-autotune-no-cudagraphs
    python benchmarks/compiled_update.py --sr [--inductor-threads -1]   # RND + SR

Two RND agents at the paper's settings (hidden 256, batch 512) from the same seed, one with
`DDPG.compile_update()` (selfref.agents.compiled); one update of each on the same batch and
noise must give the same parameters up to float rounding (checked first, so a timing is never of
a different function: at most 1 in 10,000 entries may differ by more than 1e-6, and none by more
than 2·lr, the most Adam's first step moves an entry whose gradient is ≈ 0 and rounds to the
other sign — which another thread count's reduction order does to a few), then alternating
blocks of updates on a fixed batch are timed (compile time excluded; the median of the rounds'
ratios). The floor is the update's matmul FLOPs (torch's
FLOP counter) at the best GFLOP/s this machine reaches on a large square product: no
implementation of the same update can take less. Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch._inductor.config as inductor_config
from sr_overhead import OBS_DIM, rnd_update_setup, sr_update_setup
from torch.utils.flop_counter import FlopCounterMode

from selfref.agents.compiled import CompiledUpdate, inductor_options
from selfref.utils import flush_denormals, keep_freed_memory

STEP = 10_000  # past the seed frames: the schedule's stddev is DDPG["stddev_schedule"]


def best_gflops(size: int = 2048, repeats: int = 20) -> float:
    """GFLOP/s of a large square fp32 product: about the best any matmul reaches here."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    for _ in range(3):
        a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size**3 * repeats / (time.perf_counter() - t0) / 1e9


def setup(domain: str, sr: bool) -> tuple[Any, Any]:
    """An RND agent and a batch of 512; with SR, its memory at the paper's 100k window and a
    batch of stored key ids (`sr_overhead.sr_update_setup`)."""
    if not sr:
        return rnd_update_setup(domain)
    agent, replay = sr_update_setup(domain)
    return agent, replay.sample(512)


def update_gflop(domain: str, sr: bool) -> float:
    agent, batch = setup(domain, sr)
    with FlopCounterMode(display=False) as counter:
        agent.update(batch, STEP, reward_free=True)
    return counter.get_total_flops() / 1e9


def same_step(
    domain: str, sr: bool, mode: str | None, threads: int | None
) -> tuple[float, float, float, Callable[[], Any], Callable[[], Any]]:
    """The largest parameter difference after one update, eager vs compiled, the share of
    entries that differ by more than 1e-6, the learning rate; and the two updates (timed next,
    so the graph compiles once)."""
    eager, batch = setup(domain, sr)
    compiled = copy.deepcopy(eager)
    compiled.compile_update()
    if mode is not None or threads is not None:  # other than compile=true's default
        options = {
            **inductor_options(),
            **({} if threads is None else {"cpp.threads": threads}),
        }
        compiled.compiled = CompiledUpdate(
            compiled,
            compiler=lambda f: torch.compile(f, fullgraph=True, mode=mode, options=options),
        )
    torch.manual_seed(1)
    eager.update(batch, STEP, reward_free=True)
    torch.manual_seed(1)
    compiled.update(batch, STEP, reward_free=True)
    gap, entries, off = 0.0, 0, 0
    for name in ("actor", "critic", "critic_target"):
        a, c = getattr(eager, name).state_dict(), getattr(compiled, name).state_dict()
        for k in a:
            diff = (a[k] - c[k]).abs()
            gap, entries = max(gap, diff.max().item()), entries + diff.numel()
            off += int((diff > 1e-6).sum())
    return (
        gap,
        off / entries,
        eager.actor_opt.param_groups[0]["lr"],
        lambda: eager.update(batch, STEP, reward_free=True),
        lambda: compiled.update(batch, STEP, reward_free=True),
    )


def measure(
    domain: str, sr: bool, rounds: int, updates: int, mode: str | None, threads: int | None
) -> dict[str, Any]:
    t0 = time.perf_counter()
    gap, share, lr, eager, compiled = same_step(domain, sr, mode, threads)
    compile_s = time.perf_counter() - t0
    if share > 1e-4 or gap > 2.01 * lr:
        raise SystemExit(
            f"{domain}: the compiled update differs (max {gap:.2e}, {share:.2e} of the entries "
            f"by more than 1e-6; allowed 2·lr = {2 * lr:.0e} and 1e-4): no timing"
        )
    calls = {"eager": eager, "compiled": compiled}
    blocks: dict[str, list[float]] = {name: [] for name in calls}
    for call in calls.values():
        for _ in range(10):
            call()
    for _ in range(rounds):
        for name, call in calls.items():
            t = time.perf_counter()
            for _ in range(updates):
                call()
            blocks[name].append((time.perf_counter() - t) / updates * 1e3)
    gflop, peak = update_gflop(domain, sr), best_gflops()
    return {
        "max_param_gap_after_one_update": gap,
        "share_over_1e-6_after_one_update": share,
        "compile_s": compile_s,
        "eager_ms": statistics.median(blocks["eager"]),
        "compiled_ms": statistics.median(blocks["compiled"]),
        "compiled_over_eager": statistics.median(
            c / e for e, c in zip(blocks["eager"], blocks["compiled"], strict=True)
        ),
        "gflop": gflop,
        "best_gflops": peak,
        "floor_ms": gflop / peak * 1e3,
        "blocks_ms": {k: [round(x, 2) for x in v] for k, v in blocks.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+", default=["walker", "quadruped"], choices=OBS_DIM)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--updates", type=int, default=20, help="updates a block")
    parser.add_argument("--cpp-wrapper", action="store_true", help="inductor's C++ wrapper")
    parser.add_argument("--mode", help="an inductor mode, e.g. max-autotune-no-cudagraphs")
    parser.add_argument(
        "--inductor-threads",
        type=int,
        help="inductor's own kernels' threads (compile=true: all without SR, 1 with; -1: all)",
    )
    parser.add_argument("--sr", action="store_true", help="RND + SR (100k window) instead")
    parser.add_argument("--out", type=Path, help="write the figures as JSON")
    args = parser.parse_args()
    flush_denormals()
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    inductor_config.cpp_wrapper = args.cpp_wrapper
    out: dict[str, Any] = {
        "meta": {"machine": platform.machine(), "threads": args.threads,
                 "torch": torch.__version__, "cpp_wrapper": args.cpp_wrapper, "mode": args.mode,
                 "inductor_threads": args.inductor_threads, "sr": args.sr,
                 "date": time.strftime("%Y-%m-%d")},
    }  # fmt: skip
    for domain in args.domains:
        r = out[domain] = measure(
            domain, args.sr, args.rounds, args.updates, args.mode, args.inductor_threads
        )
        print(f"{domain}, {args.threads} threads: eager {r['eager_ms']:.1f} ms, compiled "
              f"{r['compiled_ms']:.1f} ms an update (compiled/eager "
              f"{r['compiled_over_eager']:.2f}, the median of the rounds' ratios; "
              f"compiling {r['compile_s']:.0f} s); "
              f"{r['gflop']:.2f} GFLOP of matmul, floor {r['floor_ms']:.1f} ms at "
              f"{r['best_gflops']:.0f} GFLOP/s (2048² product)")  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
