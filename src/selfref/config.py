"""What the commands share about configuration (light: no torch, no simulator)."""

from __future__ import annotations

from typing import Any

#: Settings a resumed run may change: where things are, how and where it logs, how often it
#: checkpoints, what it runs on. Every other setting changes what the run computes, and a
#: resume that changes one is refused (`changed_settings`).
RESUMABLE_KEYS = frozenset(
    {
        "root_dir",
        "run_dir",
        "pretrain_dir",
        "snapshot",  # a path: which snapshot is snapshot_seed/snapshot_ts, compared
        "device",
        "torch_threads",
        "tensorboard",
        "use_wandb",
        "wandb_project",
        "save_video",
        "checkpoint_every_frames",
        "keep_checkpoint",
    }
)


def changed_settings(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """`key: old → new` for each setting (dotted, leaves of nested groups) that differs between
    a run's saved config and the one it is resumed with, skipping `RESUMABLE_KEYS`. A key only
    one side has came or went with a selfref version between the two: its default is what ran."""
    changes = []
    for key in sorted(set(old) & set(new)):
        name = prefix + key
        if not prefix and key in RESUMABLE_KEYS:
            continue
        a, b = old[key], new[key]
        if isinstance(a, dict) and isinstance(b, dict):
            changes += changed_settings(a, b, name + ".")
        elif a != b:
            changes.append(f"{name}: {a!r} → {b!r}")
    return changes
