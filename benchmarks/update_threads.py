"""Where each core's time goes in an RND update: matmul, elementwise kernels, waiting, framework.

    python benchmarks/update_threads.py                      # walker and quadruped, ~1 min
    python benchmarks/update_threads.py --sr --out benchmarks/results/update_threads_sr.json

update_phases.py compares an update's time with its matmul floor; this says what fills the rest,
per thread. It runs real updates (hidden 256, batch 512, as update_phases.py) and samples itself
with Linux `perf` for `--seconds`, then sorts every sample of each thread into: MKL's gemm
kernels, MKL's operand packing, MKL's vector math (tanh), ATen's own kernels (elementwise,
LayerNorm, reductions, Adam), waiting in OpenMP (a thread with nothing to do: the other one is
in serial work), and the framework (Python, the dispatcher, autograd, malloc: serial). A worker
thread's wait share is the part of the update that runs on one core only. Needs `perf` with
permission to sample the process (kernel.perf_event_paranoid ≤ 2); it is not run in the tests.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from sr_overhead import OBS_DIM, rnd_update_setup, sr_update_setup

from selfref.utils import flush_denormals, keep_freed_memory

CATEGORIES = ("gemm", "gemm packing", "vector math", "aten kernels", "openmp wait", "framework")


def category(symbol: str, dso: str) -> str:
    """The category of one sample, from its symbol and shared object."""
    if "libgomp" in dso or "libiomp" in dso:
        return "openmp wait"
    if symbol.startswith("mkl_blas"):
        return "gemm packing" if "copy" in symbol else "gemm"
    if symbol.startswith("mkl_vml"):
        return "vector math"
    if "libtorch_cpu" in dso and (
        "at::native" in symbol or "function_ref" in symbol or "invoke_parallel" in symbol
    ):
        return "aten kernels"
    return "framework"


def shares(perf_script: str) -> dict[str, dict[str, float]]:
    """Per thread (the busiest first, named main/worker N), each category's share of its
    samples, from `perf script -F tid,ip,sym,dso` output."""
    counts: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    for line in perf_script.splitlines():
        parts = line.split(None, 2)
        if len(parts) < 3:
            continue
        tid, _ip, rest = parts
        symbol, _, dso = rest.rpartition(" (")
        counts[tid][category(symbol, dso)] += 1
    out = {}
    order = sorted(counts, key=lambda t: counts[t]["openmp wait"] / sum(counts[t].values()))
    for i, tid in enumerate(order):
        total = sum(counts[tid].values())
        name = "main" if i == 0 else f"worker {i}"
        out[name] = {c: counts[tid][c] / total for c in CATEGORIES} | {"samples": total}
    return out


def sample(
    domain: str, seconds: float, perf: str, sr: bool
) -> tuple[float, dict[str, dict[str, float]]]:
    """(ms an update while sampled, per-thread shares) of RND (+ SR) updates on `domain`."""
    if sr:  # the paper's 100k window; the batch's retrieved states are gathered in the update
        agent, replay = sr_update_setup(domain)
        batch = replay.sample(512)
    else:
        agent, batch = rnd_update_setup(domain)
    for _ in range(30):  # warm-up
        agent.update(batch, 10_000, reward_free=True)
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "perf.data")
        record = [perf, "record", "-q", "-F", "2000", "-o", data, "-p", str(os.getpid())]
        sampler = subprocess.Popen([*record, "--", "sleep", str(seconds)])
        updates, t0 = 0, time.perf_counter()
        while sampler.poll() is None:  # the updates run on this thread, as in training
            agent.update(batch, 10_000, reward_free=True)
            updates += 1
        update_ms = (time.perf_counter() - t0) / updates * 1e3
        if sampler.returncode:
            sys.exit(f"perf record failed (exit {sampler.returncode}): see its message above")
        script = subprocess.run(
            [perf, "script", "-i", data, "-F", "tid,ip,sym,dso"],
            check=True, capture_output=True, text=True,
        ).stdout  # fmt: skip
    return update_ms, shares(script)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+", default=["walker", "quadruped"], choices=OBS_DIM)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=8.0, help="how long perf samples")
    parser.add_argument("--sr", action="store_true", help="RND + Self-Reference (window 100k)")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = parser.parse_args()
    perf = shutil.which("perf")
    if perf is None:
        sys.exit("update_threads.py needs Linux perf (linux-tools) on PATH")
    flush_denormals()
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    results = {}
    for domain in args.domains:
        update_ms, threads = sample(domain, args.seconds, perf, args.sr)
        results[domain] = {"update_ms": update_ms, "threads": threads}
        name = "RND + SR" if args.sr else "RND"
        print(f"{name}, {domain}, {args.threads} threads: {update_ms:.1f} ms an update, sampled")
        print(f"{'':10s}" + "".join(f"{c:>14s}" for c in CATEGORIES))
        for name, row in threads.items():
            print(f"{name:10s}" + "".join(f"{100 * row[c]:13.1f}%" for c in CATEGORIES))
    if args.out:
        meta = {"machine": platform.processor() or platform.machine(), "threads": args.threads,
                "sr": args.sr,
                "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
                "command": " ".join(["python", *sys.argv])}  # fmt: skip
        args.out.write_text(json.dumps({"meta": meta, **results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
