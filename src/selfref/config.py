"""Configuration for every command: where the configs live, how a run's config is composed and
checked, how a sweep's overrides expand, and which settings a resumed run may change.

Everything goes through Hydra's public API (`hydra.compose`, the override grammar of
`hydra.core.override_parser`) and OmegaConf's. A bad override, an interpolation that does not
resolve or an unwritable run directory becomes one `ConfigError` line, before anything is
created.
"""

from __future__ import annotations

import itertools
import re
import tempfile
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import (
    ConfigAttributeError,
    ConfigKeyError,
    OmegaConfBaseException,
    ValidationError,
)

from selfref import envs, schema
from selfref.errors import ConfigError, first_line

CONFIG_PATH = str(Path(__file__).parent / "configs")
schema.register()  # the yaml configs start from its dataclasses


def _run_name(agent: str, sr: DictConfig) -> str:
    """`<agent>`, or with Self-Reference `<agent>_sr[-<mode>][-<setting><value>…]`: the name
    runs and snapshots are filed under (the `run_dir` interpolation)."""
    try:
        return agent + schema.SRConfig.from_dict(OmegaConf.to_container(sr)).tag  # type: ignore[arg-type]
    except (ConfigError, TypeError):
        return agent + "_sr-invalid"  # the workspace refuses the run with the precise error


OmegaConf.register_new_resolver("run_name", _run_name, replace=True)
OmegaConf.register_new_resolver(
    "pt_frames", lambda agent, ts: 0 if agent == "ddpg" else ts, replace=True
)

#: Hydra's global state allows one initialised config directory at a time: composing from
#: several threads (`selfref maze --workers 2`) takes turns.
_LOCK = threading.RLock()


def is_group(key: str) -> bool:
    """Whether an override's key names a config group (`agent=rnd`, `sr=on`, `+experiment=…`)
    rather than a value: a group of the schema's ConfigStore or a directory of configs."""
    return "/" in key or key in schema.GROUPS or (Path(CONFIG_PATH) / key).is_dir()


@contextmanager
def hydra_context() -> Iterator[None]:
    """Hydra initialised on selfref's configs, for several `compose` calls in a row."""
    with _LOCK, initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"):
        yield


_MISSING_OPTION = re.compile(r"In '(\w+)': Could not find '(\w+)/([^']*)'")


def group_choices(group: str, phase: str | None = None) -> list[str]:
    """The options of a config group, as Hydra finds them (yaml files under configs/ and the
    schema's ConfigStore entries) without the structured schema stored beside them; for
    `experiment` with `phase`, that phase's grid stages only."""
    names = {f.stem for f in (Path(CONFIG_PATH) / group).glob("*.yaml")}
    if ConfigStore.instance().repo.get(group) is not None:
        names |= {Path(n).stem for n in ConfigStore.instance().list(group)}
    names.discard("schema")
    if group == "experiment" and phase is not None:
        names = {n for n in names if n.endswith(f"_{phase}") or f"_{phase}_" in n}
    return sorted(names)


def check_experiment(phase: str, overrides: Sequence[str]) -> None:
    """`+experiment=<stage>` must be one of `phase`'s stages: another phase's would compose
    (it only sets values) and silently run the phase's defaults instead."""
    for item in overrides:
        key, _, value = item.partition("=")
        if key.lstrip("+~") == "experiment" and value:
            choices = group_choices("experiment", phase)
            if value not in choices:
                raise ConfigError(
                    f"unknown experiment {value!r} for {phase}; valid choices: {', '.join(choices)}"
                )


def _override_error(exc: BaseException, context: str) -> ConfigError:
    missing = _MISSING_OPTION.search(first_line(exc))
    if missing:  # sr=bogus, +experiment=bogus: name the group's options
        phase, group, name = missing.groups()
        choices = ", ".join(group_choices(group, phase))
        owner = f" for {phase}" if group == "experiment" else ""
        return ConfigError(f"unknown {group} {name!r}{owner}; valid choices: {choices}")
    cause = exc.__cause__
    key = getattr(cause, "full_key", None)
    if isinstance(cause, ValidationError) and key:  # a value of the wrong type (selfref.schema)
        key = re.sub(r"\[\d+\]$", "", key)  # snapshots[0] → snapshots
        value = cause.value
        given = re.search(r"Error merging override (\S.*)$", str(exc).strip().splitlines()[0])
        if given:  # the whole value as given (snapshots=[a], not its first element)
            value = parse_overrides([given[1]])[0].value()
        parent = getattr(cause, "object_type", None)  # agent.*: the method's config
        agent = getattr(parent, "name", None) if isinstance(parent, type) else None
        return ConfigError(f"{key}={value!r} is invalid; {schema.valid_values(key, agent)}")
    parent = getattr(cause, "object_type", None)
    if isinstance(cause, ConfigAttributeError | ConfigKeyError) and key and is_dataclass(parent):
        known = ", ".join(sorted(f.name for f in fields(parent) if f.name != "name"))
        owner = f" for agent={getattr(parent, 'name', '')}" if key.startswith("agent.") else ""
        return ConfigError(f"unknown setting {key}{owner}; valid keys: {known}")
    lines = str(exc).strip().splitlines()
    hint = f" {lines[1]}" if len(lines) > 1 and lines[1].startswith("To append") else ""
    return ConfigError(f"{context}: {first_line(exc)}{hint}")


def compose(
    config: str,
    overrides: Sequence[str],
    context: str = "bad override",
    hydra_config: bool = False,
) -> DictConfig:
    """`config` (pretrain or finetune) with `overrides`, as the command line would compose it;
    an override Hydra refuses is one line starting with `context`."""
    check_experiment(config, overrides)
    try:
        with hydra_context():
            return hydra_compose(
                config_name=config, overrides=list(overrides), return_hydra_config=hydra_config
            )
    except (HydraException, OmegaConfBaseException) as exc:
        raise _override_error(exc, context) from None


def resolve(cfg: DictConfig, overrides: Sequence[str] = (), context: str = "") -> dict[str, Any]:
    """The config with every interpolation resolved; one that does not resolve (`seed=${nope}`)
    is one line naming the override that set it, where one did."""
    try:
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None)
        given = [o for o in overrides if key and o.lstrip("+").startswith(f"{key}=")]
        where = f"{given[-1]}: " if given else f"{key}: " if key else ""
        raise ConfigError(f"{context}{where}{first_line(exc)}") from None


def check_writable(cfg: DictConfig) -> Path:
    """The nearest existing ancestor of the run directory, after checking that a directory can
    be made there (by making one: root passes every permission check, a read-only mount or
    /proc does not)."""
    run_dir = Path(str(cfg.run_dir)).absolute()
    existing = next(p for p in (run_dir, *run_dir.parents) if p.exists())
    try:
        Path(tempfile.mkdtemp(prefix=".selfref-", dir=existing)).rmdir()
    except OSError as exc:
        raise ConfigError(
            f"root_dir={cfg.root_dir}: cannot create {run_dir} ({exc.strerror} in {existing}); "
            "choose a writable root_dir"
        ) from None
    return existing


# ------------------------------------------------------------------------- command-line values
def _values(override: str) -> tuple[str, list[str]] | None:
    """`key=v` or a sweep `key=a,b` → (key, values); None for anything else."""
    if "=" not in override or override.startswith(("~", "hydra.", "-")):
        return None
    key, _, value = override.partition("=")
    key = key.lstrip("+")
    if any(ch in value for ch in "()[]{}$*"):
        return None  # Hydra sweep functions / interpolations: let Hydra handle them
    return key, [v.strip() for v in value.split(",") if v.strip()]


def validate_overrides(command: str, overrides: Sequence[str]) -> None:
    """Check agent/domain/task values up front, so a typo costs one line, not a traceback."""
    # Imported here, not at the top: it loads torch, which `selfref report` and the usage
    # text do not need.
    from selfref.agents import check_agent

    for item in overrides:
        parsed = _values(item)
        if parsed is None:
            continue
        key, values = parsed
        for value in values:
            if key == "agent":
                check_agent(value, pretrain=command == "pretrain")
            elif key == "domain" and command == "pretrain" and value not in envs.DOMAINS:
                raise ConfigError(
                    f"unknown domain {value!r}; valid choices: {', '.join(envs.DOMAINS)}"
                )
            elif key == "task" and command == "finetune":
                envs.domain_of(value)
            elif key == "domain" and command == "finetune":
                raise ConfigError(
                    "finetune takes task=<task>, not domain=; the task names its domain"
                )
            elif key == "task" and command == "pretrain":
                raise ConfigError(
                    "pretrain takes domain=<domain>, not task= "
                    "(it is reward-free on the domain's primal task)"
                )


# ------------------------------------------------------------------------------------- sweeps
_PARSER: OverridesParser | None = None


def parse_overrides(items: Sequence[str]) -> list[Override]:
    """Hydra's override grammar (`a=1,2`, `range(0,3)`, `+key=`, `~key`, ...)."""
    global _PARSER
    if _PARSER is None:
        _PARSER = OverridesParser.create()
    return _PARSER.parse_overrides(list(items))


def expand_sweep(items: Sequence[str]) -> list[list[str]]:
    """The runs of a sweep as Hydra's basic sweeper forms them: each discrete sweep's values
    (`seed=0,1,2`, `range(0,3)`, `choice(a,b)`) in a cartesian product in the order given, a
    key given twice keeping its first place and its last values."""
    by_key: dict[str, list[str]] = {}
    for override in parse_overrides(items):
        key = override.get_key_element()
        if not override.is_sweep_override():
            by_key[key] = [f"{key}={override.get_value_element_as_str()}"]
        elif override.is_discrete_sweep():
            by_key[key] = [f"{key}={value}" for value in override.sweep_string_iterator()]
        else:
            raise ConfigError(f"{override.input_line}: interval sweeps make no list of runs")
    return [list(run) for run in itertools.product(*by_key.values())]


def apply_values(cfg: DictConfig, overrides: Sequence[Override]) -> None:
    """Value overrides (`key=v`, `+key=v`, `++key=v`, `~key`) applied in
    place to a composed config, with the rules Hydra applies them by when composing, through
    OmegaConf's public API. A refusal is a ConfigError naming the override."""
    for override in overrides:
        key, value = override.key_or_group, override.value()
        current = OmegaConf.select(cfg, key, throw_on_missing=False)
        try:
            if override.is_delete():
                if current is None or (value is not None and value != current):
                    raise ConfigError(f"{override.input_line}: nothing to delete at {key}")
                parent, _, leaf = key.rpartition(".")
                with open_dict(cfg):
                    del (OmegaConf.select(cfg, parent) if parent else cfg)[leaf]
            elif override.is_add() and current is not None and not isinstance(value, dict | list):
                raise ConfigError(
                    f"{override.input_line}: {key} exists already; drop the + to "
                    f"set it, or use +{override.input_line} to add or set it"
                )
            elif override.is_add() or override.is_force_add():
                OmegaConf.update(cfg, key, value, merge=True, force_add=True)
            else:
                try:
                    OmegaConf.update(cfg, key, value, merge=True)
                except (ConfigAttributeError, ConfigKeyError):
                    raise ConfigError(
                        f"Could not override '{key}'. To append to your config "
                        f"use +{override.input_line}"
                    ) from None
        except OmegaConfBaseException as exc:
            raise ConfigError(f"{override.input_line}: {first_line(exc)}") from None


# -------------------------------------------------------------------------------- resuming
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
        "stop_at_frame",
        "keep_checkpoint",
    }
)


def changed_settings(
    old: dict[str, Any],
    new: dict[str, Any],
    prefix: str = "",
    defaults: dict[str, Any] | None = None,
) -> list[str]:
    """`key: old → new` for each setting (dotted, leaves of nested groups) that differs between
    a run's saved config and the one it is resumed with, skipping `RESUMABLE_KEYS`. A key only
    `new` has was added to selfref since the run started, and the run ran the setting's default:
    given `defaults` (`setting_defaults`), a value other than that is a change too. A key only
    `old` has was removed since, and the code has nothing to compare it with."""
    changes = []
    for key in sorted(set(new) if defaults is not None else set(old) & set(new)):
        name = prefix + key
        if not prefix and key in RESUMABLE_KEYS:
            continue
        default = (defaults or {}).get(key)
        if key in old:
            a, was = old[key], "{!r}"
        elif defaults is not None and key in defaults:  # added since: the run ran its default
            a, was = default, "(not a setting then; its default {!r})"
        else:
            continue  # no default known: nothing to compare with
        b = new[key]
        if isinstance(a, dict) and isinstance(b, dict):
            below = None if defaults is None else default if isinstance(default, dict) else {}
            changes += changed_settings(a if key in old else {}, b, name + ".", below)
        elif a != b:
            changes.append(f"{name}: {was.format(a)} → {b!r}")
    return changes


def setting_defaults(phase: str, agent: str, sr: bool) -> dict[str, Any]:
    """Every setting's value for `phase` with `agent` and SR on or off when the command line sets
    nothing else: what a run made before a setting existed ran (`changed_settings`)."""
    overrides = [f"agent={agent}", f"sr={'on' if sr else 'off'}"]
    if GlobalHydra.instance().is_initialized():  # inside `selfref pretrain`'s Hydra app
        cfg = hydra_compose(config_name=phase, overrides=overrides)
    else:
        cfg = compose(phase, overrides)
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
