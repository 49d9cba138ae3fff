"""`selfref <command> ...`: pretrain, finetune, demo, sweep, report, maze, distill, bandit.

pretrain and finetune are Hydra applications (configs in `selfref/configs`), so every Hydra option
works as usual: `key=value` overrides, `-m` sweeps, `--cfg job`, `--help`, `hydra.run.dir=...`.
Bad values of the common keys are caught before Hydra starts, with a one-line error.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

os.environ.setdefault("HYDRA_FULL_ERROR", "0")

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from selfref import config, schema
from selfref.config import CONFIG_PATH, validate_overrides
from selfref.errors import ConfigError, RunStopped, fail
from selfref.utils import flush_denormals, keep_freed_memory

USAGE = """usage: selfref <command> [key=value ...]

commands:
  pretrain   reward-free pretraining  selfref pretrain agent=rnd domain=walker seed=0
  finetune   finetune on a task     selfref finetune agent=rnd task=walker_run snapshot_ts=100000
  demo       tiny pretrain -> finetune on point_mass_maze (~5 min on 2 CPU cores)
  sweep      a grid of runs, local or on Slurm (docs/sweeps.md)   selfref sweep main --dry-run
  report     IQM, optimality gap, profiles, tables, report.html   selfref report runs/
  maze       point_mass_maze figures, APT vs APT + SR   selfref maze --frames 100000 --seeds 3
  distill    an SR finetune's policy into the plain actor   selfref distill <finetune run dir>
  bandit     the paper's multi-armed bandit experiment   selfref bandit --out results/bandit

Hydra options work as usual: --help, --cfg job, -m (multirun), hydra.run.dir=...
"""


def _run(cfg: DictConfig) -> None:
    import logging

    from selfref.train.workspace import Workspace

    logging.getLogger("absl").setLevel(logging.WARNING)  # dm_control's import-time chatter

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        Workspace(cfg, run_dir).run()
    except ConfigError as exc:  # undo what Hydra made: up to what existed before it ran
        _remove_empty_dirs(run_dir, stop=_existed_before or Path(cfg.root_dir))
        fail(str(exc))
    except RunStopped as exc:  # non-finite values, a signal: what was kept is in the message
        print(f"selfref: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(exc.exit_code) from None
    except KeyboardInterrupt:  # a second Ctrl-C while the first one's checkpoint is written
        print(
            f"selfref: interrupted at once (a second Ctrl-C); {run_dir} resumes from its last "
            "complete checkpoint, if it has one",
            file=sys.stderr,
            flush=True,
        )
        raise SystemExit(128 + 2) from None


#: The run directory's nearest ancestor that existed before Hydra made the run directory.
_existed_before: Path | None = None


def _check_composed(command: str, overrides: Sequence[str]) -> None:
    """Compose the run's config as Hydra will, before Hydra makes its run directory: an
    override Hydra refuses, a value of the wrong type or out of range, an interpolation that
    does not resolve (`seed=${nope}`) or a root_dir that cannot be written is one line, with
    nothing created."""
    global _existed_before
    cfg = config.compose(command, overrides)  # types are checked as the overrides merge
    config.resolve(cfg, overrides)
    schema.check(cfg)  # ranges and choices
    _existed_before = config.check_writable(cfg)


def _remove_empty_dirs(path: Path, stop: Path) -> None:
    """Undo the run directory Hydra made before we could refuse the run (only if empty)."""
    stop = stop.resolve()
    path = path.resolve()
    while path != stop and stop in path.parents:
        try:
            path.rmdir()
        except OSError:
            return
        path = path.parent


@hydra.main(config_path=CONFIG_PATH, config_name="pretrain", version_base="1.3")
def pretrain_app(cfg: DictConfig) -> None:
    _run(cfg)


@hydra.main(config_path=CONFIG_PATH, config_name="finetune", version_base="1.3")
def finetune_app(cfg: DictConfig) -> None:
    _run(cfg)


DEMO_USAGE = """usage: selfref demo [key=value ...]

APT and APT + Self-Reference pretrain 4k reward-free frames on point_mass_maze, finetune 2k
frames on point_mass_maze_reach_top_left (a video of each one's last evaluation where MuJoCo can
render), then `selfref report` and `selfref maze` figures (~5 min on 2 CPU cores). key=value
overrides apply to every run, e.g. root_dir=/tmp/demo seed=1.
"""


def demo_main(argv: Sequence[str]) -> None:
    if any(a in ("-h", "--help") for a in argv):
        print(DEMO_USAGE, end="")
        return
    bad = [a for a in argv if "=" not in a]
    if bad:
        raise ConfigError(
            f"selfref demo takes key=value overrides, not {bad[0]!r}; e.g. root_dir=/tmp/demo"
        )
    from selfref.demo import run_demo

    run_demo(list(argv))


def bandit_main(argv: Sequence[str]) -> None:
    from selfref.bandit import main as bandit

    bandit(argv)


def sweep_main(argv: Sequence[str]) -> None:
    from selfref.sweep import main as sweep

    sweep(argv)


def maze_main(argv: Sequence[str]) -> None:
    from selfref.maze import main as maze

    maze(argv)


def distill_main(argv: Sequence[str]) -> None:
    from selfref.distill import main as distill

    distill(argv)


def report_main(argv: Sequence[str]) -> None:
    from selfref.report import main as report

    report(argv)


COMMANDS: dict[str, Callable[[], None]] = {"pretrain": pretrain_app, "finetune": finetune_app}
#: Commands with their own argparse options (imported only when used).
TOOLS: dict[str, Callable[[Sequence[str]], None]] = {
    "demo": demo_main,
    "sweep": sweep_main,
    "report": report_main,
    "maze": maze_main,
    "distill": distill_main,
    "bandit": bandit_main,
}


def main(argv: Sequence[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(USAGE, end="")
        return
    command, rest = args[0], args[1:]
    flush_denormals()  # before torch starts its worker threads, which inherit it
    keep_freed_memory()  # no page faults on re-allocated activations
    try:
        if command in TOOLS:
            TOOLS[command](rest)
            return
        if command not in COMMANDS:
            raise ConfigError(
                f"unknown command {command!r}; valid choices: {', '.join([*COMMANDS, *TOOLS])}"
            )
        validate_overrides(command, rest)
        if not any(arg.startswith("-") for arg in rest):  # not for Hydra's -m, --cfg, --help
            _check_composed(command, rest)
    except ConfigError as exc:
        fail(str(exc))
    sys.argv = [f"selfref {command}", *rest]
    COMMANDS[command]()


if __name__ == "__main__":
    main()
