"""Where one update's time goes, by kind of work: torch.profiler's self time per operator, summed
into the kinds the README's speed section names.

    python benchmarks/update_profile.py --sr                  # RND + SR, compiled, oneDNN, ~1 min
    python benchmarks/update_profile.py --domains walker --eager --blas

One RND agent (with `--sr`, RND + SR at the paper's 100k window, as `sr_overhead.py` builds it)
updates on a fixed batch; after a warm-up, `--updates` updates run under the profiler, and each
operator's self CPU time is summed into one kind: oneDNN's products (`mkldnn::_linear_pointwise`,
the kernels under `selfref::linear` and `linear_add`), MKL's batched products (`aten::bmm`: with
SR, the attention's per-sample ones), MKL's other products (`aten::mm`, `aten::addmm`), copies,
the retrieved states' gather (`aten::index_select`), inductor's generated kernels and the graph
call around them (the self time of `CompiledFxGraph`, which holds them), dynamo's guard check,
and the rest. Per update, in ms, beside the update's wall time outside the profiler. A profile,
not a side by side: its figures move with the machine (run it idle), and the profiler adds a
little to every operator.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import torch
from compiled_update import STEP, setup
from torch.profiler import ProfilerActivity, profile

from selfref.utils import flush_denormals, keep_freed_memory

KINDS = (  # (kind, operator names or name prefixes)
    ("onednn products", ("mkldnn::_linear_pointwise",)),
    ("MKL batched products (bmm)", ("aten::bmm",)),
    ("MKL products (mm, addmm)", ("aten::mm", "aten::addmm")),
    ("copies", ("aten::copy_", "aten::clone", "aten::contiguous")),
    ("gather of retrieved states", ("aten::index_select",)),
    ("inductor's kernels (the compiled graph)", ("## Call CompiledFxGraph",)),
    ("dynamo guards", ("TorchDynamo Cache Lookup",)),
)


def kind_of(name: str) -> str:
    for kind, prefixes in KINDS:
        if name.startswith(prefixes):
            return kind
    return "other operators and wrappers"


def profile_update(
    domain: str, sr: bool, compiled: bool, onednn: bool, updates: int
) -> dict[str, Any]:
    agent, batch = setup(domain, sr)
    if onednn:
        agent.use_onednn()
    if compiled:
        agent.compile_update()
    for _ in range(15):  # compiles, then warms up
        agent.update(batch, STEP, reward_free=True)
    t0 = time.perf_counter()
    for _ in range(updates):
        agent.update(batch, STEP, reward_free=True)
    wall = (time.perf_counter() - t0) / updates * 1e3
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            agent.update(batch, STEP, reward_free=True)
    ms: dict[str, float] = defaultdict(float)
    for event in prof.key_averages():
        ms[kind_of(event.key)] += event.self_cpu_time_total / 1e3 / updates
    return {
        "update_ms": wall,
        "profiled_ms": sum(ms.values()),
        "by_kind_ms": {k: round(v, 3) for k, v in sorted(ms.items(), key=lambda kv: -kv[1])},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--domains", nargs="+", default=["quadruped"], choices=["walker", "quadruped"])
    p.add_argument("--sr", action="store_true", help="RND + SR (the paper's 100k window)")
    p.add_argument("--eager", action="store_true", help="compile=false (default: compile=true)")
    p.add_argument("--blas", action="store_true", help="cpu_matmul=blas (default: onednn)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--updates", type=int, default=30)
    p.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = p.parse_args()
    if args.threads < 1 or args.updates < 1:
        raise SystemExit(
            f"--threads={args.threads} --updates={args.updates}: both must be integers >= 1"
        )
    torch.set_num_threads(args.threads)
    flush_denormals()
    keep_freed_memory()
    result: dict[str, Any] = {
        "meta": {
            "machine": platform.machine(),
            "threads": args.threads,
            "torch": torch.__version__,
            "sr": args.sr,
            "compile": not args.eager,
            "cpu_matmul": "blas" if args.blas else "onednn",
            "updates": args.updates,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        }
    }
    for domain in args.domains:
        r = result[domain] = profile_update(
            domain, args.sr, not args.eager, not args.blas, args.updates
        )
        print(f"{domain}: {r['update_ms']:.1f} ms an update ({r['profiled_ms']:.1f} profiled)")
        for kind, v in r["by_kind_ms"].items():
            print(f"  {kind:42s} {v:6.2f} ms")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
