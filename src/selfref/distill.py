"""`selfref distill <finetune run dir>`: the SR policy distilled into the plain actor.

Self-Reference costs a retrieval and an attention at every action; the paper's optional
distillation phase (§4.4) removes that cost at deployment. The finetuned SR agent is the teacher;
the student is the baseline actor (`Actor` without reference input, same hidden size). Every
replay transition's action is relabelled with the teacher's mean action for its state, computed
with the references the run retrieved for that state (the stored `sr_keys`), and the student is
fitted to them by maximum likelihood under a fixed-std Gaussian, i.e. MSE on the mean, with Adam
and a cosine learning-rate schedule. Teacher and student are then evaluated on the same episodes.

The teacher comes from the run's final checkpoint, which a finished run keeps only with
`keep_checkpoint=true` (it holds the agent, the whole reference memory and the replay).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from torch import Tensor

from selfref import envs
from selfref.agents import DDPG
from selfref.agents.ddpg import Actor
from selfref.errors import ConfigError, first_line
from selfref.sr import SelfReference, SRConfig, self_reference
from selfref.train.checkpoint import CHECKPOINT_NAME, read_checkpoint
from selfref.train.workspace import run_agent
from selfref.utils import (
    atomic_torch_save,
    atomic_write_text,
    flush_denormals,
    make_adam,
    pick_device,
    set_seed,
)

RESULT_NAME = "distill.json"
STUDENT_NAME = "student.pt"
STUDENT_FORMAT = "selfref-student/1"
#: How to make a run this command accepts (said in the errors that refuse one).
HOW = "finetune with sr=on keep_checkpoint=true to make a distillable run"

Log = Callable[[str], None]


# ------------------------------------------------------------------------------------ the teacher
@dataclass
class Teacher:
    """A finished SR finetune run, restored from its final checkpoint."""

    run_dir: Path
    cfg: DictConfig
    agent: DDPG
    task: str
    result: dict[str, Any]
    replay: dict[str, Any]  # the checkpoint's replay state (written rows only)
    global_step: int

    @property
    def sr(self) -> SelfReference | None:
        return self_reference(self.agent)

    @property
    def tag(self) -> str:
        sr = SRConfig.from_dict(OmegaConf.to_container(self.cfg.sr))  # type: ignore[arg-type]
        return f"[distill {self.task} {self.cfg.agent.name}{sr.tag} s{self.cfg.seed}]"


def check_run(run_dir: str | Path) -> Path:
    """Refuse, with one line naming the bad value, anything but a finished SR finetune run
    that kept its final checkpoint; cheap checks only (the checkpoint is not read)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise ConfigError(f"run directory {str(run)!r} is not a directory")
    config = run / "config.yaml"
    if not config.is_file():
        raise ConfigError(f"{run} has no config.yaml: not a selfref run directory")
    cfg = OmegaConf.load(config)
    phase = OmegaConf.select(cfg, "phase")
    if phase != "finetune":
        raise ConfigError(f"{run} is a phase={phase} run, not a finetune run; {HOW}")
    if not OmegaConf.select(cfg, "sr.enabled", default=False):
        raise ConfigError(f"{run} was finetuned with sr=off: there is no SR teacher; {HOW}")
    mode = OmegaConf.select(cfg, "sr.mode")
    if mode == "noise":
        raise ConfigError(
            f"{run} was finetuned with sr.mode=noise: its references are not stored, so its "
            "actions cannot be relabelled; distill a run of another sr.mode"
        )
    if not (run / "result.json").is_file():
        raise ConfigError(f"{run} is unfinished (no result.json); let the run finish first")
    if not (run / CHECKPOINT_NAME).is_file():
        raise ConfigError(
            f"{run} kept no final {CHECKPOINT_NAME} (it ran with keep_checkpoint=false); {HOW} "
            "(to redo this run, delete its result.json first)"
        )
    return run


def load_teacher(run_dir: str | Path, device: torch.device) -> Teacher:
    """The agent (networks, method, SR query module and reference memory) as it finished."""
    run = check_run(run_dir)
    path = run / CHECKPOINT_NAME
    ckpt = read_checkpoint(path, "rerun the teacher's finetuning with keep_checkpoint=true")
    result = json.loads((run / "result.json").read_text())
    cfg = OmegaConf.create(ckpt["config"])
    assert isinstance(cfg, DictConfig)
    step = int(ckpt["counters"]["global_step"])
    frame = step * int(cfg.action_repeat)
    if frame != result.get("finetune_frames"):
        raise ConfigError(
            f"{path} is from frame {frame}, not the final frame {result.get('finetune_frames')}: "
            f"not the run's final state; {HOW}"
        )
    task = str(cfg.task)
    env = envs.make(task, int(cfg.seed), int(cfg.action_repeat))
    seed_steps = int(cfg.num_seed_frames) // int(cfg.action_repeat)
    agent = run_agent(cfg, env, device)  # the run's own construction
    try:
        agent.load_state_dict(ckpt["agent"])
    except (RuntimeError, KeyError) as exc:  # saved by a version with other networks
        raise ConfigError(
            f"{path} does not fit this version's {cfg.agent.name}: {first_line(exc)}"
        ) from None
    if agent.method is not None:
        agent.method.start_finetune(seed_steps)  # the skill logic the run evaluated with
    return Teacher(run, cfg, agent, task, result, ckpt["replay"], step)


# --------------------------------------------------------------------------------- relabelling
@dataclass
class Relabelled:
    """The distillation dataset: replay states (and skills) with the teacher's mean actions."""

    rows: np.ndarray  # replay rows the states come from (transition starts)
    obs: Tensor
    skill: Tensor | None
    target: Tensor


def transition_rows(episode: np.ndarray, capacity: int) -> np.ndarray:
    """Rows from which a transition was taken: the next row belongs to the same episode (an
    episode's final state and the newest row have none; the ring wraps once full)."""
    full = len(episode) >= capacity
    following = np.roll(episode, -1) if full else np.append(episode[1:], -1)
    return np.flatnonzero(episode == following)


@torch.no_grad()
def relabel(teacher: Teacher, chunk: int = 4096) -> Relabelled:
    """The teacher's deterministic (eval-mode) action for every replay transition's state, with
    the references the run retrieved for that state at act time."""
    agent, sr = teacher.agent, teacher.sr
    assert sr is not None
    arrays = teacher.replay["arrays"]
    rows = transition_rows(arrays["episode"].numpy(), int(teacher.cfg.replay.capacity))
    index = torch.as_tensor(rows)
    device = agent.device
    obs = arrays["obs"][index].to(device)
    keys = arrays["extra/sr_keys"][index]
    skill = arrays["extra/skill"][index].to(device) if agent.skill_dim else None
    target = torch.empty(len(rows), agent.action_dim, device=device)
    for start in range(0, len(rows), chunk):
        part = slice(start, start + chunk)
        refs = sr.references(keys[part], len(keys[part]))
        target[part] = agent.actor(obs[part], None if skill is None else skill[part], refs)
    return Relabelled(rows, obs, skill, target)


# ---------------------------------------------------------------------------------- the student
def make_student(obs_dim: int, action_dim: int, hidden_dim: int, skill_dim: int = 0) -> Actor:
    """The baseline methods' actor: no reference input, no aggregator."""
    return Actor(obs_dim, action_dim, hidden_dim, skill_dim)


def cosine_lr(lr: float, step: int, total: int) -> float:
    """Cosine annealing from `lr` to 0 over `total` optimiser steps."""
    return 0.5 * lr * (1.0 + math.cos(math.pi * step / total))


def train_student(
    student: Actor,
    obs: Tensor,
    target: Tensor,
    skill: Tensor | None = None,
    *,
    epochs: int = 200,
    lr: float = 1e-3,
    batch_size: int = 512,
    seed: int = 0,
    log: Log | None = None,
) -> dict[str, list[float]]:
    """Fit the student's mean to the teacher's. With a Gaussian of fixed std σ, −log π(a|s) =
    ‖a − μ(s)‖²/(2σ²) + const, so maximum likelihood of the relabelled actions is MSE on μ.
    Returns the per-epoch mean loss and the learning rate each epoch started with."""
    n = len(obs)
    steps_per_epoch = math.ceil(n / batch_size)
    total = epochs * steps_per_epoch
    opt = make_adam(student.parameters(), lr)
    gen = torch.Generator().manual_seed(seed)
    history: dict[str, list[float]] = {"loss": [], "lr": []}
    every = max(1, epochs // 20)
    start = time.perf_counter()
    step = 0
    student.train()
    for epoch in range(epochs):
        history["lr"].append(cosine_lr(lr, step, total))
        order = torch.randperm(n, generator=gen).to(obs.device)
        loss_sum = torch.zeros((), device=obs.device)
        for first in range(0, n, batch_size):
            idx = order[first : first + batch_size]
            for group in opt.param_groups:
                group["lr"] = cosine_lr(lr, step, total)
            mu = student(obs[idx], None if skill is None else skill[idx])
            loss = F.mse_loss(mu, target[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_sum += loss.detach() * len(idx)
            step += 1
        history["loss"].append(loss_sum.item() / n)
        done = epoch + 1
        if log is not None and (done % every == 0 or done in (1, epochs)):
            elapsed = time.perf_counter() - start
            eta = datetime.timedelta(seconds=round(elapsed / done * (epochs - done)))
            log(
                f"epoch {done}/{epochs} loss {history['loss'][-1]:.3e} "
                f"lr {history['lr'][-1]:.2e} eta {eta}"
            )
    student.eval()
    return history


# --------------------------------------------------------------------------------- evaluation
Policy = Callable[[np.ndarray], np.ndarray]


@dataclass
class Evaluation:
    returns: list[float]
    first_obs: list[np.ndarray]  # each episode's initial state: the episodes' identity
    act_ms: float  # median time of one action (the teacher's includes retrieval)


def evaluate(policy: Policy, env: envs.Env, episodes: int) -> Evaluation:
    returns, first, times = [], [], []
    clock = time.perf_counter
    for _ in range(episodes):
        time_step = env.reset()
        first.append(time_step.observation.copy())
        total = 0.0
        while not time_step.last():
            t0 = clock()
            action = policy(time_step.observation)
            times.append(clock() - t0)
            time_step = env.step(action)
            total += time_step.reward
        returns.append(total)
    return Evaluation(returns, first, statistics.median(times) * 1e3)


def teacher_policy(teacher: Teacher, meta: dict[str, np.ndarray]) -> Policy:
    """As the run evaluated: the query module's mean query, evaluation states not stored."""
    agent, sr = teacher.agent, teacher.sr
    assert sr is not None

    def act(obs: np.ndarray) -> np.ndarray:
        keys, _ = sr.retrieve(obs, meta.get("skill"), explore=False, store=False)
        return agent.act(obs, meta, teacher.global_step, True, extra_keys=keys)

    return act


def student_policy(student: Actor, meta: dict[str, np.ndarray], device: torch.device) -> Policy:
    skill = None
    if "skill" in meta:
        skill = torch.as_tensor(meta["skill"], device=device).unsqueeze(0)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            mu = student(torch.as_tensor(obs, device=device).unsqueeze(0), skill)
        return mu[0].cpu().numpy()

    return act


def evaluate_both(
    teacher: Teacher, student: Actor, episodes: int, env_seed: int, device: torch.device
) -> dict[str, Evaluation]:
    """Teacher and student on the same episodes: one fresh env each, seeded alike, and one meta
    for all episodes, as the run's own evaluation draws it."""
    agent = teacher.agent
    meta = agent.method.init_meta() if agent.method is not None else {}
    repeat = int(teacher.cfg.action_repeat)
    evals = {
        "teacher": evaluate(
            teacher_policy(teacher, meta), envs.make(teacher.task, env_seed, repeat), episodes
        ),
        "student": evaluate(
            student_policy(student, meta, device),
            envs.make(teacher.task, env_seed, repeat),
            episodes,
        ),
    }
    same = all(
        np.array_equal(a, b)
        for a, b in zip(evals["teacher"].first_obs, evals["student"].first_obs, strict=True)
    )
    if not same:  # a broken env seeding would make the comparison meaningless
        raise RuntimeError("teacher and student were evaluated on different episodes")
    return evals


def save_student(path: Path, teacher: Teacher, student: Actor) -> None:
    """The student's weights and what `make_student` needs to rebuild it."""
    agent = teacher.agent
    atomic_torch_save(
        {
            "format": STUDENT_FORMAT,
            "task": teacher.task,
            "obs_dim": agent.obs_dim,
            "action_dim": agent.action_dim,
            "hidden_dim": agent.hidden_dim,
            "skill_dim": agent.skill_dim,
            "teacher_run": str(teacher.run_dir.resolve()),
            "actor": {k: v.cpu() for k, v in student.state_dict().items()},
        },
        path,
    )


# ----------------------------------------------------------------------------------- the command
def _check_settings(epochs: int, lr: float, batch_size: int, episodes: int) -> None:
    for name, value in (("epochs", epochs), ("batch_size", batch_size), ("episodes", episodes)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"{name}={value!r} is invalid; valid values: integers >= 1")
    if not (isinstance(lr, int | float) and math.isfinite(lr) and lr > 0):
        raise ConfigError(f"lr={lr!r} is invalid; valid values: numbers > 0")


def distill(
    run_dir: str | Path,
    epochs: int = 200,
    lr: float = 1e-3,
    batch_size: int = 512,
    episodes: int = 10,
    seed: int = 0,
    eval_seed: int | None = None,
    device: str = "auto",
    out: str | Path | None = None,
    force: bool = False,
    log: Log | None = print,
) -> dict[str, Any]:
    """Distill a finished SR finetune run into a plain actor; writes `distill.json` (and the
    student's weights, `student.pt`) into `out` (default: the run directory) and returns the
    result. `eval_seed` (default: the run's seed + 10,000, its own evaluation env's seed) seeds
    one fresh env for each policy, so both are scored on the same episodes."""
    _check_settings(epochs, lr, batch_size, episodes)
    run = check_run(run_dir)
    out_dir = run if out is None else Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {str(out_dir)!r} is not a directory")
    result_path, student_path = out_dir / RESULT_NAME, out_dir / STUDENT_NAME
    for path in (result_path, student_path):
        if path.exists() and not force:
            raise ConfigError(f"{path} exists; pass --force to overwrite it")
    set_seed(seed)
    flush_denormals()
    dev = pick_device(device)
    started = time.perf_counter()

    teacher = load_teacher(run, dev)
    tag = teacher.tag
    say: Log = (lambda msg: log(f"{tag} {msg}")) if log is not None else (lambda msg: None)
    t0 = time.perf_counter()
    data = relabel(teacher)
    say(f"relabelled {len(data.rows):,} replay states in {time.perf_counter() - t0:.1f} s")

    agent = teacher.agent
    torch.manual_seed(seed)
    student = make_student(agent.obs_dim, agent.action_dim, agent.hidden_dim, agent.skill_dim)
    student.to(dev)
    history = train_student(
        student,
        data.obs,
        data.target,
        data.skill,
        epochs=epochs,
        lr=lr,
        batch_size=batch_size,
        seed=seed,
        log=say,
    )
    with torch.no_grad():
        fit = F.mse_loss(student(data.obs, data.skill), data.target).item()

    cfg = teacher.cfg
    env_seed = int(cfg.seed) + 10_000 if eval_seed is None else eval_seed
    evals = evaluate_both(teacher, student, episodes, env_seed, dev)
    teacher_return = float(np.mean(evals["teacher"].returns))
    student_return = float(np.mean(evals["student"].returns))
    percent = 100.0 * student_return / teacher_return if teacher_return != 0 else None

    summary: dict[str, Any] = {
        "run_dir": str(run.resolve()),
        "agent": str(cfg.agent.name),
        "sr_mode": str(cfg.sr.mode),
        "task": teacher.task,
        "seed": int(cfg.seed),
        "finetune_frames": teacher.result.get("finetune_frames"),
        "student_return": student_return,
        "teacher_return": teacher_return,
        "student_percent_of_teacher": percent,
        "student_returns": evals["student"].returns,
        "teacher_returns": evals["teacher"].returns,
        "act_ms": {"teacher": evals["teacher"].act_ms, "student": evals["student"].act_ms},
        "parameters": {
            "teacher_actor": sum(p.numel() for p in agent.actor.parameters()),
            "student": sum(p.numel() for p in student.parameters()),
        },
        "train": {
            "states": len(data.rows),
            "first_loss": history["loss"][0],
            "final_loss": history["loss"][-1],
            "final_mse": fit,
        },
        "settings": {
            "epochs": epochs,
            "lr": lr,
            "lr_schedule": "cosine to 0, per optimiser step",
            "batch_size": batch_size,
            "loss": "mse on the mean (fixed-std Gaussian maximum likelihood)",
            "episodes": episodes,
            "eval_env_seed": env_seed,
            "seed": seed,
            "device": str(dev),
        },
        "student_weights": str(student_path.resolve()),
        "seconds": round(time.perf_counter() - started, 1),
    }
    save_student(student_path, teacher, student)
    atomic_write_text(result_path, json.dumps(summary, indent=2) + "\n")
    pct = "n/a" if percent is None else f"{percent:.1f}%"
    say(
        f"student {student_return:.1f} vs teacher {teacher_return:.1f} ({pct} of the teacher) "
        f"over {episodes} episodes; act {summary['act_ms']['student']:.2f} vs "
        f"{summary['act_ms']['teacher']:.2f} ms; {result_path}"
    )
    return summary


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="selfref distill",
        description="Distill a finished sr=on finetune run (keep_checkpoint=true) into the "
        "plain actor and compare both on the same evaluation episodes.",
    )
    p.add_argument("run_dir", help="the finetune run directory (holds result.json)")
    p.add_argument("--epochs", type=int, default=200, help="passes over the replay (200)")
    p.add_argument("--lr", type=float, default=1e-3, help="initial Adam learning rate (1e-3)")
    p.add_argument("--batch-size", type=int, default=512, help="minibatch size (512)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes (10)")
    p.add_argument("--seed", type=int, default=0, help="student init and batch order (0)")
    p.add_argument(
        "--eval-seed", type=int, default=None, help="evaluation env seed (run seed + 10000)"
    )
    p.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: default)")
    p.add_argument("--out", default=None, help="output directory (default: the run directory)")
    p.add_argument("--force", action="store_true", help="overwrite an existing distill.json")
    return p


def main(argv: Sequence[str]) -> None:
    args = _parser().parse_args(list(argv))
    try:
        if args.threads < 0:
            raise ConfigError(f"--threads={args.threads} is invalid; valid values: integers >= 0")
        if args.threads:
            torch.set_num_threads(args.threads)
        distill(
            args.run_dir,
            epochs=args.epochs,
            lr=args.lr,
            batch_size=args.batch_size,
            episodes=args.episodes,
            seed=args.seed,
            eval_seed=args.eval_seed,
            device=args.device,
            out=args.out,
            force=args.force,
        )
    except ConfigError as exc:
        print(f"selfref: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
