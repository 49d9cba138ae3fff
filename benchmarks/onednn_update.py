"""`cpu_matmul=onednn` against MKL: single products at an update's shapes, then whole updates.

Why: PyTorch's CPU wheels run fp32 products in MKL, whose kernels on AMD CPUs are its generic
Zen ones; oneDNN, shipped in the same wheel, picks AVX-512 by the instruction set. This measures
what that is worth here, side by side in one process: (1) each product shape of a batch-512
update (forward, dx and dW of every layer) in both libraries, (2) RND's update eager and with
`compile=true`, each with `cpu_matmul=blas` and `onednn`, interleaved blocks of updates, after
checking that one update gives the same parameters as the eager MKL one (within 2·lr, as
`compiled_update.py`). Run it on an idle machine.

    .venv/bin/python benchmarks/onednn_update.py                              # ~4 min
    .venv/bin/python benchmarks/onednn_update.py --sr --out benchmarks/results/onednn_update_sr.json
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from compiled_update import STEP, best_gflops, setup

from selfref.agents.onednn import mm
from selfref.utils import flush_denormals, keep_freed_memory

SHAPES = [(512, 24, 256), (512, 78, 256), (512, 256, 256), (512, 256, 512), (512, 256, 1024)]
VARIANTS = ("eager blas", "eager onednn", "compiled blas", "compiled onednn")


def per_call(fn: Any, calls: int = 200) -> float:
    for _ in range(10):
        fn()
    t = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t) / calls


def products() -> list[dict[str, Any]]:
    """m×k by k×n in MKL (`torch.mm`) and oneDNN (`mm`: `linear` in the orientation that copies
    less, as the gradient computes dW), as forward, dx and dW products."""
    rows = []
    for m, k, n in SHAPES:
        x, w, g = torch.randn(m, k), torch.randn(n, k), torch.randn(m, n)
        cases = {  # (a, b) with y = x·Wᵀ, dx = g·W, dW = gᵀ·x each as a @ b
            "forward": (x, w.t()),
            "dx": (g, w),
            "dW": (g.t(), x),
        }
        for name, (p, q) in cases.items():
            a = min(per_call(lambda p=p, q=q: p @ q) for _ in range(3))
            b = min(per_call(lambda p=p, q=q: mm(p, q)) for _ in range(3))
            rows.append({"shape": [m, k, n], "product": name, "mkl_us": a * 1e6,
                         "onednn_us": b * 1e6, "mkl_over_onednn": a / b})  # fmt: skip
    return rows


def gap(a: Any, b: Any) -> float:
    nets = ("actor", "critic", "critic_target")
    return max(
        (pa - pb).abs().max().item()
        for n in nets
        for pa, pb in zip(getattr(a, n).parameters(), getattr(b, n).parameters(), strict=True)
    )


def updates(domain: str, sr: bool, rounds: int, block: int) -> dict[str, Any]:
    base, batch = setup(domain, sr)
    agents = {v: copy.deepcopy(base) for v in VARIANTS}
    for name, agent in agents.items():
        if "onednn" in name:
            agent.use_onednn()
        if name.startswith("compiled"):
            agent.compile_update()
        torch.manual_seed(1)
        agent.update(batch, STEP, reward_free=True)  # compiles
    lr = base.actor_opt.param_groups[0]["lr"]
    gaps = {v: gap(agents["eager blas"], a) for v, a in agents.items()}
    if max(gaps.values()) > 2.01 * lr:
        raise SystemExit(f"{domain}: an update differs from the eager MKL one: {gaps}")
    blocks: dict[str, list[float]] = {v: [] for v in VARIANTS}
    for agent in agents.values():
        for _ in range(5):
            agent.update(batch, STEP, reward_free=True)
    for r in range(rounds):
        for name in VARIANTS if r % 2 else VARIANTS[::-1]:
            t = time.perf_counter()
            for _ in range(block):
                agents[name].update(batch, STEP, reward_free=True)
            blocks[name].append((time.perf_counter() - t) / block * 1e3)
    ms = {v: statistics.median(b) for v, b in blocks.items()}
    return {
        "max_param_gap_after_one_update": gaps,
        "update_ms": ms,
        "over_eager_blas": {v: ms[v] / ms["eager blas"] for v in VARIANTS},
        "blocks_ms": {v: [round(x, 2) for x in b] for v, b in blocks.items()},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--domains", nargs="+", default=["walker", "quadruped"])
    p.add_argument("--sr", action="store_true", help="RND + SR (the paper's 100k window)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--block", type=int, default=10, help="updates per timed block")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/onednn_update.json"))
    args = p.parse_args()
    if args.threads < 1:
        raise SystemExit(f"--threads={args.threads} is invalid; valid values: integers >= 1")
    torch.set_num_threads(args.threads)
    flush_denormals()
    keep_freed_memory()
    meta = {
        "machine": platform.machine(),
        "threads": args.threads,
        "torch": torch.__version__,
        "sr": args.sr,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "best_gflops_mkl_2048": best_gflops(),
    }
    result: dict[str, Any] = {"meta": meta, "products": products()}
    for row in result["products"]:
        print(f"{row['shape']} {row['product']:>7}: MKL {row['mkl_us']:7.0f} µs, oneDNN "
              f"{row['onednn_us']:7.0f} µs ({row['mkl_over_onednn']:.2f}×)")  # fmt: skip
    for domain in args.domains:
        result[domain] = updates(domain, args.sr, args.rounds, args.block)
        ms = result[domain]["update_ms"]
        print(domain, "  ".join(f"{v}: {ms[v]:.1f} ms" for v in VARIANTS), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
