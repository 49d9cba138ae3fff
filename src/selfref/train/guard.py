"""The non-finite guard: a run stops at the first NaN or infinity, before it reaches a file.

Every value the loop produces that could carry one (an action, a reward, a logged metric, the
networks and optimiser moments) is checked where it appears, and the learned state again before
each checkpoint or snapshot is written, so that no file on disk ever holds one and the last
checkpoint stays a good place to resume from. The guard also words the one-line message of a
failed write, which says the same about what is left on disk.
"""

from __future__ import annotations

import errno
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from selfref.errors import NonFiniteError, WriteFailed
from selfref.train.checkpoint import CHECKPOINT_NAME
from selfref.utils import first_non_finite

if TYPE_CHECKING:
    from selfref.agents import DDPG
    from selfref.sr import SelfReference


class Guard:
    """Checks for one run; `frame()` is the run's current frame, `checkpoint_frame` that of the
    checkpoint on disk (None before the first), which the messages name."""

    def __init__(self, run_dir: Path, tag: str, frame: Callable[[], int]) -> None:
        self.run_dir, self.tag, self.frame = run_dir, tag, frame
        self.checkpoint_frame: int | None = None

    def non_finite(self, what: str, value: object) -> NonFiniteError:
        """The error that stops the run, keeping the last good checkpoint."""
        ckpt = self.run_dir / CHECKPOINT_NAME
        if self.checkpoint_frame is not None and ckpt.exists():
            kept = f"the last good checkpoint (frame {self.checkpoint_frame:,}) is kept: {ckpt}"
        else:
            kept = "no checkpoint had been written yet"
        return NonFiniteError(
            f"{self.tag} non-finite {what} ({value}) at frame {self.frame():,}; stopped "
            f"before it reached a checkpoint or snapshot; {kept} (a lower ddpg.lr or other "
            "settings need a new run directory)"
        )

    def write_failed(self, exc: OSError) -> WriteFailed:
        """Every file is replaced atomically, so what the failed write would have replaced is
        still whole: the run resumes from its last complete checkpoint."""
        ckpt = self.run_dir / CHECKPOINT_NAME
        fix = "free some space" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else "fix that"
        if ckpt.exists() and self.checkpoint_frame is not None:
            then = f"it resumes from its last complete checkpoint (frame {self.checkpoint_frame:,})"
        else:
            then = "it starts over (no checkpoint had been written yet)"
        return WriteFailed(
            f"{self.tag} cannot write {exc.filename or self.run_dir}: {exc.strerror}; "
            f"{fix} and run the same command again: {then}"
        )

    def value(self, what: str, value: float) -> float:
        if not math.isfinite(value):
            raise self.non_finite(what, value)
        return value

    def metrics(self, metrics: dict[str, float]) -> dict[str, float]:
        for name, value in metrics.items():  # a few floats per update: ~1 µs
            if not math.isfinite(value):
                raise self.non_finite(name, value)
        return metrics

    def action(self, action: np.ndarray) -> np.ndarray:
        if not np.isfinite(action).all():
            raise self.non_finite("action", action.tolist())
        return action

    def state(self, state: dict[str, Any], where: str) -> None:
        """Stop unless every tensor in `state` is finite."""
        bad = first_non_finite(state)
        if bad is not None:
            raise self.non_finite(f"{bad} {where}", "nan or inf")


def learned_state(agent: DDPG, sr: SelfReference | None) -> dict[str, Any]:
    """What gradient steps change: every network's parameters and every optimiser's state (by
    reference). Checked at each episode's end and before each save, so that an Adam moment that
    overflowed while the losses stay finite (`ddpg.lr=1e6`) stops the run within an episode.
    Buffers are left out: some hold sentinels (CIC's best return of the skill search starts at
    -inf, SMM's untried skills are NaN), and the statistics among them reach the rewards, which
    are checked each update."""
    state: dict[str, Any] = {
        name: dict(getattr(agent, name).named_parameters())
        for name in ("actor", "critic", "critic_target")
    }
    state["actor_opt"] = agent.actor_opt.state_dict()
    state["critic_opt"] = agent.critic_opt.state_dict()
    if agent.method is not None:
        state["method"] = dict(agent.method.named_parameters())
        state["method_opt"] = {k: o.state_dict() for k, o in agent.method.optimizers().items()}
    if sr is not None and sr.query is not None:
        state["sr_query"] = dict(sr.query.policy.named_parameters())
        state["sr_query_opt"] = sr.query.opt.state_dict()
    return state
