"""Agent registry: `ddpg` (no URL method) and the URL methods, by their config names."""

from __future__ import annotations

import inspect
import math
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
from selfref.errors import ConfigError, check_range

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


#: Real-valued method settings with a range narrower than "finite": (low, high, low included,
#: high included). The others (scales, coefficients) may be any finite number.
FLOAT_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "lr": (0.0, math.inf, False, False),
    "sp_lr": (0.0, math.inf, False, False),
    "vae_lr": (0.0, math.inf, False, False),
    "temperature": (0.0, math.inf, False, False),
    "tau": (0.0, math.inf, False, False),
    "predictor_target_tau": (0.0, 1.0, False, True),
    "knn_clip": (0.0, math.inf, True, False),
    "clip_val": (0.0, math.inf, False, False),
    "vae_beta": (0.0, math.inf, True, False),
    "partitions": (0.0, math.inf, False, False),
}


def check_method_settings(name: str, kwargs: dict[str, Any]) -> None:
    """Refuse a method setting of the wrong type or range in one line, by the constructor's
    annotation: a switch is true/false (not read by its truthiness), every integer setting is a
    size or a count (>= 1), a real one finite and within `FLOAT_RANGES`."""
    if name not in METHODS:
        return
    params = inspect.signature(METHODS[name].__init__).parameters
    for key, value in kwargs.items():
        param = params.get(key)
        kind = None if param is None else param.annotation
        is_bool = isinstance(value, bool)
        if kind in (bool, "bool") and not is_bool:
            raise ConfigError(f"agent.{key}={value!r} is invalid; valid values: true, false")
        if kind in (int, "int") and (not isinstance(value, int) or is_bool or value < 1):
            raise ConfigError(f"agent.{key}={value!r} is invalid; valid values: integers >= 1")
        if kind in (float, "float"):
            check_range(
                f"agent.{key}", value, *FLOAT_RANGES.get(key, (-math.inf, math.inf, False, False))
            )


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
    """DDPG with the named method plugged in. `method_kwargs` are the agent yaml's own keys;
    `extra` builds an add-on's extra input given the method's skill width (Self-Reference:
    `selfref.sr.make_agent`)."""
    check_agent(name)
    method = None
    if name != "ddpg":
        check_method_settings(name, method_kwargs)
        method = METHODS[name](obs_dim, action_dim, hidden_dim=ddpg["hidden_dim"], **method_kwargs)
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
