"""What Self-Reference costs, part by part, at the paper's settings (k 10, D 5, U 256, batch 512).

1. act-time query + retrieval per env step (query-module forward + kNN search + trajectory
   gather + the actor's aggregator), for windows of 10k, 100k and 1M states, per backend;
2. the SR overhead per DDPG+RND update (same batch, SR off vs on, interleaved repeats), and the
   matmul FLOPs SR adds to it (their ratio bounds the update's slowdown on a compute-bound CPU);
3. memory with and without SR at replay capacity 1e6: the arrays' sizes, and the measured peak
   resident memory of fresh processes holding them full.

    python benchmarks/sr_overhead.py                     # walker and quadruped, ~3 min
    python benchmarks/sr_overhead.py --domains walker --windows 100000
    python benchmarks/sr_overhead.py --parts memory --out benchmarks/results/sr_memory.json
    python benchmarks/sr_overhead.py --parts requery --out benchmarks/results/sr_requery.json

End-to-end FPS ratios come from `benchmarks/train_speed.py --sr off on`.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from selfref.replay import Batch, ReplayBuffer
from selfref.sr import SRConfig, make_agent
from selfref.sr.memory import archive_size
from selfref.utils import flush_denormals

OBS_DIM = {"walker": 24, "quadruped": 78}
ACTION_DIM = {"walker": 6, "quadruped": 12}
DDPG = {
    "hidden_dim": 256,
    "lr": 1e-4,
    "critic_target_tau": 0.01,
    "stddev_schedule": 0.2,
    "stddev_clip": 0.3,
}
EPISODE = 1001  # states per dm_control episode (1000 steps + the final one)


def fill_memory(sr: Any, n: int, obs_dim: int, rng: np.random.Generator) -> None:
    """n synthetic states in episodes of 1001 (search cost depends on count and width only)."""
    for start in range(0, n, EPISODE):
        sr.memory.add_episode(rng.standard_normal((min(EPISODE, n - start), obs_dim), np.float32))


def act_latency(domain: str, window: int, backend: str, repeats: int) -> dict[str, float]:
    obs_dim, device = OBS_DIM[domain], torch.device("cpu")
    cfg = SRConfig(enabled=True, window=window, backend=backend)
    agent = make_agent(
        "rnd", obs_dim, ACTION_DIM[domain], device, DDPG, {}, 0, cfg, sr_archive=window
    )
    sr = agent.extra
    assert sr is not None
    rng = np.random.default_rng(0)
    fill_memory(sr, window, obs_dim, rng)
    sr.begin_episode()  # episode 0: the query module is used
    obs = rng.standard_normal((repeats + 10, obs_dim), np.float32)
    retrieve, act = [], []
    for i, o in enumerate(obs):
        t0 = time.perf_counter()
        ids, _ = sr.retrieve(o, None, store=False)  # store=False: the episode list stays empty
        t1 = time.perf_counter()
        agent.act(o, {}, 10**9, eval_mode=False, extra_keys=ids)
        t2 = time.perf_counter()
        if i >= 10:
            retrieve.append(t1 - t0)
            act.append(t2 - t0)
    return {
        "retrieve_ms": 1e3 * float(np.median(retrieve)),
        "act_total_ms": 1e3 * float(np.median(act)),
    }


def act_plain_ms(domain: str, repeats: int) -> float:
    agent = make_agent("rnd", OBS_DIM[domain], ACTION_DIM[domain], torch.device("cpu"), DDPG, {}, 0)
    obs = np.random.default_rng(0).standard_normal((repeats + 10, OBS_DIM[domain]), np.float32)
    times = []
    for i, o in enumerate(obs):
        t0 = time.perf_counter()
        agent.act(o, {}, 10**9, eval_mode=False)
        if i >= 10:
            times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def rnd_update_setup(domain: str) -> tuple[Any, Batch]:
    """A fresh RND agent (seed 0) and a fixed random batch of 512: what the update benchmarks
    time (an update's cost does not depend on the values)."""
    torch.manual_seed(0)
    obs, act = OBS_DIM[domain], ACTION_DIM[domain]
    agent = make_agent("rnd", obs, act, torch.device("cpu"), DDPG, {}, 0)
    batch = Batch(torch.randn(512, obs), torch.rand(512, act) * 2 - 1, torch.randn(512, 1),
                  torch.full((512, 1), 0.99), torch.randn(512, obs))  # fmt: skip
    return agent, batch


def sr_update_setup(domain: str) -> tuple[Any, ReplayBuffer]:
    """An RND + SR agent whose memory holds a 100k window of states, and a replay of 50
    episodes whose steps carry retrieved key ids: what an SR update at the paper's window reads."""
    obs_dim, act_dim, device = OBS_DIM[domain], ACTION_DIM[domain], torch.device("cpu")
    rng = np.random.default_rng(0)
    cfg = SRConfig(enabled=True, window=100_000)
    agent = make_agent("rnd", obs_dim, act_dim, device, DDPG, {}, 0, cfg, 200_000)
    assert agent.extra is not None
    fill_memory(agent.extra, 100_000, obs_dim, rng)
    replay = ReplayBuffer(
        obs_dim, act_dim, 60_000, extra_specs={"sr_keys": ((cfg.k,), np.int32)}, seed=0
    )
    for _ in range(50):
        for _ in range(1000):
            ids = rng.integers(0, 100_000, cfg.k)
            replay.add(
                rng.standard_normal(obs_dim, np.float32),
                rng.uniform(-1, 1, act_dim).astype(np.float32),
                1.0,
                1.0,
                sr_keys=ids,
            )
        replay.end_episode(rng.standard_normal(obs_dim, np.float32), sr_keys=ids)
    return agent, replay


def update_overhead(domain: str, repeats: int) -> dict[str, float]:
    """Median update time, SR off vs on, on the same kind of batch, interleaved."""
    obs_dim, act_dim, device = OBS_DIM[domain], ACTION_DIM[domain], torch.device("cpu")
    on, replay = sr_update_setup(domain)
    agents = {"off": make_agent("rnd", obs_dim, act_dim, device, DDPG, {}, 0), "on": on}
    times: dict[str, list[float]] = {"off": [], "on": [], "on_gather": []}
    for i in range(repeats + 3):
        for name, agent in agents.items():
            batch = replay.sample(512)
            t0 = time.perf_counter()
            if name == "on":
                agent.extra.batch_inputs(batch)
            t1 = time.perf_counter()
            agent.update(batch, 10**6, reward_free=True)
            t2 = time.perf_counter()
            if i >= 3:
                times[name].append(t2 - t0)
                if name == "on":
                    times["on_gather"].append(t1 - t0)
    off, on = (1e3 * float(np.median(times[k])) for k in ("off", "on"))
    gather = 1e3 * float(np.median(times["on_gather"]))
    # `on` above ran the gather twice (once timed alone); remove the extra one.
    on -= gather
    flops = {name: update_flops(agent, replay.sample(512)) for name, agent in agents.items()}
    return {
        "update_off_ms": off,
        "update_on_ms": on,
        "gather_ms": gather,
        "ratio": on / off,
        "gflop_off": flops["off"] / 1e9,
        "gflop_on": flops["on"] / 1e9,
        # What the update ratio would be if SR's extra matmuls ran as fast as the backbone's:
        # the bound for a compute-bound CPU, whatever the implementation.
        "flop_ratio": flops["on"] / flops["off"],
    }


def update_flops(agent: Any, batch: Any) -> int:
    """Matmul FLOPs of one update, forward and backward (torch's FLOP counter)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        agent.update(batch, 10**6, reward_free=True)
    return int(counter.get_total_flops())


def memory_footprint(domain: str, capacity: int) -> dict[str, float]:
    """MB held by a full replay of `capacity` rows, without and with SR (its key ids, the
    memory's archive and per-state layout, and the search index of the window). Counted from the
    arrays' sizes: exact, unlike RSS deltas, which allocator reuse blurs."""
    obs_dim, act_dim, device = OBS_DIM[domain], ACTION_DIM[domain], torch.device("cpu")
    cfg = SRConfig(enabled=True)
    replay = ReplayBuffer(obs_dim, act_dim, capacity, extra_specs={"sr_keys": ((cfg.k,), np.int32)})
    base = sum(
        a.nbytes
        for a in (replay.obs, replay.action, replay.reward, replay.discount, replay.episode)
    )
    keys = replay.extras["sr_keys"].nbytes
    del replay
    agent = make_agent(
        "rnd",
        obs_dim,
        act_dim,
        device,
        DDPG,
        {},
        0,
        cfg,
        archive_size(cfg.window, capacity, cfg.D, EPISODE - 1),
    )
    assert agent.extra is not None
    mem = agent.extra.memory
    fill_memory(agent.extra, cfg.window, obs_dim, np.random.default_rng(0))
    archive = mem.states.nbytes + mem.traj_start.nbytes + mem.episode_last.nbytes
    index = cfg.window * obs_dim * 4  # the window's normalised keys in the backend
    mb = 1 / 2**20
    return {
        "sr_off_mb": base * mb,
        "sr_on_mb": (base + keys + archive + index) * mb,
        "keys_mb": keys * mb,
        "archive_mb": archive * mb,
        "index_mb": index * mb,
    }


def requery_ms(domain: str, repeats: int = 5) -> dict[str, float]:
    """`sr.requery`: one minibatch (512 rows, `nn` queries) searched again over a full 100k
    window, each row excluding its own episode (k + one episode of candidates, then filtered)."""
    obs_dim, device = OBS_DIM[domain], torch.device("cpu")
    cfg = SRConfig(enabled=True, mode="nn", requery=True)
    agent = make_agent("rnd", obs_dim, ACTION_DIM[domain], device, DDPG, {}, 0, cfg, 200_000)
    sr = agent.extra
    assert sr is not None
    rng = np.random.default_rng(0)
    fill_memory(sr, cfg.window, obs_dim, rng)
    starts = np.arange(sr.memory.oldest_searchable, sr.memory.total, EPISODE)
    extras = {
        "sr_episode_first": torch.as_tensor(rng.choice(starts, (512, 1)).astype(np.int32)),
        "sr_learned": torch.zeros(512, 1, dtype=torch.uint8),
    }
    obs = torch.as_tensor(rng.standard_normal((512, obs_dim), np.float32))
    sr.requery(obs, None, extras)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sr.requery(obs, None, extras)
        times.append(time.perf_counter() - t0)
    return {"requery_512_ms": 1e3 * float(np.median(times))}


def _peak_rss_mb(domain: str, capacity: int, sr: bool, buffers: bool) -> float:
    """Peak resident memory (MB) of a fresh process holding an RND agent and, with `buffers`,
    a full replay of `capacity` rows (every page written) plus, with SR, its key ids, its
    memory's archive and its 100k-state search index."""
    import resource

    obs_dim, act_dim, device = OBS_DIM[domain], ACTION_DIM[domain], torch.device("cpu")
    cfg = SRConfig(enabled=sr)
    archive = archive_size(cfg.window, capacity, cfg.D, EPISODE - 1)  # as the workspace sizes it
    agent = make_agent("rnd", obs_dim, act_dim, device, DDPG, {}, 0, cfg if sr else None, archive)
    if buffers:
        specs = {"sr_keys": ((cfg.k,), np.int32)} if sr else {}
        replay = ReplayBuffer(obs_dim, act_dim, capacity, extra_specs=specs)
        arrays = [replay.obs, replay.action, replay.reward, replay.discount, replay.episode]
        for a in arrays + list(replay.extras.values()):
            a.fill(1)
        if sr:
            assert agent.extra is not None
            mem = agent.extra.memory
            fill_memory(agent.extra, cfg.window, obs_dim, np.random.default_rng(0))
            for a in (mem.states, mem.traj_start, mem.episode_last):
                a.fill(1)
    # VmHWM: this process image's peak. (ru_maxrss would also count the parent's memory at
    # the fork that started this process: Linux carries it over the exec.)
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KB on Linux


def peak_memory(domain: str, capacity: int) -> dict[str, float]:
    """Measured peak RSS with and without SR at replay `capacity`, each in a fresh process,
    minus that of a process with the same agent and no buffers (torch, the networks)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    peaks = {}
    for name, sr, buffers in (("base", False, False), ("off", False, True), ("on", True, True)):
        with ctx.Pool(1) as pool:
            peaks[name] = pool.apply(_peak_rss_mb, (domain, capacity, sr, buffers))
    return {
        "peak_rss_base_mb": peaks["base"],
        "peak_rss_sr_off_mb": peaks["off"] - peaks["base"],
        "peak_rss_sr_on_mb": peaks["on"] - peaks["base"],
    }


def main() -> None:
    flush_denormals()  # as `selfref` does, before torch starts its worker threads
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domains", nargs="+", default=["walker", "quadruped"])
    parser.add_argument("--windows", nargs="+", type=int, default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--backends", nargs="+", default=["torch", "faiss"])
    parser.add_argument("--repeats", type=int, default=300, help="act-time samples")
    parser.add_argument("--updates", type=int, default=30, help="timed updates per variant")
    parser.add_argument("--capacity", type=int, default=1_000_000)
    parts = ["act", "update", "memory"]
    parser.add_argument("--parts", nargs="+", choices=[*parts, "requery"], default=parts)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/sr_overhead.json"))
    args = parser.parse_args()

    result: dict[str, Any] = {
        "command": " ".join(sys.argv),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "act": [],
        "update": [],
        "memory": [],
    }
    for domain in args.domains:
        if "act" in args.parts:
            plain = act_plain_ms(domain, args.repeats)
            for window in args.windows:
                for backend in args.backends:
                    row = {"domain": domain, "window": window, "backend": backend}
                    row |= act_latency(domain, window, backend, args.repeats)
                    row["act_no_sr_ms"] = plain
                    print(row, flush=True)
                    result["act"].append(row)
        if "update" in args.parts:
            row = {"domain": domain, **update_overhead(domain, args.updates)}
            print(row, flush=True)
            result["update"].append(row)
        if "requery" in args.parts:
            row = {"domain": domain, **requery_ms(domain)}
            print(row, flush=True)
            result.setdefault("requery", []).append(row)
        if "memory" in args.parts:
            row = {"domain": domain, "capacity": args.capacity}
            row |= memory_footprint(domain, args.capacity)
            row |= peak_memory(domain, args.capacity)
            print(row, flush=True)
            result["memory"].append(row)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
