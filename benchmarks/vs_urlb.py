"""Training speed, side by side: URLB's own code vs selfref, at the same settings, interleaved.

Why: "faster than URLB" should be a figure anyone can rerun on their own machine, not a number
quoted from elsewhere. This runs URLB's `pretrain.py` (an unmodified checkout, with the runtime
shims below) and `selfref pretrain` with the same Python, torch, dm_control and MuJoCo, at the
same settings: states, RND, reward-free, hidden 256, batch 512, nstep 3, an update every 2 steps,
4000 seed frames, CPU, URLB with one replay worker, no video / TensorBoard / wandb / evaluation.
A third variant is selfref's RND + Self-Reference (`sr=on`), also against URLB's plain RND; its
reference memory holds only this short run's states (train_speed.py --sr on times it at 100k).
`rnd_compiled` and `rnd_sr_compiled` are selfref's RND and RND + SR with `compile=true` (the
update as one compiled graph; it compiles during the warm-up episode, which the FPS leaves
out). The `*_onednn*` variants are the same with `cpu_matmul=onednn` (the networks' products
through oneDNN, `selfref.agents.onednn`). None of these is in the default list.

    git clone https://github.com/rll-research/url_benchmark /tmp/url_benchmark
    .venv/bin/python benchmarks/vs_urlb.py --urlb /tmp/url_benchmark      # 2 rounds, ~40 min
    .venv/bin/python benchmarks/vs_urlb.py --urlb /tmp/url_benchmark --domains walker \
        --rounds 1 --episodes 1 --variants urlb rnd                         # a quick check

FPS = Δframes / Δtotal_time between the end of the first episode wholly past the seed frames
and the end of the last one, both from the run's own train.csv (frame, total_time), so warm-up
(seeding, the replay worker's start, the first updates) is left out the same way on both sides.
Each run is a fresh subprocess; rounds alternate the order of the variants. Run it on an
otherwise idle machine: every figure is only as good as the machine's quiet.

URLB is never edited: a temporary directory with a `sitecustomize.py` (and stub modules) goes
first on URLB's PYTHONPATH and patches at import time what current libraries changed (SHIMS).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from statistics import median
from typing import Any, NoReturn

SEED_FRAMES = 4000
EPISODE_FRAMES = 1000  # walker and quadruped
SEED = 1  # URLB's default seed, on both sides
VARIANTS = {
    "urlb": "URLB RND",
    "rnd": "selfref RND",
    "rnd_compiled": "selfref RND cmp",  # compile=true: the update as one graph
    "rnd_sr": "selfref RND+SR",
    "rnd_sr_compiled": "selfref RND+SR cmp",  # sr=on compile=true
    "rnd_onednn": "selfref RND dnnl",  # cpu_matmul=onednn: the products through oneDNN
    "rnd_onednn_compiled": "selfref RND dnnl cmp",
    "rnd_sr_onednn": "selfref RND+SR dnnl",
    "rnd_sr_onednn_compiled": "selfref RND+SR dnnl cmp",
}
URLB_FILES = ("pretrain.py", "pretrain.yaml", "replay_buffer.py", "agent/rnd.py", "agent/ddpg.py")
CLONE_HINT = "get it with: git clone https://github.com/rll-research/url_benchmark DIR"

#: What the sitecustomize below does, one line each (also written to the JSON).
SHIMS = [
    "np.int/np.float/np.object/np.str/np.complex: NumPy 2 removed these aliases "
    "(dmc.py uses np.int); only missing names are set (np.bool is NumPy 2's own again)",
    "dm_control action_scale.Wrapper keeps the wrapped action dtype (float32): current "
    "dm_control makes it float64 and URLB's replay asserts action.dtype == spec.dtype",
    "random.seed(int(x)) for NumPy integers: Python 3.11 refuses a np.uint32 seed "
    "(URLB's DataLoader _worker_init_fn)",
    "stub modules wandb, termcolor, torchvision, imageio, cv2: imported at module level but "
    "unused without wandb/video (termcolor.colored returns the text)",
    "hydra/launcher=submitit_local: a stand-in config only when hydra-submitit-launcher is "
    "missing (pretrain.yaml's defaults name it; a single run never launches through it)",
    "a report of what URLB actually built (hidden_dim, obs_type, parameter counts, batch size, "
    "workers, torch threads) and how many agent updates ran (one extra Python call per step), "
    "written to $VS_URLB_REPORT",
]

SITECUSTOMIZE = r'''
"""Runtime shims for URLB's 2021 code on current libraries (written by benchmarks/vs_urlb.py)."""
import atexit
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import random
import sys

import numpy as np

for _name, _type in (("int", int), ("float", float), ("object", object), ("str", str),
                     ("complex", complex)):
    if _name not in vars(np):  # hasattr would trip NumPy's FutureWarnings
        setattr(np, _name, _type)

_random_seed = random.seed


def _seed(a=None, version=2):
    return _random_seed(int(a) if isinstance(a, np.integer) else a, version)


random.seed = _seed


def _report(**items):
    path = os.environ.get("VS_URLB_REPORT")
    if not path:
        return
    data = json.load(open(path)) if os.path.exists(path) else {}
    data.update(items)
    with open(path, "w") as f:
        json.dump(data, f, indent=1)


def _patch_action_scale(mod):
    init = mod.Wrapper.__init__

    def __init__(self, env, minimum, maximum):
        init(self, env, minimum, maximum)
        self._action_spec = self._action_spec.replace(dtype=env.action_spec().dtype)

    mod.Wrapper.__init__ = __init__


def _count(module):
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def _patch_rnd(mod):
    init = mod.RNDAgent.__init__

    def __init__(self, *args, **kwargs):
        init(self, *args, **kwargs)
        import torch

        _report(agent=type(self).__name__, obs_type=self.obs_type, obs_dim=self.obs_dim,
                action_dim=self.action_dim, hidden_dim=self.hidden_dim,
                update_every_steps=self.update_every_steps, reward_free=self.reward_free,
                device=str(self.device), torch_threads=torch.get_num_threads(),
                params={"actor": _count(self.actor), "critic": _count(self.critic),
                        "rnd": _count(self.rnd)})

    mod.RNDAgent.__init__ = __init__
    update = mod.RNDAgent.update
    updates = [0]

    def counted_update(self, replay_iter, step):
        updates[0] += step % self.update_every_steps == 0
        return update(self, replay_iter, step)

    mod.RNDAgent.update = counted_update
    atexit.register(lambda: _report(updates=updates[0]))


def _patch_replay(mod):
    make = mod.make_replay_loader

    def make_replay_loader(storage, max_size, batch_size, num_workers, save_snapshot, nstep,
                           discount):
        _report(batch_size=batch_size, replay_num_workers=num_workers, nstep=nstep,
                replay_max_size=max_size)
        return make(storage, max_size, batch_size, num_workers, save_snapshot, nstep, discount)

    mod.make_replay_loader = make_replay_loader


_PATCHES = {
    "dm_control.suite.wrappers.action_scale": _patch_action_scale,
    "agent.rnd": _patch_rnd,
    "replay_buffer": _patch_replay,
}


class _PatchAfterImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name not in _PATCHES:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def run(module):
            exec_module(module)
            _PATCHES[name](module)

        spec.loader.exec_module = run
        return spec


sys.meta_path.insert(0, _PatchAfterImport())

if importlib.util.find_spec("hydra_plugins.hydra_submitit_launcher") is None:
    from hydra.core.config_store import ConfigStore

    _keys = ("timeout_min", "cpus_per_task", "gpus_per_node", "tasks_per_node", "mem_gb",
             "nodes", "submitit_folder")
    ConfigStore.instance().store(
        group="hydra/launcher", name="submitit_local", provider="vs_urlb",
        node={"_target_": "hydra._internal.core_plugins.basic_launcher.BasicLauncher",
              **dict.fromkeys(_keys)},
    )
'''

STUBS = {
    "wandb.py": "def init(*args, **kwargs):\n    pass\n\n\ndef log(*args, **kwargs):\n    pass\n",
    "termcolor.py": "def colored(text, *args, **kwargs):\n    return text\n",
    "torchvision.py": "",
    "imageio.py": "",
    "cv2.py": "",
}


def fail(message: str) -> NoReturn:
    print(f"vs_urlb: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def check_urlb(path: Path | None) -> Path:
    if path is None:
        fail(
            f"--urlb DIR is required (URLB's code, github.com/rll-research/url_benchmark); "
            f"{CLONE_HINT}"
        )
    if not path.is_dir():
        fail(f"--urlb {path}: no such directory; {CLONE_HINT}")
    missing = [f for f in URLB_FILES if not (path / f).is_file()]
    if missing:
        fail(f"--urlb {path} is not a URLB checkout (no {', '.join(missing)}); {CLONE_HINT}")
    return path.resolve()


def git_head(path: Path) -> str | None:
    out = subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True)
    if out.returncode != 0:
        return None
    return out.stdout.decode().strip() or None


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def thread_env(threads: int | None) -> dict[str, str]:
    env = dict(os.environ)
    if threads:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    return env


def torch_threads(env: dict[str, str]) -> int:
    """The intra-op thread count a fresh process gets with this environment."""
    code = "import torch; print(torch.get_num_threads())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, check=True)
    return int(out.stdout.decode().split()[-1])


def write_shims(directory: Path) -> None:
    directory.mkdir(parents=True)
    (directory / "sitecustomize.py").write_text(SITECUSTOMIZE.lstrip())
    for name, text in STUBS.items():
        (directory / name).write_text(text)


@dataclass(frozen=True)
class Setup:
    """What every run shares."""

    urlb: Path
    tmp: Path  # run directories, logs and the shims
    frames: int  # num_train_frames
    threads: int | None  # None: torch's default
    selfref_args: list[str]

    @property
    def shim_dir(self) -> Path:
        return self.tmp / "shims"


def command(variant: str, domain: str, run_dir: Path, setup: Setup) -> list[str]:
    frames, threads = setup.frames, setup.threads
    if variant == "urlb":
        return [
            sys.executable,
            str(setup.urlb / "pretrain.py"),
            "agent=rnd",
            f"domain={domain}",
            "obs_type=states",
            "reward_free=true",
            "agent.hidden_dim=256",
            "agent.batch_size=512",
            "agent.nstep=3",
            "agent.update_every_steps=2",
            f"num_seed_frames={SEED_FRAMES}",
            f"num_train_frames={frames}",
            "action_repeat=1",
            "device=cpu",
            "replay_buffer_num_workers=1",
            "save_video=false",
            "save_train_video=false",
            "use_tb=false",
            "use_wandb=false",
            "snapshots=[]",
            "eval_every_frames=null",  # URLB's pretraining evaluates 10 episodes every 10k frames
            f"seed={SEED}",
            f"hydra.run.dir={run_dir}",
        ]
    return [
        sys.executable,
        "-m",
        "selfref",
        "pretrain",
        "agent=rnd",
        f"domain={domain}",
        f"sr={'on' if variant.startswith('rnd_sr') else 'off'}",
        f"compile={'true' if variant.endswith('_compiled') else 'false'}",
        f"cpu_matmul={'onednn' if '_onednn' in variant else 'blas'}",
        "ddpg.hidden_dim=256",
        "ddpg.batch_size=512",
        "replay.nstep=3",
        "ddpg.update_every_steps=2",
        f"num_seed_frames={SEED_FRAMES}",
        f"num_train_frames={frames}",
        "action_repeat=1",
        "device=cpu",
        f"torch_threads={threads or 0}",
        "tensorboard=false",
        "checkpoint_every_frames=0",
        "snapshots=[]",
        f"seed={SEED}",
        f"root_dir={run_dir.parent}",
        f"run_dir={run_dir}",
        *setup.selfref_args,
    ]


def train_rows(path: Path) -> list[dict[str, float]]:
    """train.csv's rows (frame, total_time, episode_length, ...) as floats."""
    if not path.is_file():
        return []
    with path.open() as f:
        return [
            {k: float(v) for k, v in row.items() if k and v not in ("", None)}
            for row in csv.DictReader(f)
        ]


def steady_fps(rows: list[dict[str, float]]) -> dict[str, float]:
    """Δframes / Δtotal_time from the end of the first episode wholly past the seed frames to
    the end of the last episode."""
    steady = [
        r for r in rows if r["frame"] - r.get("episode_length", EPISODE_FRAMES) >= SEED_FRAMES
    ]
    if len(steady) < 2:
        raise ValueError(f"{len(steady)} logged episode(s) past the seed frames; need 2")
    first, last = steady[0], steady[-1]
    frames = last["frame"] - first["frame"]
    seconds = last["total_time"] - first["total_time"]
    return {
        "fps": frames / seconds,
        "frames": frames,
        "seconds": seconds,
        "from_frame": first["frame"],
        "to_frame": last["frame"],
    }


def run_one(variant: str, domain: str, rnd: int, setup: Setup, label: str) -> dict[str, Any]:
    """One fresh run; its steady-state FPS from its train.csv."""
    run_dir = setup.tmp / f"r{rnd}_{domain}_{variant}"
    env = thread_env(setup.threads)
    report = setup.tmp / f"{run_dir.name}.urlb.json"
    if variant == "urlb":
        path = [str(setup.shim_dir), env.get("PYTHONPATH")]
        env["PYTHONPATH"] = os.pathsep.join(filter(None, path))
        env["VS_URLB_REPORT"] = str(report)
        env["HYDRA_FULL_ERROR"] = "1"
    cmd = command(variant, domain, run_dir, setup)
    frames = setup.frames
    log = setup.tmp / f"{run_dir.name}.log"
    load = os.getloadavg()[0]
    print(f"{label} {VARIANTS[variant]} on {domain} (load {load:.2f}) ...", flush=True)
    start = time.perf_counter()
    with log.open("w") as out:
        proc = subprocess.Popen(
            cmd,
            cwd=setup.tmp,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            while True:
                try:
                    proc.wait(timeout=60)
                    break
                except subprocess.TimeoutExpired:
                    rows = train_rows(run_dir / "train.csv")
                    at = f"frame {int(rows[-1]['frame'])}" if rows else "no episode logged yet"
                    elapsed = time.perf_counter() - start
                    print(f"    {elapsed:5.0f} s, {at} of {frames}", flush=True)
        except BaseException:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)  # the run and URLB's replay worker
            proc.wait()
            raise
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-25:])
        print(tail, file=sys.stderr)
        raise RunFailed(f"{VARIANTS[variant]} on {domain} failed (exit {proc.returncode})", log)
    result: dict[str, Any] = {"round": rnd, "variant": variant, "domain": domain, "wall_s": wall}
    result["load_before"] = load
    try:
        result.update(steady_fps(train_rows(run_dir / "train.csv")))
    except ValueError as exc:
        raise RunFailed(f"{VARIANTS[variant]} on {domain}: {exc}", log) from None
    print(
        f"    done in {wall:.0f} s: {result['fps']:.1f} FPS "
        f"(frames {int(result['from_frame'])}-{int(result['to_frame'])})",
        flush=True,
    )
    if variant == "urlb":
        built = json.loads(report.read_text()) if report.is_file() else {}
        result["urlb_built"] = built
        print(f"    URLB built: {built}", flush=True)
    return result


class RunFailed(Exception):
    def __init__(self, message: str, log: Path) -> None:
        super().__init__(message)
        self.log = log


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--urlb", type=Path, help="a checkout of rll-research/url_benchmark")
    parser.add_argument(
        "--domains", nargs="+", default=["walker", "quadruped"], choices=["walker", "quadruped"]
    )
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=3, help="measured episodes per run")
    parser.add_argument(
        "--variants", nargs="+", default=["urlb", "rnd", "rnd_sr"], choices=list(VARIANTS)
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads on both sides (default: torch's own default)",
    )
    parser.add_argument(
        "--selfref-args",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="extra overrides for both selfref variants, e.g. matmul_precision=medium",
    )
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/vs_urlb.json"))
    parser.add_argument("--keep-logs", action="store_true", help="keep the run directories")
    args = parser.parse_args()
    urlb = check_urlb(args.urlb)
    if args.rounds < 1 or args.episodes < 1:
        fail("--rounds and --episodes must be at least 1")
    if args.threads is not None and args.threads < 1:
        fail("--threads must be at least 1")

    # Seed frames, one warm-up episode, the measured episodes, and 10 frames so that the last
    # episode is logged (URLB logs an episode when the next one starts; its default is 2000010).
    frames = SEED_FRAMES + EPISODE_FRAMES * (1 + args.episodes) + 10
    threads = torch_threads(thread_env(args.threads))
    commit = git_head(urlb)
    print(
        f"URLB {commit or '(not a git checkout)'} at {urlb}; torch threads: {threads} "
        f"({'--threads' if args.threads else 'torch default'}) on both sides; "
        f"{args.episodes} measured episode(s) of {frames} frames per run"
    )
    tmp = Path(tempfile.mkdtemp(prefix="vs_urlb_"))
    setup = Setup(urlb, tmp, frames, args.threads, args.selfref_args)
    write_shims(setup.shim_dir)
    runs: list[dict[str, Any]] = []
    total = args.rounds * len(args.domains) * len(args.variants)
    keep = args.keep_logs
    try:
        for rnd in range(1, args.rounds + 1):
            order = args.variants if rnd % 2 else args.variants[::-1]
            for domain in args.domains:
                for variant in order:
                    label = f"[{len(runs) + 1}/{total}] round {rnd}:"
                    runs.append(run_one(variant, domain, rnd, setup, label))
    except RunFailed as exc:
        keep = True
        print(f"vs_urlb: {exc}; its log: {exc.log}", file=sys.stderr)
        raise SystemExit(1) from None
    finally:
        if keep:
            print(f"logs kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)

    table = summarize(runs, args.domains, args.rounds)
    result = {
        "command": [Path(sys.executable).name, *sys.argv],
        "urlb_commit": commit,
        "urlb_dir": str(urlb),
        "selfref_commit": git_head(Path(__file__).resolve().parent),
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpu": cpu_model(),
            "cpu_count": os.cpu_count(),
            "torch": version("torch"),
            "numpy": version("numpy"),
            "dm_control": version("dm_control"),
            "mujoco": version("mujoco"),
            "hydra-core": version("hydra-core"),
            "torch_threads": threads,
            "threads_from": "--threads (OMP/MKL_NUM_THREADS, torch_threads=)"
            if args.threads
            else "torch default",
        },
        "settings": {
            "obs": "states",
            "agent": "rnd",
            "reward_free": True,
            "hidden_dim": 256,
            "batch_size": 512,
            "nstep": 3,
            "update_every_steps": 2,
            "seed_frames": SEED_FRAMES,
            "warmup_episodes": 1,
            "measured_episodes": args.episodes,
            "num_train_frames": frames,
            "device": "cpu",
            "urlb_replay_workers": 1,
            "urlb_eval": "off",
            "seed": SEED,
            "selfref_extra_overrides": args.selfref_args,
        },
        "fps_measure": "Δframe / Δtotal_time of train.csv from the end of the first episode "
        "wholly past the seed frames to the end of the last episode",
        "shims": SHIMS,
        "runs": runs,
        "summary": table,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


def summarize(runs: list[dict[str, Any]], domains: list[str], rounds: int) -> dict[str, Any]:
    """Print per round and domain each variant's FPS and the ratios to URLB; medians last."""
    fps = {(r["round"], r["domain"], r["variant"]): r["fps"] for r in runs}
    names = [v for v in VARIANTS if any(r["variant"] == v for r in runs)]
    print(
        f"\n{'round':>5} {'domain':<10}"
        + "".join(f"{VARIANTS[v]:>20}" for v in names)
        + "".join(f"{VARIANTS[v] + '/URLB':>26}" for v in names if v != "urlb")
    )
    out: dict[str, Any] = {}
    for domain in domains:
        per_round = []
        for rnd in range(1, rounds + 1):
            row = {v: fps[(rnd, domain, v)] for v in names}
            if "urlb" in row:
                row.update({f"{v}/urlb": row[v] / row["urlb"] for v in names if v != "urlb"})
            per_round.append(row)
        med = {k: median(r[k] for r in per_round) for k in per_round[0]}
        for label, row in [*((str(i + 1), r) for i, r in enumerate(per_round)), ("med", med)]:
            print(
                f"{label:>5} {domain:<10}"
                + "".join(f"{row[v]:20.1f}" for v in names)
                + "".join(f"{row[k]:25.2f}x" for k in row if "/" in k)
            )
        out[domain] = {"per_round": per_round, "median": med}
    return out


if __name__ == "__main__":
    main()
