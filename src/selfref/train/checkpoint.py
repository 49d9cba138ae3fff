"""A run's files that other runs and commands read: snapshots (the networks finetuning starts
from) and checkpoints (everything a run resumes from), their formats and their checks, in one
place for `Workspace` (resume, finetune, `restore`), `selfref distill` and `selfref maze`."""

from __future__ import annotations

import random
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from selfref import envs
from selfref.errors import ConfigError, SnapshotNotFound
from selfref.sr import SRConfig
from selfref.utils import atomic_torch_save, verified_torch_load

if TYPE_CHECKING:
    from selfref.agents import DDPG
    from selfref.envs.wrapper import Env
    from selfref.sr import SelfReference

SNAPSHOT_FORMAT = "selfref-snapshot/1"
CHECKPOINT_FORMAT = "selfref-checkpoint/1"
CHECKPOINT_NAME = "checkpoint.pt"


def snapshot_path(
    pretrain_dir: str | Path, domain: str, agent: str, seed: int, frames: int
) -> Path:
    """Where pretraining stores, and finetuning looks for, a snapshot:
    `<pretrain_dir>/<domain>/<agent>/seed<seed>/snapshots/snapshot_<frames>.pt`."""
    return (
        Path(pretrain_dir) / domain / agent / f"seed{seed}" / "snapshots" / f"snapshot_{frames}.pt"
    )


def write_snapshot(
    path: Path,
    *,
    agent_name: str,
    domain: str,
    seed: int,
    frames: int,
    obs_dim: int,
    action_dim: int,
    agent: DDPG,
    sr: SRConfig,
    intrinsic_return: float | None,
) -> None:
    """A pretraining snapshot: the networks finetuning starts from (no optimiser moments; with
    SR also its query policy and reference memory), what `load_snapshot` checks them against,
    and the mean intrinsic return of the pretraining episodes so far (the forgetting measure's
    denominator)."""
    atomic_torch_save(
        {
            "format": SNAPSHOT_FORMAT,
            "agent": agent_name,
            "domain": domain,
            "seed": seed,
            "frames": frames,
            "obs_dim": obs_dim,
            "action_dim": action_dim,
            "hidden_dim": agent.hidden_dim,
            "sr": sr.to_dict() if sr.enabled else False,
            "state": agent.snapshot_state_dict(),
            "intrinsic_return": intrinsic_return,
        },
        path,
    )


#: SR settings a snapshot's networks and memory depend on: finetuning must use the same.
SR_ARCH_KEYS = ("mode", "k", "D", "ref_dim", "heads", "encoder", "out_proj")


def load_snapshot(
    path: Path, agent: str, domain: str, hidden_dim: int, sr: SRConfig | None = None
) -> dict[str, Any]:
    """Load and check that a snapshot fits the finetuning run (agent, domain, network size, and
    the Self-Reference architecture)."""
    if not path.is_file():
        available = (
            sorted(int(p.stem.split("_")[-1]) for p in path.parent.glob("snapshot_*.pt"))
            if path.parent.is_dir()
            else []
        )
        where = (
            f"available frames there: {', '.join(map(str, available))}"
            if available
            else f"run `selfref pretrain agent={agent} domain={domain}` first, "
            "or pass snapshot=<path>"
        )
        raise SnapshotNotFound(f"snapshot not found: {path}; {where}", str(path))
    snap = verified_torch_load(
        path, "delete it and rerun its pretraining, or choose another snapshot", weights_only=True
    )
    if not isinstance(snap, dict) or snap.get("format") != SNAPSHOT_FORMAT:
        raise ConfigError(f"{path} is not a selfref snapshot (expected format {SNAPSHOT_FORMAT})")
    for key, want in (("agent", agent), ("domain", domain), ("hidden_dim", hidden_dim)):
        if snap[key] != want:
            setting = "ddpg.hidden_dim" if key == "hidden_dim" else key
            fix = (  # finetune names its domain through the task
                f"finetune on one of its tasks ({', '.join(envs.TASKS[snap[key]])})"
                if key == "domain" and snap[key] in envs.TASKS
                else f"finetune with {setting}={snap[key]}"
            )
            raise ConfigError(
                f"snapshot {path} was pretrained with {key}={snap[key]}, not {key}={want}; "
                f"{fix} or choose another snapshot"
            )
    saved = snap.get("sr") or None
    want_sr = sr is not None and sr.enabled
    if want_sr != bool(saved):
        raise ConfigError(
            f"snapshot {path} was pretrained with sr={'on' if saved else 'off'}; "
            f"finetune with sr={'on' if saved else 'off'} or choose another snapshot"
        )
    if saved and sr is not None:
        for key in SR_ARCH_KEYS:
            if saved[key] != getattr(sr, key):
                raise ConfigError(
                    f"snapshot {path} was pretrained with sr.{key}={saved[key]}, not "
                    f"sr.{key}={getattr(sr, key)}; finetune with sr.{key}={saved[key]}"
                )
    return snap


def read_checkpoint(path: Path, fix: str) -> dict[str, Any]:
    """A run's checkpoint, its checksum verified and its format this version's; `fix` is what
    the one-line error tells the user to do about a damaged file."""
    ckpt = verified_torch_load(path, fix, weights_only=False)  # ours: holds RNG states
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"{path} is not a selfref checkpoint")
    return ckpt


#: What a checkpoint holds besides its format: everything a run continues from as if it had never
#: stopped. `config` is the resolved run config (a resume must not change it), `episode` the
#: episode in progress (None at an episode boundary), `rng` every generator's state
#: (`rng_states`).
CHECKPOINT_KEYS = (
    "config",
    "agent",
    "replay",
    "counters",
    "saved_snapshots",
    "next_eval_frame",
    "last_eval",
    "forgetting",
    "rng",
    "episode",
)


def write_checkpoint(path: Path, **parts: Any) -> None:
    """A run's checkpoint, written atomically: exactly the `CHECKPOINT_KEYS`."""
    if sorted(parts) != sorted(CHECKPOINT_KEYS):
        missing, extra = set(CHECKPOINT_KEYS) - set(parts), set(parts) - set(CHECKPOINT_KEYS)
        raise TypeError(f"checkpoint parts: missing {sorted(missing)}, unknown {sorted(extra)}")
    atomic_torch_save({"format": CHECKPOINT_FORMAT, **parts}, path)


def rng_states(env: Env, eval_env: Env, sr: SelfReference | None) -> dict[str, Any]:
    """Every random generator a run draws from (the checkpoint's `rng`)."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(legacy=False),
        "python": random.getstate(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "env": env.get_rng_state(),
        "eval_env": eval_env.get_rng_state(),
        "sr_eval": sr.eval_rng_states() if sr is not None else None,
    }


def set_rng_states(rng: dict[str, Any], env: Env, eval_env: Env, sr: SelfReference | None) -> None:
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    env.set_rng_state(rng["env"])
    eval_env.set_rng_state(rng["eval_env"])
    if sr is not None and rng.get("sr_eval") is not None:
        sr.set_eval_rng_states(rng["sr_eval"])
