"""An agent with Self-Reference: `selfref.agents.make_agent` with SR as its extra input."""

from __future__ import annotations

from typing import Any

import torch

from selfref.agents import DDPG
from selfref.agents import make_agent as make_plain_agent
from selfref.sr.module import SelfReference, SRConfig


def make_agent(
    name: str,
    obs_dim: int,
    action_dim: int,
    device: torch.device,
    ddpg: dict[str, Any],
    method_kwargs: dict[str, Any],
    num_expl_steps: int,
    sr_cfg: SRConfig | None = None,
    sr_archive: int = 0,
    seed: int = 0,
) -> DDPG:
    """DDPG with the named method, and Self-Reference when `sr_cfg.enabled` (`sr_archive`: how
    many past states its memory keeps addressable)."""
    extra = None
    if sr_cfg is not None and sr_cfg.enabled:
        cfg = sr_cfg

        def extra(skill_dim: int) -> SelfReference:
            return SelfReference(cfg, obs_dim, skill_dim, device, max(sr_archive, cfg.window), seed)

    return make_plain_agent(
        name, obs_dim, action_dim, device, ddpg, method_kwargs, num_expl_steps, extra
    )


def self_reference(agent: DDPG) -> SelfReference | None:
    """The agent's Self-Reference, if its extra input is one."""
    return agent.extra if isinstance(agent.extra, SelfReference) else None
