"""Every run setting shared by the methods, declared once: its type, its default and its valid
values, as dataclasses in Hydra's ConfigStore.

`pretrain.yaml` and `finetune.yaml` start from `PretrainConfig` / `FinetuneConfig` and only
select the config groups (`agent`, `sr`) and Hydra's settings. OmegaConf checks each value's
type as it is merged (an override included); `check` checks the ranges and choices the field
metadata declares. Both report one line naming the value and what is valid
(`config.compose` turns OmegaConf's errors into that line). The agent and sr groups are still
checked by their owners (`agents.check_method_settings`, `sr.SRConfig`).

This module imports no torch: a bad value costs a second, not the training stack's import.
"""

from __future__ import annotations

import math
import re
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from selfref.errors import ConfigError, check_range


# ------------------------------------------------------------------------- declaring a value
def _setting(default: Any, factory: Any = None, **rule: Any) -> Any:
    if factory is not None:
        return field(default_factory=factory, metadata=rule)
    return field(default=default, metadata=rule)


def at_least(low: int, default: Any) -> Any:
    """An integer >= `low`."""
    return _setting(default, low=low)


def interval(default: float, low: float, high: float, low_in: bool, high_in: bool) -> Any:
    """A real number in the interval (`low_in`/`high_in`: whether the ends belong to it)."""
    return _setting(default, interval=(low, high, low_in, high_in))


def one_of(default: Any, *choices: Any) -> Any:
    return _setting(default, choices=choices)


def checked_by(default: Any, check: Any, valid: str) -> Any:
    """A value with a check of its own (`check(value)` raises ConfigError); `valid` says what
    it accepts."""
    return _setting(default, check=check, valid=valid)


def check_device(name: object) -> None:
    """`device=` is auto, cpu, cuda, cuda:<index> or mps."""
    if not isinstance(name, str) or not re.fullmatch(r"auto|cpu|mps|cuda(:\d+)?", name):
        raise ConfigError(
            f"device={name!r} is invalid; valid choices: auto, cpu, cuda, cuda:<index>, mps"
        )


#: What `save_video` accepts: off, every evaluation (URLB), or only the final one (the demo).
VIDEO_CHOICES: tuple[bool | str, ...] = (False, True, "last")


def check_save_video(value: Any) -> bool | str:
    if value not in VIDEO_CHOICES or (value != "last" and not isinstance(value, bool)):
        raise ConfigError(f"save_video={value!r} is invalid; valid values: false, true, last")
    return value  # type: ignore[no-any-return]


SNAPSHOTS = "valid values: a list of frame counts >= 1, e.g. [100000,500000]"


def _check_snapshots(value: Any) -> None:
    shown = OmegaConf.to_container(value) if OmegaConf.is_config(value) else value
    if not isinstance(shown, list) or not all(
        isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in shown
    ):
        raise ConfigError(f"snapshots={shown!r} is invalid; {SNAPSHOTS}")


# ------------------------------------------------------------------------------ the settings
@dataclass
class ReplayConfig:
    capacity: int = at_least(1, 1_000_000)
    nstep: int = at_least(1, 3)
    discount: float = interval(0.99, 0.0, 1.0, False, True)
    #: true: URLB's sampling (finished episodes only, whole n-step horizons only); false: every
    #: transition, the current episode's included, horizons truncated at the episode's end.
    urlb_sampling: bool = False


@dataclass
class DDPGConfig:
    hidden_dim: int = at_least(1, 256)
    batch_size: int = at_least(1, 512)
    lr: float = interval(1.0e-4, 0.0, math.inf, False, False)
    critic_target_tau: float = interval(0.01, 0.0, 1.0, False, True)
    update_every_steps: int = at_least(1, 2)
    #: A number or 'linear(init,final,duration)'.
    stddev_schedule: Any = 0.2
    stddev_clip: float = interval(0.3, 0.0, math.inf, True, False)


@dataclass
class InitConfig:
    """What finetuning takes from the snapshot (URLB's `init_from`; docs/fidelity.md)."""

    critic: bool = True  # the critic's trunk (ProtoRL: the whole critic), URLB's init_critic
    critic_target: bool = False  # false (URLB): the target critic keeps its fresh weights
    method: bool = True  # the method's own networks (URLB: ProtoRL's only; APS needs them)


@dataclass
class CommonConfig:
    """Settings of pretraining and finetuning alike."""

    seed: int = at_least(0, 0)
    device: str = checked_by(
        "auto", check_device, "valid choices: auto, cpu, cuda, cuda:<index>, mps"
    )  # auto = cuda when available, else cpu
    action_repeat: int = at_least(1, 1)
    num_seed_frames: int = at_least(0, 4000)  # uniform random actions before the first update
    root_dir: str = "runs"  # every run directory lives under it
    tensorboard: bool = True
    #: Also log to Weights & Biases (pip install -e '.[wandb]'; WANDB_MODE=offline works).
    use_wandb: bool = False
    wandb_project: str = "selfref"
    #: Evaluation videos, <run_dir>/eval_video/<frame>.mp4 (pip install -e '.[video]'): false,
    #: true (the first episode of every evaluation, URLB's save_video) or last (the final one).
    save_video: Any = checked_by(False, check_save_video, "valid values: false, true, last")  # noqa: RUF009 (a field)
    torch_threads: int = at_least(0, 0)  # intra-op threads; 0 = PyTorch's default
    #: 'highest' = exact fp32 matmuls. 'medium' lets oneDNN (AMX/AVX512-BF16 CPUs) or CUDA use
    #: bf16 inputs with fp32 accumulation: ~1.4x faster updates, ~1e-2 relative matmul error.
    matmul_precision: str = one_of("highest", "highest", "high", "medium")
    #: A resumable checkpoint (at an episode boundary) every so many frames; 0 = never.
    checkpoint_every_frames: int = at_least(0, 100_000)
    keep_checkpoint: bool = False  # false: delete it once the run has finished
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    #: The config groups (`agent=<method>`, `sr=on|off`), checked by their owners.
    agent: Any = None
    sr: Any = None


@dataclass
class PretrainConfig(CommonConfig):
    """Reward-free pretraining on the domain's primal task; snapshots at the listed frames."""

    phase: str = "pretrain"
    domain: str = "walker"
    num_train_frames: int = at_least(1, 2_000_010)
    snapshots: list[int] = _setting(  # noqa: RUF009 (a field)
        None,
        lambda: [100_000, 500_000, 1_000_000, 2_000_000],
        check=_check_snapshots,
        valid=SNAPSHOTS,
    )
    run_dir: str = "${root_dir}/pretrain/${domain}/${run_name:${agent.name},${sr}}/seed${seed}"


@dataclass
class FinetuneConfig(CommonConfig):
    """Finetuning on the task reward from a pretraining snapshot (agent=ddpg: from scratch)."""

    phase: str = "finetune"
    task: str = "walker_stand"
    snapshot_ts: int = at_least(0, 100_000)  # pretraining frames of the snapshot to start from
    snapshot: Optional[str] = None  # noqa: UP045 (OmegaConf reads typing.Optional)  # or a file
    snapshot_seed: int = "${seed}"  # type: ignore[assignment]  # which pretraining seed's
    pretrain_dir: str = "${root_dir}/pretrain"
    num_train_frames: int = at_least(1, 100_010)
    eval_every_frames: int = at_least(0, 10_000)
    #: The score is their mean: none would make it NaN.
    num_eval_episodes: int = at_least(1, 10)
    snapshots: list[int] = _setting(None, list, check=_check_snapshots, valid=SNAPSHOTS)  # noqa: RUF009
    init: InitConfig = field(default_factory=InitConfig)
    #: Forgetting measures (the paper's policy-change table): KL of the finetuning policy from
    #: the frozen pretrained one, and the intrinsic return at forgetting_step steps over the
    #: pretraining mean.
    forgetting: bool = False
    forgetting_step: int = at_least(0, 10_000)
    run_dir: str = (
        "${root_dir}/finetune/${task}/${run_name:${agent.name},${sr}}"
        "/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}"
    )


#: The schema each primary config starts from (its defaults list's first entry).
SCHEMAS = {"pretrain": PretrainConfig, "finetune": FinetuneConfig}


def register() -> None:
    """Put the schemas in Hydra's ConfigStore (as `<phase>_schema`)."""
    store = ConfigStore.instance()
    for phase, node in SCHEMAS.items():
        store.store(name=f"{phase}_schema", node=node)


register()


# ---------------------------------------------------------------------------------- checking
def _rules(cls: type = CommonConfig, prefix: str = "") -> dict[str, dict[str, Any]]:
    """{dotted key: its field's metadata, plus its type} for every declared setting."""
    out: dict[str, dict[str, Any]] = {}
    for f in fields(cls):
        default = f.default_factory() if f.default_factory is not MISSING else f.default
        if is_dataclass(default):
            out.update(_rules(type(default), f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = {**f.metadata, "type": f.type}
    return out


RULES: dict[str, dict[str, Any]] = {}
for _cls in SCHEMAS.values():
    RULES.update(_rules(_cls))


def valid_values(key: str) -> str:
    """What `key` accepts, as the one-line errors say it."""
    rule = RULES.get(key, {})
    if "valid" in rule:
        return str(rule["valid"])
    if "low" in rule:
        return f"valid values: integers >= {rule['low']}"
    if "interval" in rule:
        low, high, low_in, high_in = rule["interval"]
        return f"valid range: {'[' if low_in else '('}{low:g}, {high:g}{']' if high_in else ')'}"
    if "choices" in rule:
        return f"valid choices: {', '.join(map(str, rule['choices']))}"
    kind = str(rule.get("type", ""))
    if kind == "bool":
        return "valid values: true, false"
    if kind == "int":
        return "valid values: integers"
    if kind == "float":
        return "valid values: real numbers"
    return "see selfref/schema.py"


def check(cfg: DictConfig) -> None:
    """The declared ranges and choices of a composed config (types were checked on merge; a
    config loaded from a run's config.yaml gets its types checked here too)."""
    for key, rule in RULES.items():
        if OmegaConf.select(cfg, key, default=MISSING) is MISSING:
            continue  # the other phase's setting, or one an old config.yaml lacks
        value = OmegaConf.select(cfg, key)
        if "check" in rule:
            rule["check"](value)
            continue
        kind = str(rule["type"])
        if "low" in rule or kind == "int":
            low = rule.get("low", -math.inf)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ConfigError(f"{key}={value!r} is invalid; {valid_values(key)}")
        elif "interval" in rule:
            check_range(key, value, *rule["interval"])
        elif "choices" in rule:
            if value not in rule["choices"]:
                raise ConfigError(f"unknown {key} {value!r}; {valid_values(key)}")
        elif kind == "bool" and not isinstance(value, bool):
            raise ConfigError(f"{key}={value!r} is invalid; {valid_values(key)}")
