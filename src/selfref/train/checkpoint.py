"""A run's files that other runs and commands read: snapshots (the networks finetuning starts
from) and checkpoints (everything a run resumes from), their formats and their checks, in one
place for `Workspace` (resume, finetune, `restore`), `selfref distill` and `selfref maze`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from selfref import envs
from selfref.errors import ConfigError
from selfref.sr import SRConfig
from selfref.utils import verified_torch_load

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
        raise ConfigError(f"snapshot not found: {path}; {where}")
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
