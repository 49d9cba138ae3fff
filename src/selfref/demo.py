"""`selfref demo`: the main job on its small embedded default.

On point_mass_maze, APT and APT + Self-Reference pretrain briefly (reward-free), each finetunes
from its snapshot on point_mass_maze_reach_top_left, and the demo ends with what a paper's
figures are made of: `selfref report` over the two finetunes and the maze figures of
`selfref maze` (visitation, coverage, the query module at work). It uses the same configs and
loop as `selfref pretrain/finetune`; only the frame budgets are small. Extra `key=value`
arguments override every run (e.g. `root_dir=/tmp/demo seed=1`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from selfref import config
from selfref.errors import ConfigError, first_line
from selfref.train.workspace import Workspace

#: Budgets chosen by measurement (docs/demo timing in the README): the whole demo in ≤ 10 min on
#: a slow 2-core machine. Long enough to show every part at work, far too short to compare APT
#: with APT + SR: that is `selfref maze` (100k frames, 3 seeds; results/maze_100k/).
PRETRAIN_FRAMES = 4_000
FINETUNE_FRAMES = 2_000
AGENT = "apt"
DOMAIN = "point_mass_maze"
TASK = "point_mass_maze_reach_top_left"
DEMO_OVERRIDES = [
    "root_dir=runs/demo",
    "num_seed_frames=1000",
    "checkpoint_every_frames=0",
]
#: Keys the demo sets per run: an override of them would make the runs alike.
OWN_KEYS = ("agent", "sr", "domain", "task", "snapshot_ts", "snapshots", "num_train_frames")


def video_setting() -> tuple[str, str | None]:
    """`save_video=last` (each finetune's final evaluation episode as an mp4) where this machine
    can render and encode, else `save_video=false` and the one line saying what is missing: the
    demo must run on every machine the README's setup makes. The runs share this process, so
    the rendering backend is chosen here, before dm_control first loads."""
    import importlib.util

    from selfref.envs import enable_rendering

    if not all(importlib.util.find_spec(m) for m in ("imageio", "imageio_ffmpeg")):
        return "save_video=false", "no video: pip install -e '.[video]'"
    try:
        enable_rendering()
    except ConfigError as exc:
        return "save_video=false", f"no video: {first_line(exc)}"
    return "save_video=last", None


def _compose(name: str, overrides: list[str]) -> DictConfig:
    """The run's config; a bad override is one line, as on the `selfref pretrain/finetune`
    command line."""
    return config.compose(name, overrides, context="bad demo override")


def _workspace(cfg: DictConfig) -> Workspace:
    """The run's workspace: its config checked, nothing built or written yet."""
    try:
        return Workspace(cfg, cfg.run_dir)
    except OmegaConfBaseException as exc:  # e.g. an interpolation that does not resolve
        raise _bad_override(exc) from None


def _bad_override(exc: Exception) -> ConfigError:
    return ConfigError(f"bad demo override: {first_line(exc)}")


def _label(sr: bool) -> str:
    return f"{AGENT.upper()}{' + SR' if sr else ''}"


def run_demo(
    extra: list[str],
    pretrain_frames: int = PRETRAIN_FRAMES,
    finetune_frames: int = FINETUNE_FRAMES,
    reps: int = 2000,
) -> dict[str, Any]:
    """Run the demo; `extra` overrides apply to every run (tests pass tiny networks)."""
    for item in extra:
        key = item.partition("=")[0].lstrip("+")
        if key in OWN_KEYS:
            raise ConfigError(
                f"the demo sets {key} itself (it runs {AGENT} with sr=off and sr=on); "
                "valid overrides: any other key, e.g. root_dir=..., seed=..., sr.k=..."
            )
    start = time.perf_counter()
    common = [*DEMO_OVERRIDES, *extra]
    video, missing = video_setting()
    if any(o.lstrip("+").startswith("save_video=") for o in extra):
        video, missing = "", None  # the user's own choice
    if missing is not None:
        print(f"selfref demo: {missing}", flush=True)
    steps = 5
    pretrain_overrides = {
        sr: [
            f"agent={AGENT}",
            f"domain={DOMAIN}",
            f"sr={'on' if sr else 'off'}",
            f"num_train_frames={pretrain_frames}",
            f"snapshots=[{pretrain_frames}]",
            "keep_checkpoint=true",  # its replay holds the visited states for the figures
            *common,
        ]
        for sr in (False, True)
    }
    finetune_overrides = {
        sr: [
            f"agent={AGENT}",
            f"task={TASK}",
            f"sr={'on' if sr else 'off'}",
            f"snapshot_ts={pretrain_frames}",
            f"num_train_frames={finetune_frames}",
            f"eval_every_frames={max(finetune_frames // 2, 1)}",
            "num_eval_episodes=5",
            *([video] if video else []),
            *common,
        ]
        for sr in (False, True)
    }
    # Before anything runs, every run's config is composed and the pretraining runs' workspaces
    # check theirs (the values the finetunes share with them included): a bad override fails in
    # a second, not after minutes of pretraining. A finetune's workspace needs its snapshot, so
    # it is built when its turn comes.
    finetune_cfgs = {sr: _compose("finetune", o) for sr, o in finetune_overrides.items()}
    pretrained = {sr: _workspace(_compose("pretrain", o)) for sr, o in pretrain_overrides.items()}
    for i, (sr, ws) in enumerate(pretrained.items(), 1):
        print(
            f"selfref demo: {i}/{steps} pretraining {_label(sr)} on {DOMAIN} "
            f"({pretrain_frames:,} reward-free frames)",
            flush=True,
        )
        ws.run()
    finetuned: dict[bool, dict[str, Any]] = {}
    for i, sr in enumerate((False, True), 3):
        print(
            f"selfref demo: {i}/{steps} finetuning {_label(sr)} on {TASK} "
            f"({finetune_frames:,} frames)",
            flush=True,
        )
        ws = _workspace(finetune_cfgs[sr])
        finetuned[sr] = {"result": ws.run(), "run_dir": str(ws.run_dir)}

    print(f"selfref demo: {steps}/{steps} report and maze figures", flush=True)
    root = Path(pretrained[True].cfg.root_dir)
    figures = _figures(pretrained, root / "figures")
    report = _report(root, reps)

    minutes = (time.perf_counter() - start) / 60
    print(f"\nselfref demo finished in {minutes:.1f} min")
    for sr, ws in pretrained.items():
        print(f"  pretraining {_label(sr):9s}  {ws.run_dir}")
    for sr, run in finetuned.items():
        score = run["result"]["score"] if run["result"] else float("nan")
        print(f"  finetune    {_label(sr):9s}  {run['run_dir']}  score {score:.1f}")
    for name, value in figures["coverage"].items():
        print(f"  coverage    {name:9s}  {value:.0%} of the maze's cells after pretraining")
    print(f"  report:     {report}")
    print(f"  figures:    {', '.join(str(p) for p in figures['files'])}")
    print(f"  TensorBoard: tensorboard --logdir {root}")
    summary = {
        "pretrain": {_label(sr): str(ws.run_dir) for sr, ws in pretrained.items()},
        "finetune": {_label(sr): run for sr, run in finetuned.items()},
        "coverage": figures["coverage"],
        "report": str(report),
        "figures": [str(p) for p in figures["files"]],
    }
    path = root / "demo_summary.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"  summary:    {path}")
    return summary


def _figures(pretrained: dict[bool, Workspace], out: Path) -> dict[str, Any]:
    """`selfref maze`'s figures for the two pretraining runs (one seed)."""
    from selfref import maze

    visited = {
        maze.method_label(AGENT, sr): maze.load_visited(ws.run_dir) for sr, ws in pretrained.items()
    }
    frames = maze.quarters(next(iter(visited.values())).frames)
    table = maze.coverage_table({(name, 0): run for name, run in visited.items()}, frames)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "coverage.csv", index=False)
    files = [out / "coverage.csv", *maze.plot_coverage(table, out / "coverage")]
    positions = {name: {f: run.positions(f) for f in frames} for name, run in visited.items()}
    files += maze.plot_visitation(positions, out / "visitation")
    ws = maze.restore_workspace(pretrained[True].run_dir)
    trace = maze.trace_queries(ws, int(ws.cfg.seed) + 20_000)
    trace.label = f"Query module after {ws.global_frame:,} reward-free frames ({_label(True)})"
    trace.show_return = False
    files.append(maze.plot_queries(trace, out / "queries_pretrain.png"))
    last = table[table.frames == max(frames)]
    coverage = {maze.display_name(r.method): float(r.coverage) for r in last.itertuples()}
    return {"coverage": coverage, "files": files}


def _report(root: Path, reps: int) -> Path:
    from selfref import report

    out = root / "report"
    built = report.build_report([root / "finetune"], reps=reps, seed=0, exclude=out)
    return report.write_report(built, out)
