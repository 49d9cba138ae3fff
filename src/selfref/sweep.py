"""`selfref sweep <experiment>`: the paper's grids, with finished runs skipped and every finetune
run started only once the snapshot it needs exists.

A grid is a set of Hydra experiment configs, `configs/experiment/<grid>_pretrain.yaml` and
`<grid>_finetune[_<part>].yaml`, each one phase's multirun (`hydra.sweeper.params`). Each of them
also runs on its own (`selfref pretrain -m +experiment=main_pretrain`); this driver adds what a
plain multirun cannot do:

* it expands the grids exactly as Hydra's basic sweeper does (the experiment's params, then the
  command line, whose keys replace the experiment's values), so the runs are the same runs;
* it skips runs whose `summary.json` (pretrain) or `result.json` (finetune) exists before
  anything is launched, so re-running a sweep of 2400 runs costs nothing for the finished ones
  (on Slurm: no job submitted for them);
* it orders pretrain → finetune: locally and in the process pool, a finetune run starts once its
  snapshot file exists (snapshots are written atomically, so a 100k-frame finetune may start
  while its pretraining goes on to 2M); on Slurm each finetune job waits on the job that writes
  its snapshot (`--dependency=afterok:<id>`).

Every run is its own `selfref pretrain|finetune <overrides>` process, so it behaves exactly as if
started by hand (resume from its checkpoint included). See docs/sweeps.md.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import getpass
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NoReturn

from hydra import compose
from hydra.core.override_parser.types import Override, OverrideType
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from selfref import envs
from selfref.config import (
    CONFIG_PATH,
    apply_values,
    expand_sweep,
    hydra_context,
    is_group,
    parse_overrides,
    validate_overrides,
)
from selfref.errors import ConfigError, fail, first_line
from selfref.utils import StopRequest

EXPERIMENT_DIR = Path(CONFIG_PATH) / "experiment"
PHASES = ("pretrain", "finetune")
#: The file a finished run leaves in its run directory (see train/workspace.py).
DONE_FILE = {"pretrain": "summary.json", "finetune": "result.json"}
LAUNCHERS = ("local", "pool", "slurm")
#: Slurm's default MaxArraySize is 1001: longer arrays are split.
MAX_ARRAY = 1000
#: Slurm settings that differ from the submitit launcher's defaults, per phase. Runs resume from
#: their checkpoint (every 100k frames), so a job that times out is requeued rather than lost.
SLURM_DEFAULTS: dict[str, dict[str, Any]] = {
    "pretrain": {"timeout_min": 2880, "max_num_timeout": 5, "name": "selfref-pretrain"},
    "finetune": {"timeout_min": 360, "max_num_timeout": 5, "name": "selfref-finetune"},
}
#: Where the Slurm launcher records which job runs which run directory (under root_dir).
SLURM_MANIFEST = "slurm_jobs.json"

USAGE = """usage: selfref sweep <experiment> [--launcher local|pool|slurm] [--workers N] [--dry-run]
                     [key=value ...]

Runs a grid of docs/sweeps.md: its pretraining runs, then its finetuning runs, skipping finished
ones. key=value overrides go to every run; prefix one with pretrain. or finetune. for one phase
(pretrain.snapshots=[1000] finetune.snapshot_ts=1000); domain= / task= are translated for the
other phase; hydra.launcher.<key>=<value> sets the Slurm job (the submitit launcher's keys).

  --launcher local   one run after the other, output to the console (default)
  --launcher pool    N runs side by side (--workers, default: one per CPU core), logs in
                     <root_dir>/sweep_logs/
  --launcher slurm   job arrays through submitit; finetune jobs depend on their pretraining job
  --dry-run          print the runs (counts, how far started ones are, the first commands)
                     and launch nothing
"""


# ------------------------------------------------------------------------------------ experiments
@dataclass(frozen=True)
class Stage:
    """One experiment config: a multirun of one phase."""

    name: str  # the config's name, e.g. main_finetune
    phase: str  # pretrain | finetune


def experiments() -> dict[str, tuple[Stage, ...]]:
    """Grid name → its stages, pretraining first, from the experiment configs' file names
    (`<grid>_<phase>[_<part>].yaml`), so a new grid needs only its yaml files."""
    grids: dict[str, list[Stage]] = {}
    for path in sorted(EXPERIMENT_DIR.glob("*.yaml")):
        for phase in PHASES:
            grid, sep, _ = path.stem.partition(f"_{phase}")
            if sep and grid:
                grids.setdefault(grid, []).append(Stage(path.stem, phase))
                break
    return {
        grid: tuple(sorted(stages, key=lambda s: (PHASES.index(s.phase), s.name)))
        for grid, stages in sorted(grids.items())
    }


def resolve_experiment(name: str) -> tuple[str, tuple[Stage, ...]]:
    """A grid name (all its stages) or one stage's name (that stage alone)."""
    grids = experiments()
    if name in grids:
        return name, grids[name]
    for grid, stages in grids.items():
        for stage in stages:
            if stage.name == name:
                return grid, (stage,)
    raise ConfigError(
        f"unknown experiment {name!r}; valid choices: {', '.join(grids)} "
        "(or one stage of one, e.g. main_pretrain)"
    )


# -------------------------------------------------------------------------------------- overrides
@dataclass
class Overrides:
    """The command line's key=value items, routed to every stage, to one phase's stages
    (`pretrain.` / `finetune.` prefix) or to the Slurm launcher (`hydra.launcher.`)."""

    common: list[str] = field(default_factory=list)
    phase: dict[str, list[str]] = field(default_factory=lambda: {p: [] for p in PHASES})
    #: "" (both phases) or a phase → the `hydra.launcher.` items without that prefix.
    launcher: dict[str, list[str]] = field(default_factory=lambda: {p: [] for p in ("", *PHASES)})

    @classmethod
    def route(cls, items: Sequence[str]) -> Overrides:
        out = cls()
        for raw in items:
            item, phase = raw, ""
            for p in PHASES:
                if item.startswith(p + "."):
                    item, phase = item[len(p) + 1 :], p
            if item.startswith("hydra/launcher="):
                raise ConfigError(
                    f"{raw!r}: choose the launcher with --launcher {'|'.join(LAUNCHERS)}"
                )
            if "=" not in item and not item.startswith("~"):
                raise ConfigError(f"bad override {raw!r}; expected key=value")
            if item.startswith("hydra.launcher."):
                out.launcher[phase].append(item[len("hydra.launcher.") :])
            elif phase:
                out.phase[phase].append(item)
            else:
                out.common.append(item)
        return out

    def for_phase(self, phase: str) -> list[str]:
        return _translate_domain_task(phase, [*self.common, *self.phase[phase]])


def _names(item: str) -> tuple[str, list[str]]:
    key, _, value = item.partition("=")
    return key.lstrip("+"), [v.strip() for v in value.split(",") if v.strip()]


def _translate_domain_task(phase: str, items: list[str]) -> list[str]:
    """Pretraining takes `domain=`, finetuning `task=`: a scale-down such as `task=walker_run`
    restricts both phases (to walker, and to walker_run), `domain=walker` finetunes on walker's
    four tasks. A phase's own key wins when both are given."""
    keys = {_names(item)[0] for item in items}
    out = []
    for item in items:
        key, names = _names(item)
        if phase == "pretrain" and key == "task":
            if "domain" not in keys:
                out.append("domain=" + ",".join(dict.fromkeys(envs.domain_of(t) for t in names)))
        elif phase == "finetune" and key == "domain":
            if "task" not in keys:
                for name in names:
                    if name not in envs.DOMAINS:
                        raise ConfigError(
                            f"unknown domain {name!r}; valid choices: {', '.join(envs.DOMAINS)}"
                        )
                out.append("task=" + ",".join(t for d in names for t in envs.TASKS[d]))
        else:
            out.append(item)
    return out


# ------------------------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class Run:
    """One `selfref <phase> <overrides>` run of a sweep and what scheduling it needs."""

    stage: str
    phase: str
    overrides: tuple[str, ...]
    run_dir: Path
    root_dir: Path
    snapshot: Path | None = None  # finetune: the snapshot it starts from (None: from scratch)
    produces: tuple[Path, ...] = ()  # pretrain: the snapshots it writes

    @property
    def key(self) -> str:
        return os.path.abspath(self.run_dir)

    @property
    def done(self) -> bool:
        return (self.run_dir / DONE_FILE[self.phase]).exists()

    def argv(self) -> list[str]:
        return [sys.executable, "-m", "selfref", self.phase, *self.overrides]

    def command(self) -> str:
        return shlex.join(["selfref", self.phase, *self.overrides])

    def with_override(self, item: str) -> Run:
        return replace(self, overrides=(*self.overrides, item))

    def sets(self, key: str) -> bool:
        return any(_names(o)[0] == key for o in self.overrides)


@dataclass
class Plan:
    """A grid's runs, pretraining stages first; `todo` are the unfinished ones (as of planning)."""

    grid: str
    stages: tuple[Stage, ...]
    runs: list[Run]
    todo: list[Run]

    def producers(self) -> dict[str, Run]:
        """Snapshot path → the unfinished pretraining run that writes it."""
        return {
            os.path.abspath(path): run
            for run in self.todo
            if run.phase == "pretrain"
            for path in run.produces
        }

    def missing_snapshots(self, extra_producers: Sequence[str] = ()) -> list[Run]:
        """Unfinished finetune runs whose snapshot neither exists nor will be written by a run of
        this sweep (or by a pretraining run dir in `extra_producers`)."""
        producers = self.producers()
        extra = set(extra_producers)
        return [
            run
            for run in self.todo
            if run.snapshot is not None
            and not run.snapshot.exists()
            and os.path.abspath(run.snapshot) not in producers
            and os.path.abspath(run.snapshot.parent.parent) not in extra
        ]


def _missing_error(plan: Plan, missing: Sequence[Run]) -> ConfigError:
    return ConfigError(
        f"{len(missing)} finetune run(s) need a snapshot that does not exist and that no "
        f"pretraining run of this sweep writes, e.g. {missing[0].snapshot}; run the grid's "
        f"pretraining first (selfref sweep {plan.grid}) or check snapshot_ts= / snapshots="
    )


class _Composer:
    """Run configs by Hydra's compose, once per combination of config-group choices: a compose
    takes ~60 ms and the 1920-run finetune grid has 22 such combinations. The value overrides
    are then applied by Hydra's rules (`selfref.config.apply_values`: `a.b=1` means what it
    means to Hydra), in place: every run of a stage sets the same keys, so each run overwrites
    the previous run's values. A returned config is valid until the next call. Call it inside
    `hydra_context()`."""

    def __init__(self) -> None:
        self._parsed: dict[str, Override] = {}
        self._cache: dict[tuple[str, tuple[str, ...]], DictConfig] = {}  # as composed
        self._work: dict[tuple[str, tuple[str, ...]], DictConfig] = {}  # overridden in place

    def _parse(self, item: str) -> Override:
        if item not in self._parsed:  # the grammar is slow; a grid repeats few distinct items
            (self._parsed[item],) = parse_overrides([item])
        return self._parsed[item]

    def __call__(self, phase: str, overrides: Sequence[str]) -> DictConfig:
        parsed = [self._parse(item) for item in overrides]
        groups = tuple(o.input_line or "" for o in parsed if is_group(o.key_or_group))
        values = [
            o
            for o in parsed
            if not is_group(o.key_or_group) and not o.key_or_group.startswith("hydra.")
        ]
        key = (phase, groups)
        if key not in self._cache:
            self._cache[key] = compose(config_name=phase, overrides=list(groups))
            cfg = self._work[key] = copy.deepcopy(self._cache[key])
        elif any(isinstance(o.value(), dict) for o in values):
            cfg = copy.deepcopy(self._cache[key])  # a dict would merge into the last run's
        else:  # the previous run's `+key` added the key already; its `~key` deleted it
            cfg = self._work[key]
            values = [
                replace(o, type=OverrideType.CHANGE) if o.is_add() else o
                for o in values
                if not (o.is_delete() and OmegaConf.select(cfg, o.key_or_group) is None)
            ]
        apply_values(cfg, values)
        return cfg


def run_config(run: Run) -> DictConfig:
    """The config a run's command composes (what its config.yaml will hold, unresolved)."""
    with hydra_context():
        return copy.deepcopy(_Composer()(run.phase, run.overrides))


def expand(stage: Stage, overrides: Sequence[str]) -> list[list[str]]:
    """A stage's runs as Hydra's basic sweeper forms them: the experiment's
    `hydra.sweeper.params`, then the command line (a key given there replaces the experiment's
    values, in place), as a cartesian product in that order."""
    experiment = f"+experiment={stage.name}"
    cfg = compose(config_name=stage.phase, overrides=[experiment], return_hydra_config=True)
    params = cfg.hydra.sweeper.params or {}
    return expand_sweep([experiment, *(f"{k}={v}" for k, v in params.items()), *overrides])


def _describe(stage: Stage, overrides: list[str], cfg: DictConfig) -> Run:
    from selfref.agents import check_agent
    from selfref.sr import SRConfig
    from selfref.train.checkpoint import snapshot_path

    check_agent(cfg.agent.name, pretrain=stage.phase == "pretrain")
    sr = SRConfig.from_dict(OmegaConf.to_container(cfg.sr))  # type: ignore[arg-type]
    run_dir, root = Path(str(cfg.run_dir)), Path(str(cfg.root_dir))
    if stage.phase == "pretrain":
        frames = int(cfg.num_train_frames)
        snaps = tuple(
            run_dir / "snapshots" / f"snapshot_{s}.pt" for s in cfg.snapshots if s <= frames
        )
        return Run(stage.name, stage.phase, tuple(overrides), run_dir, root, produces=snaps)
    snapshot: Path | None = None
    if cfg.get("snapshot"):
        snapshot = Path(str(cfg.snapshot))
    elif cfg.agent.name != "ddpg":
        snapshot = snapshot_path(
            str(cfg.pretrain_dir),
            envs.domain_of(cfg.task),
            cfg.agent.name + sr.snapshot_tag,
            cfg.snapshot_seed,
            cfg.snapshot_ts,
        )
    return Run(stage.name, stage.phase, tuple(overrides), run_dir, root, snapshot=snapshot)


def plan(experiment: str, overrides: Sequence[str] = ()) -> Plan:
    """Every run of `experiment` with `overrides`, which are finished, and what each needs.

    Two runs that land in one directory are one run when their configs are equal (grids share
    runs: the ablations reuse the main grid's), and an error when they are not."""
    grid, stages = resolve_experiment(experiment)
    routed = Overrides.route(overrides)
    composer = _Composer()
    runs: list[Run] = []
    seen: dict[str, Run] = {}
    with hydra_context():
        for stage in stages:
            items = routed.for_phase(stage.phase)
            validate_overrides(stage.phase, items)
            try:
                for job in expand(stage, items):
                    run = _describe(stage, job, composer(stage.phase, job))
                    if run.key in seen:
                        _check_same(seen[run.key], run)
                        continue
                    seen[run.key] = run
                    runs.append(run)
            except (HydraException, OmegaConfBaseException) as exc:
                raise ConfigError(f"{stage.name}: {first_line(exc)}") from None
            except ConfigError as exc:
                raise ConfigError(f"{stage.name}: {exc}") from None
    return Plan(grid, stages, runs, [r for r in runs if not r.done])


def _check_same(a: Run, b: Run) -> None:
    """Runs that share a directory must be the same run (rare: composed afresh, both)."""
    ca: dict[str, Any] = OmegaConf.to_container(  # type: ignore[assignment]
        compose(config_name=a.phase, overrides=list(a.overrides)), resolve=True
    )
    cb: dict[str, Any] = OmegaConf.to_container(  # type: ignore[assignment]
        compose(config_name=b.phase, overrides=list(b.overrides)), resolve=True
    )
    differ = sorted(k for k in ca.keys() | cb.keys() if ca.get(k) != cb.get(k))
    if differ:
        raise ConfigError(
            f"two runs of this sweep would share {a.run_dir} but differ in "
            f"{', '.join(differ)}: {a.command()} / {b.command()}"
        )


# ------------------------------------------------------------------------------------ local, pool
#: Runs one run to its end: (run, log file or None for the console) → exit status.
Runner = Callable[[Run, Path | None], int]


#: The runs' processes alive now, so that a stop signal to the sweep reaches them.
_LIVE: set[subprocess.Popen[bytes]] = set()
_LIVE_LOCK = threading.Lock()


def run_process(run: Run, log: Path | None) -> int:
    """A run as its own `selfref <phase>` process: isolated Hydra state, torch threads and
    memory, and the same behaviour as a run started by hand."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with contextlib.ExitStack() as stack:
        out = None
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
            out = stack.enter_context(log.open("a"))
        err = subprocess.STDOUT if out is not None else None
        process = subprocess.Popen(run.argv(), stdout=out, stderr=err, env=env)
        with _LIVE_LOCK:
            _LIVE.add(process)
        try:
            return process.wait()
        finally:
            with _LIVE_LOCK:
                _LIVE.discard(process)


def _stop_runs() -> None:
    """Ask every live run to checkpoint and stop (SIGTERM: a run that got the terminal's SIGINT
    already ignores it, where a second SIGINT would stop it at once)."""
    with _LIVE_LOCK:
        for process in _LIVE:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)


def log_path(run: Run) -> Path:
    """`<root_dir>/sweep_logs/<the run's path below root_dir>.log`."""
    try:
        rel = run.run_dir.resolve().relative_to(run.root_dir.resolve())
    except ValueError:
        rel = Path(run.key.strip(os.sep).replace(os.sep, "__"))
    return run.root_dir / "sweep_logs" / f"{rel}.log"


@dataclass
class Outcome:
    ok: list[Run] = field(default_factory=list)
    failed: list[tuple[Run, int]] = field(default_factory=list)
    #: Finetune runs never started: their snapshot was not written (its pretraining failed).
    blocked: list[Run] = field(default_factory=list)
    #: Runs a stop signal ended after their checkpoint (exit 128 + signal), and the signal.
    stopped: list[Run] = field(default_factory=list)
    signal_name: str = ""


def run_pool(
    plan: Plan,
    workers: int,
    runner: Runner = run_process,
    *,
    logs: bool = True,
    poll_s: float = 5.0,
    echo: Callable[[str], None] = print,
    stop: StopRequest | None = None,
) -> Outcome:
    """Run the plan's unfinished runs, `workers` at a time: pretraining runs first (they unblock
    the rest), each finetune run once its snapshot file exists. A finetune run whose pretraining
    ended without writing its snapshot is not started (reported as blocked). After a stop
    signal (`stop`) no run starts, the running ones are asked to checkpoint and stop, and the
    pool waits for them."""
    stop = stop or StopRequest()
    producers = plan.producers()
    pretrain = [r for r in plan.todo if r.phase == "pretrain"]
    waiting = [r for r in plan.todo if r.phase == "finetune"]
    ended: set[str] = set()  # keys of pretraining runs that have ended, well or not
    out = Outcome()
    total, started = len(plan.todo), 0

    def ready(run: Run) -> bool:
        return run.snapshot is None or run.snapshot.exists()

    def hopeless(run: Run) -> bool:
        if ready(run):
            return False
        producer = producers.get(os.path.abspath(str(run.snapshot)))
        return producer is None or producer.key in ended

    with ThreadPoolExecutor(max_workers=workers) as pool:
        running: dict[Future[int], tuple[Run, float]] = {}
        while pretrain or waiting or running:
            if stop.signum is not None and not out.signal_name:
                out.signal_name = stop.name
                echo(f"[sweep] {stop.name}: no more runs start; the running ones checkpoint")
                _stop_runs()
                pretrain, waiting = [], []
            for run in [r for r in waiting if hopeless(r)]:
                waiting.remove(run)
                out.blocked.append(run)
                echo(f"[sweep] not started (no snapshot {run.snapshot}): {run.command()}")
            while len(running) < workers:
                if pretrain:
                    run = pretrain.pop(0)
                else:
                    found = next((r for r in waiting if ready(r)), None)
                    if found is None:
                        break
                    run = found
                    waiting.remove(run)
                started += 1
                log = log_path(run) if logs else None
                where = f"  (log: {log})" if log else ""
                echo(f"[sweep {started}/{total}] start {run.command()}{where}")
                running[pool.submit(runner, run, log)] = (run, time.monotonic())
            if not running:
                continue  # the waiting runs' producers have all ended: blocked next round
            done, _ = wait(running, timeout=poll_s, return_when=FIRST_COMPLETED)
            for future in done:
                run, t0 = running.pop(future)
                try:
                    code = future.result()
                except Exception as exc:  # the runner itself broke (e.g. cannot start python)
                    echo(f"[sweep] {run.command()}: {first_line(exc)}")
                    code = -1
                if run.phase == "pretrain":
                    ended.add(run.key)
                minutes = (time.monotonic() - t0) / 60
                if code == 0:
                    out.ok.append(run)
                    tally = f"{len(out.ok)} of {total} done"
                    if out.failed:
                        tally += f", {len(out.failed)} failed"
                    echo(f"[sweep] done ({minutes:.1f} min; {tally}) {run.run_dir}")
                elif out.signal_name and (code > 128 or code < 0):  # < 0: before its handler
                    out.stopped.append(run)
                    echo(f"[sweep] stopped (exit {code}): {run.run_dir}")
                else:
                    out.failed.append((run, code))
                    echo(f"[sweep] FAILED (exit {code}) {run.command()}")
    return out


def share_cores(plan: Plan, workers: int) -> Plan:
    """Runs side by side on the CPU cores: each gets its share of torch threads (unless the
    command line sets torch_threads), since oversubscribed OpenMP threads slow every run."""
    threads = max(1, _cpu_count() // workers)
    todo = [
        r if r.sets("torch_threads") else r.with_override(f"torch_threads={threads}")
        for r in plan.todo
    ]
    return replace(plan, todo=todo)


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


# ------------------------------------------------------------------------------------------ slurm
@dataclass
class SlurmCommand:
    """What a Slurm job runs: one run's `selfref` process. Before a time limit or a preemption
    Slurm signals the job (SIGUSR2, submitit's `signal_delay_s` ahead); submitit then calls
    `checkpoint` and requeues the job. `checkpoint` first lets the run write its own
    checkpoint (it stops after its current step on SIGUSR2) and waits for it to exit, so the
    requeued job resumes where this one stopped."""

    argv: list[str]
    cwd: str
    #: How long `checkpoint` waits for the run to write its checkpoint and exit (submitit
    #: signals 90 s before the time limit by default).
    grace_s: float = 75.0

    def __call__(self) -> None:
        self._process = subprocess.Popen(self.argv, cwd=self.cwd)
        code = self._process.wait()
        if code != 0:
            raise subprocess.CalledProcessError(code, self.argv)

    def checkpoint(self) -> Any:
        import submitit

        process = getattr(self, "_process", None)
        if process is not None and process.poll() is None:
            process.send_signal(signal.SIGUSR2)  # Slurm may have signalled it too: harmless
            # Past the grace time it is requeued all the same, and resumes from its last
            # periodic checkpoint.
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=self.grace_s)
        return submitit.helpers.DelayedSubmission(SlurmCommand(self.argv, self.cwd, self.grace_s))


@dataclass
class Submission:
    """One job array: runs of one phase that wait on the same job (`after`, a run key), if any."""

    phase: str
    runs: list[Run]
    after: str | None = None
    job_ids: list[str] = field(default_factory=list)


def slurm_params(phase: str, items: Sequence[str], root_dir: Path) -> dict[str, Any]:
    """The submitit launcher's settings (hydra/launcher=submitit_slurm: the same keys and
    defaults), then ours for the phase (SLURM_DEFAULTS), then the command line's."""
    try:
        from hydra_plugins.hydra_submitit_launcher.config import SlurmQueueConf
    except ImportError:
        raise ConfigError(
            "--launcher slurm needs the slurm extra: pip install 'selfref[slurm]'"
        ) from None
    from hydra.core.override_parser.overrides_parser import OverridesParser

    defaults: dict[str, Any] = OmegaConf.to_container(  # type: ignore[assignment]
        OmegaConf.structured(SlurmQueueConf)
    )
    defaults.pop("_target_", None)
    params = {
        **defaults,
        "submitit_folder": str(root_dir / ".submitit" / "%j"),
        **SLURM_DEFAULTS[phase],
    }
    parser = OverridesParser.create()
    for item in items:
        try:
            override = parser.parse_override(item)
        except Exception as exc:
            raise ConfigError(f"bad override hydra.launcher.{item}: {first_line(exc)}") from None
        key, value = override.key_or_group, override.value()
        top, _, sub = key.partition(".")
        if top not in defaults:
            raise ConfigError(
                f"unknown hydra.launcher key {top!r}; valid keys: {', '.join(sorted(defaults))}"
            )
        params[top] = {**params[top], sub: value} if sub else value
    return params


def _executor_kwargs(params: Mapping[str, Any], after_id: str | None) -> dict[str, Any]:
    """The submitit launcher's mapping: generic keys as they are, the others `slurm_`-prefixed;
    plus the dependency (`kill-on-invalid-dep`, so a failed pretraining cancels its finetunes
    instead of leaving them pending forever)."""
    generic = {
        "timeout_min",
        "cpus_per_task",
        "gpus_per_node",
        "tasks_per_node",
        "mem_gb",
        "nodes",
        "name",
        "stderr_to_stdout",
    }
    kwargs = {
        (k if k in generic else f"slurm_{k}"): v
        for k, v in params.items()
        if k not in ("submitit_folder", "max_num_timeout", "additional_parameters")
        and v is not None
    }
    extra = dict(params.get("additional_parameters") or {})
    if after_id is not None:
        kwargs["slurm_dependency"] = f"afterok:{after_id}"
        extra["kill-on-invalid-dep"] = "yes"
    kwargs["slurm_additional_parameters"] = extra
    return kwargs


def squeue_ids() -> set[str]:
    """The ids of this user's queued and running jobs (array tasks one by one: `123_4`)."""
    try:
        out = subprocess.run(
            ["squeue", "--noheader", "--array", "--user", getpass.getuser(), "--format=%i"],
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError) as exc:
        raise ConfigError(f"cannot list the queued jobs with squeue: {first_line(exc)}") from None
    return {line.strip() for line in out.stdout.splitlines() if line.strip()}


def plan_slurm(plan: Plan, in_flight: Mapping[str, str]) -> tuple[list[Submission], dict[str, str]]:
    """The job arrays to submit: unfinished runs not already queued (`in_flight`: run key → job
    id), pretraining in arrays of at most MAX_ARRAY, finetuning grouped by the job it waits on
    (none when the snapshot exists already). Returns them and the waited-on job ids known now."""
    producers = plan.producers()
    todo = [r for r in plan.todo if r.key not in in_flight]
    subs = [
        Submission("pretrain", chunk)
        for chunk in _chunks([r for r in todo if r.phase == "pretrain"])
    ]
    groups: dict[str | None, list[Run]] = {}
    for run in (r for r in todo if r.phase == "finetune"):
        after = None
        if run.snapshot is not None and not run.snapshot.exists():
            producer = producers.get(os.path.abspath(run.snapshot))
            after = producer.key if producer else os.path.abspath(run.snapshot.parent.parent)
        groups.setdefault(after, []).append(run)
    for after, runs in groups.items():
        subs += [Submission("finetune", chunk, after) for chunk in _chunks(runs)]
    return subs, dict(in_flight)


def _chunks(runs: list[Run]) -> list[list[Run]]:
    return [runs[i : i + MAX_ARRAY] for i in range(0, len(runs), MAX_ARRAY)]


def launch_slurm(
    plan: Plan,
    launcher_items: Mapping[str, Sequence[str]],
    *,
    dry_run: bool = False,
    active_ids: Callable[[], set[str]] = squeue_ids,
    echo: Callable[[str], None] = print,
) -> list[Submission]:
    """Submit the plan as job arrays, finetune arrays with `afterok` on the pretraining job that
    writes their snapshot. Job ids are recorded in `<root_dir>/slurm_jobs.json`, so running the
    sweep again while jobs are still queued neither resubmits them nor loses the dependency."""
    if not plan.todo:
        return []
    root = plan.todo[0].root_dir
    manifest_file = root / SLURM_MANIFEST
    manifest: dict[str, str] = (
        json.loads(manifest_file.read_text()) if manifest_file.exists() else {}
    )
    active = active_ids() if manifest else set()
    in_flight = {key: job for key, job in manifest.items() if job in active}
    missing = plan.missing_snapshots(extra_producers=list(in_flight))
    if missing:
        raise _missing_error(plan, missing)
    queued = sum(r.key in in_flight for r in plan.todo)
    if queued:
        echo(f"[sweep] {queued} unfinished run(s) are queued or running already: not resubmitted")
    subs, job_of = plan_slurm(plan, in_flight)
    params = {
        phase: slurm_params(
            phase, [*launcher_items.get("", ()), *launcher_items.get(phase, ())], root
        )
        for phase in PHASES
    }
    for sub in subs:
        p = params[sub.phase]
        threads = p.get("cpus_per_task")
        if threads:  # torch would otherwise start a thread per core of the node
            sub.runs = [
                r if r.sets("torch_threads") else r.with_override(f"torch_threads={threads}")
                for r in sub.runs
            ]
        after = ""
        if sub.after:
            known = sub.after in job_of
            after = f" after job {job_of[sub.after]}" if known else f" after {sub.after}"
        what = f"{sub.phase}: array of {len(sub.runs)}{after}"
        if dry_run:
            echo(f"[sweep] would submit {what} (timeout_min={p['timeout_min']})")
            continue
        sub.job_ids = _submit(sub, p, job_of.get(sub.after) if sub.after else None)
        for run, job_id in zip(sub.runs, sub.job_ids, strict=True):
            job_of[run.key] = manifest[run.key] = job_id
        _write_json(manifest_file, manifest)  # after each array: an error later loses nothing
        echo(f"[sweep] submitted {what}: job {sub.job_ids[0].split('_')[0]}")
    return subs


def _write_json(path: Path, data: Mapping[str, str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)


def _submit(sub: Submission, params: Mapping[str, Any], after_id: str | None) -> list[str]:
    import submitit

    try:
        executor = submitit.AutoExecutor(
            folder=params["submitit_folder"],
            cluster="slurm",
            slurm_max_num_timeout=params["max_num_timeout"],
        )
        executor.update_parameters(**_executor_kwargs(params, after_id))
    except (RuntimeError, ValueError) as exc:  # no srun here; a parameter sbatch refuses
        raise ConfigError(f"cannot submit to Slurm: {first_line(exc)}") from None
    cwd = os.getcwd()
    try:
        jobs = executor.submit_array([SlurmCommand(r.argv(), cwd) for r in sub.runs])
    except Exception as exc:  # sbatch refused it: submitit raises its own error types
        raise ConfigError(f"sbatch refused a {sub.phase} array: {first_line(exc)}") from None
    return [str(job.job_id) for job in jobs]


# -------------------------------------------------------------------------------------------- cli
def progress(run: Run) -> str | None:
    """How far a started, unfinished run is — the frame of its last train.csv row out of its
    config's `num_train_frames` — and whether a live process holds its lock (`RunLock` names
    the holder) or it waits to resume from its checkpoint; None when it has not started."""
    import csv
    import socket

    import yaml

    train = run.run_dir / "train.csv"
    if not train.is_file():
        return None
    try:
        with train.open(newline="") as f:
            rows = list(csv.DictReader(f))
        frame = int(rows[-1]["frame"]) if rows else 0
        total = int(yaml.safe_load((run.run_dir / "config.yaml").read_text())["num_train_frames"])
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return None
    from selfref.train.checkpoint import CHECKPOINT_NAME

    if (run.run_dir / CHECKPOINT_NAME).exists():
        state = "stopped: resumes from its checkpoint"
    else:
        state = "stopped before its first checkpoint: starts again from frame 0"
    try:
        holder = (run.run_dir / ".lock").read_text().split()  # pid <pid> on <host> since …
    except OSError:
        holder = []
    if len(holder) > 3 and holder[3] != socket.gethostname():
        state = f"its lock names {holder[3]}, not this host: not checked from here"
    else:
        pid = flock_holder(run.run_dir / ".lock")
        if pid is not None:
            state = f"running (pid {pid})"
    return f"frame {frame:,} of {total:,}, {state}"


def flock_holder(path: Path) -> int | None:
    """The pid of the process holding a `flock` on `path` (`RunLock`), from the kernel's
    /proc/locks (the lock file's text outlives its holder, and a pid is reused); None when no
    process holds one, or on a system without /proc/locks."""
    try:
        inode = path.stat().st_ino
        locks = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return None
    for line in locks:  # "1: FLOCK  ADVISORY  WRITE 5839 fe:00:5554181 0 EOF"
        fields = line.split()
        if len(fields) > 5 and fields[1] == "FLOCK" and fields[5].rsplit(":", 1)[-1] == str(inode):
            return int(fields[4])
    return None


def describe(plan: Plan, first: int = 3) -> str:
    """Per stage: how many runs, finished, to run (and waiting for a snapshot); how far the
    started ones are; the first commands to run."""
    lines = []
    todo = {r.key for r in plan.todo}
    for stage in plan.stages:
        runs = [r for r in plan.runs if r.stage == stage.name]
        left = [r for r in runs if r.key in todo]
        line = (
            f"{stage.name}: {len(runs)} runs, {len(runs) - len(left)} finished, {len(left)} to run"
        )
        if stage.phase == "finetune":
            waiting = sum(r.snapshot is not None and not r.snapshot.exists() for r in left)
            line += f" ({waiting} waiting for a snapshot)"
        lines.append(line)
        for r in left:
            where = progress(r)
            if where is not None:
                lines.append(f"  started: {r.run_dir}: {where}")
        lines += [f"  {r.command()}" for r in left[:first]]
        if first and len(left) > first:
            lines.append(f"  ... {len(left) - first} more")
    return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = _Parser(prog="selfref sweep", add_help=False, allow_abbrev=False)
    parser.add_argument("-h", "--help", action="store_true")
    parser.add_argument("--launcher", default="local")
    parser.add_argument("--workers", default=None)
    parser.add_argument("--dry-run", action="store_true")
    parser.add_argument("items", nargs="*")
    args = parser.parse_intermixed_args(list(argv))
    if args.launcher not in LAUNCHERS:
        raise ConfigError(
            f"unknown launcher {args.launcher!r}; valid choices: {', '.join(LAUNCHERS)}"
        )
    if args.workers is not None:
        if args.launcher != "pool":
            raise ConfigError(f"--workers applies to --launcher pool, not {args.launcher}")
        if not args.workers.isdigit() or int(args.workers) < 1:
            raise ConfigError(f"--workers={args.workers!r} is invalid; valid values: integers >= 1")
        args.workers = int(args.workers)
    return args


def _usage() -> str:
    grids = experiments()
    listing = "\n".join(
        f"  {grid:<16} {' '.join(s.name for s in stages)}" for grid, stages in grids.items()
    )
    return f"{USAGE}\nexperiments (configs/experiment/):\n{listing}\n"


def main(argv: Sequence[str]) -> None:
    """`selfref sweep ...`: exit status 2 with one line on bad input, 1 if a run failed or
    could not start."""
    code = 0
    try:
        args = _parse(argv)
        if args.help or not args.items:
            print(_usage(), end="")
            return
        experiment, *items = args.items
        routed = Overrides.route(items)
        if args.launcher == "slurm":
            for phase in PHASES:  # bad launcher keys fail before the grid is composed
                slurm_params(phase, [*routed.launcher[""], *routed.launcher[phase]], Path())
        elif any(routed.launcher.values()):
            raise ConfigError("hydra.launcher.* settings apply to --launcher slurm")
        the_plan = plan(experiment, items)
        print(describe(the_plan, first=3 if args.dry_run else 0), flush=True)
        if args.launcher == "slurm":
            launch_slurm(the_plan, routed.launcher, dry_run=args.dry_run)
            return
        missing = the_plan.missing_snapshots()
        if missing:
            raise _missing_error(the_plan, missing)
        if args.dry_run or not the_plan.todo:
            return
        with StopRequest() as stop:
            if args.launcher == "pool":
                workers = args.workers or _cpu_count()
                outcome = run_pool(share_cores(the_plan, workers), workers, run_process, stop=stop)
            else:
                outcome = run_pool(the_plan, 1, run_process, logs=False, stop=stop)
        code = _report(the_plan, outcome)
        if outcome.signal_name:
            code = 128 + int(stop.signum)  # type: ignore[arg-type]
    except ConfigError as exc:
        fail(str(exc))
    if code:
        raise SystemExit(code)


def _report(plan: Plan, outcome: Outcome) -> int:
    stopped = ""
    if outcome.signal_name:
        left = len(plan.todo) - len(outcome.ok) - len(outcome.failed) - len(outcome.blocked)
        stopped = (
            f", stopped by {outcome.signal_name}: {len(outcome.stopped)} checkpointed, "
            f"{left - len(outcome.stopped)} not started (run the same command to go on)"
        )
    print(
        f"[sweep] {plan.grid}: {len(outcome.ok)} done, {len(outcome.failed)} failed, "
        f"{len(outcome.blocked)} not started (no snapshot), "
        f"{len(plan.runs) - len(plan.todo)} finished before{stopped}",
        flush=True,
    )
    for run, code in outcome.failed:
        print(f"  failed (exit {code}): {run.command()}", flush=True)
    return 1 if outcome.failed or outcome.blocked else 0


if __name__ == "__main__":
    main(sys.argv[1:])
