"""Agent registry: `ddpg` (no URL method) and the URL methods, by their config names."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from selfref.agents.aps import APS
from selfref.agents.apt import APT
from selfref.agents.base import URLMethod
from selfref.agents.cic import CIC
from selfref.agents.ddpg import DDPG
from selfref.agents.diayn import DIAYN
from selfref.agents.disagreement import Disagreement
from selfref.agents.extra import ExtraInput, ExtraModule
from selfref.agents.icm import ICM
from selfref.agents.moss import MOSS
from selfref.agents.proto import ProtoRL
from selfref.agents.rnd import RND
from selfref.agents.smm import SMM
from selfref.errors import ConfigError
from selfref.schema import method_config

#: In the paper's order: knowledge-based, data-based, competence-based.
_ORDER: tuple[type[URLMethod], ...] = (
    ICM,
    Disagreement,
    RND,
    APT,
    ProtoRL,
    DIAYN,
    SMM,
    APS,
    CIC,
    MOSS,
)
METHODS: dict[str, type[URLMethod]] = {cls.name: cls for cls in _ORDER}
AGENTS: tuple[str, ...] = ("ddpg", *METHODS)


def check_agent(name: str, pretrain: bool = False) -> None:
    valid = tuple(METHODS) if pretrain else AGENTS
    if name not in valid:
        hint = " (ddpg has no intrinsic reward; it only finetunes)" if name == "ddpg" else ""
        raise ConfigError(f"unknown agent {name!r}{hint}; valid choices: {', '.join(valid)}")


def make_agent(
    name: str,
    obs_dim: int,
    action_dim: int,
    device: torch.device,
    ddpg: dict[str, Any],
    method_kwargs: dict[str, Any],
    num_expl_steps: int,
    extra: Callable[[int], ExtraInput] | None = None,
) -> DDPG:
    """DDPG with the named method plugged in. `method_kwargs` are the method's own settings
    (the agent group's keys but `name`: `selfref.schema.MethodConfig`); `extra` builds an
    add-on's extra input given the method's skill width (Self-Reference:
    `selfref.sr.make_agent`)."""
    check_agent(name)
    method = None
    if name != "ddpg":
        cfg = method_config({"name": name, **method_kwargs})
        method = METHODS[name](obs_dim, action_dim, hidden_dim=ddpg["hidden_dim"], cfg=cfg)
    return DDPG(
        obs_dim,
        action_dim,
        device,
        method=method,
        hidden_dim=ddpg["hidden_dim"],
        lr=ddpg["lr"],
        critic_target_tau=ddpg["critic_target_tau"],
        stddev_schedule=ddpg["stddev_schedule"],
        stddev_clip=ddpg["stddev_clip"],
        num_expl_steps=num_expl_steps,
        extra=None if extra is None else extra(method.skill_dim if method is not None else 0),
    )


__all__ = [
    "AGENTS",
    "APS",
    "APT",
    "CIC",
    "DDPG",
    "DIAYN",
    "ICM",
    "METHODS",
    "MOSS",
    "RND",
    "SMM",
    "Disagreement",
    "ExtraInput",
    "ExtraModule",
    "ProtoRL",
    "URLMethod",
    "check_agent",
    "make_agent",
]
