"""The sweep driver (`selfref sweep`, selfref/sweep.py): the paper's grid sizes and run
directories against hand-built lists, agreement with Hydra's own composition and multirun,
skipping of finished runs, pretrain → finetune ordering in the pool (a fake runner), Slurm
submissions through submitit with a fake `sbatch`, one-line errors, and one tiny real sweep."""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from conftest import TINY, run_cli
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from selfref import sweep
from selfref.config import CONFIG_PATH, hydra_context
from selfref.errors import ConfigError
from selfref.utils import StopRequest

#: The paper's ten URL methods, its three URLB domains and their twelve tasks, listed by hand.
METHODS = ["aps", "apt", "cic", "diayn", "disagreement", "icm", "moss", "proto", "rnd", "smm"]
TASKS = {
    "walker": ["walker_stand", "walker_walk", "walker_run", "walker_flip"],
    "quadruped": ["quadruped_walk", "quadruped_run", "quadruped_stand", "quadruped_jump"],
    "jaco": [
        "jaco_reach_top_left",
        "jaco_reach_top_right",
        "jaco_reach_bottom_left",
        "jaco_reach_bottom_right",
    ],
}
BUDGETS = [50_000, 100_000, 500_000, 1_000_000, 2_000_000]

#: Run counts per stage, multiplied out by hand (methods x SR x domains-or-tasks x ... x seeds).
SIZES = {
    "main": {"main_pretrain": 10 * 2 * 3 * 8, "main_finetune": 10 * 2 * 12 * 8},
    "ablation_budget": {
        "ablation_budget_pretrain": 1 * 2 * 1 * 3,
        "ablation_budget_finetune": 1 * 2 * 4 * 5 * 3,
        "ablation_budget_finetune_scratch": 1 * 2 * 4 * 3,
    },
    **{
        f"ablation_{key}": {
            f"ablation_{key}_pretrain": 4 * 1 * 3,
            f"ablation_{key}_finetune": 4 * 4 * 3,
        }
        for key in ("mode", "k", "D", "window")
    },
    "ablation_hidden": {
        "ablation_hidden_pretrain": 10 * 1 * 3 * 8,
        "ablation_hidden_finetune": 10 * 1 * 12 * 8,
    },
    "efficiency_quadruped": {
        "efficiency_quadruped_pretrain": 1 * 2 * 1 * 3,
        "efficiency_quadruped_finetune": 1 * 2 * 4 * 3,
        "efficiency_quadruped_finetune_scratch": 1 * 2 * 4 * 3,
    },
    "maze": {"maze_pretrain": 1 * 1 * 3 * 2, "maze_finetune": 1},
}
assert SIZES["main"] == {"main_pretrain": 480, "main_finetune": 1920}  # the paper's 1920

STAGE_LINE = re.compile(
    r"^(\S+): (\d+) runs, (\d+) finished, (\d+) to run(?: \((\d+) waiting)?", re.M
)


def stage_counts(text: str) -> dict[str, tuple[int, ...]]:
    """`stage: N runs, F finished, T to run (W waiting ...)` lines → {stage: (N, F, T[, W])}."""
    return {
        m[1]: tuple(int(g) for g in m.groups()[1:] if g is not None)
        for m in STAGE_LINE.finditer(text)
    }


def dry_run(args: list[str]) -> tuple[str, sweep.Plan]:
    """`selfref sweep <args> --dry-run`: its output and the plan it printed."""
    plans: list[sweep.Plan] = []
    real = sweep.plan
    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.setattr(sweep, "plan", lambda *a, **k: plans.append(real(*a, **k)) or plans[-1])
        sweep.main([*args, "--dry-run"])
    return out.getvalue(), plans[0]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """One runs tree for the module's read-only plans (nothing is written into it)."""
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="module")
def grids(root) -> dict[str, tuple[str, sweep.Plan]]:
    """Every grid's dry run (output, plan), all on `root`."""
    return {grid: dry_run([grid, f"root_dir={root}"]) for grid in SIZES}


def rel(run: sweep.Run, root: Path) -> Path:
    return run.run_dir.relative_to(root)


# ------------------------------------------------------------------------------------ grid sizes
def test_the_grids_are_the_documented_ones():
    assert set(sweep.experiments()) == set(SIZES)
    for grid, stages in sweep.experiments().items():
        assert [s.name for s in stages] == list(SIZES[grid])  # pretraining stages first


@pytest.mark.xdist_group("grids")  # one worker dry-runs them (~30 s)
@pytest.mark.parametrize("grid", sorted(SIZES))
def test_dry_run_counts_equal_the_grid_sizes(grid, grids):
    text, plan = grids[grid]
    counts = stage_counts(text)
    assert {stage: c[:3] for stage, c in counts.items()} == {
        stage: (n, 0, n) for stage, n in SIZES[grid].items()
    }
    assert len({r.key for r in plan.runs}) == sum(SIZES[grid].values())  # no two share a dir


@pytest.mark.xdist_group("grids")  # one worker dry-runs them (~30 s)
def test_main_grid_runs_and_snapshots_are_the_papers(grids, root):
    _, plan = grids["main"]
    pretrain = {rel(r, root): r for r in plan.runs if r.phase == "pretrain"}
    assert set(pretrain) == {
        Path("pretrain", domain, method + sr, f"seed{seed}")
        for method, sr, domain, seed in itertools.product(METHODS, ("", "_sr"), TASKS, range(8))
    }
    want = {
        Path("finetune", task, method + sr, "pt2000000", f"seed{seed}"): root
        / "pretrain"
        / domain
        / (method + sr)
        / f"seed{seed}"
        / "snapshots"
        / "snapshot_2000000.pt"
        for method, sr, domain, seed in itertools.product(METHODS, ("", "_sr"), TASKS, range(8))
        for task in TASKS[domain]
    }
    finetune = {rel(r, root): r for r in plan.runs if r.phase == "finetune"}
    assert {path: r.snapshot for path, r in finetune.items()} == want
    # Each snapshot is written by the pretraining run of the same method, SR, domain and seed,
    # which also writes the budget ablation's 50k snapshot.
    for path, run in pretrain.items():
        assert {p.name for p in run.produces} == {f"snapshot_{b}.pt" for b in BUDGETS}
        assert all(p.parent.parent == root / path for p in run.produces)


@pytest.mark.xdist_group("grids")  # one worker dry-runs them (~30 s)
def test_ablation_runs_are_filed_by_their_setting(grids, root):
    def names(grid: str, stage: str) -> set[str]:
        return {rel(r, root).parts[2] for r in grids[grid][1].runs if r.stage == stage}

    sr = {
        "mode": ["rnd_sr", "rnd_sr-nn", "rnd_sr-random", "rnd_sr-noise"],
        "k": ["rnd_sr-k1", "rnd_sr-k5", "rnd_sr", "rnd_sr-k20"],
        "D": ["rnd_sr-D1", "rnd_sr-D3", "rnd_sr", "rnd_sr-D10"],
        "window": ["rnd_sr-window10000", "rnd_sr-window50000", "rnd_sr", "rnd_sr-window1000000"],
    }
    for key, want in sr.items():
        for phase in ("pretrain", "finetune"):
            assert names(f"ablation_{key}", f"ablation_{key}_{phase}") == set(want)
    _, budget = grids["ablation_budget"]
    by_stage: dict[str, set[tuple[str, str]]] = {}
    for r in budget.runs:
        if r.phase == "finetune":
            by_stage.setdefault(r.stage, set()).add(rel(r, root).parts[2:4])
    assert by_stage["ablation_budget_finetune"] == {
        (name, f"pt{b}") for name in ("rnd", "rnd_sr") for b in BUDGETS
    }
    assert by_stage["ablation_budget_finetune_scratch"] == {("ddpg", "pt0"), ("ddpg_sr", "pt0")}
    assert all(r.snapshot is None for r in budget.runs if r.stage.endswith("scratch"))
    _, hidden = grids["ablation_hidden"]
    assert all(rel(r, root).parts[0] == "hidden1024" for r in hidden.runs)
    assert all(
        r.snapshot is not None and r.snapshot.is_relative_to(root / "hidden1024/pretrain")
        for r in hidden.runs
        if r.phase == "finetune"
    )
    _, efficiency = grids["efficiency_quadruped"]
    assert all(rel(r, root).parts[0] == "efficiency_quadruped" for r in efficiency.runs)
    finetunes = [r for r in efficiency.runs if r.phase == "finetune"]
    assert {rel(r, root).parts[3:5] for r in finetunes} == {
        ("rnd", "pt100000"),
        ("rnd_sr", "pt100000"),
        ("ddpg", "pt0"),
        ("ddpg_sr", "pt0"),
    }
    assert all(
        r.snapshot is not None
        and r.snapshot.is_relative_to(root / "efficiency_quadruped/pretrain")
        and r.snapshot.name == "snapshot_100000.pt"
        for r in finetunes
        if not r.stage.endswith("scratch")
    )


@pytest.mark.xdist_group("grids")  # one worker dry-runs them (~30 s)
def test_ablations_reuse_the_main_grids_runs(grids):
    main = {r.key: r for r in grids["main"][1].runs if r.phase == "pretrain"}
    shared = {grid: [r for r in grids[grid][1].runs if r.key in main] for grid in SIZES}
    # budget: all 6 (rnd, rnd_sr x 3 seeds); mode/k/D/window: the default setting's 3 seeds.
    assert {g: len(runs) for g, runs in shared.items() if g != "main"} == {
        "ablation_budget": 6,
        "ablation_mode": 3,
        "ablation_k": 3,
        "ablation_D": 3,
        "ablation_window": 3,
        "ablation_hidden": 0,
        "efficiency_quadruped": 0,  # 100k-frame runs of their own
        "maze": 0,
    }
    # ... as the same runs: their configs, composed by Hydra from either command, are equal.
    with initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"):
        for grid in ("ablation_budget", "ablation_mode"):
            run = shared[grid][-1]
            a, b = (
                OmegaConf.to_container(
                    compose(config_name="pretrain", overrides=list(r.overrides)), resolve=True
                )
                for r in (run, main[run.key])
            )
            assert a == b


@pytest.mark.xdist_group("grids")  # one worker dry-runs them (~30 s)
def test_run_dirs_are_where_hydra_puts_them(grids):
    """The driver composes each combination of config groups once; a fresh Hydra compose of a
    run's command gives the same directory, and so does the multirun's sweep dir/subdir."""
    sample = []
    for grid in ("main", "ablation_hidden", "ablation_mode", "ablation_budget"):
        runs = grids[grid][1].runs
        sample += runs[len(runs) // 17 :: len(runs) // 8]  # pretrain and finetune, all stages
    with initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"):
        for run in sample:
            cfg = compose(
                config_name=run.phase, overrides=list(run.overrides), return_hydra_config=True
            )
            assert Path(cfg.run_dir) == run.run_dir
            assert Path(cfg.hydra.sweep.dir, cfg.hydra.sweep.subdir) == run.run_dir


def test_the_composer_gives_hydras_config_for_every_kind_of_override():
    """Configs are overridden in place between runs: additions (+key), dict values and group
    choices must still give exactly what a fresh compose gives."""
    runs = [
        ["agent=rnd", f"seed={s}", f"+extra={{a: {s}}}", "sr=on", f"sr.k={s + 1}", f"+n={s}"]
        for s in range(3)
    ] + [["agent=icm", "seed=5", "sr=off", "ddpg.hidden_dim=64"]]
    with initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"):
        composer = sweep._Composer()
        for overrides in runs:
            cfg = OmegaConf.to_container(composer("pretrain", overrides), resolve=True)
            fresh = compose(config_name="pretrain", overrides=overrides)
            assert cfg == OmegaConf.to_container(fresh, resolve=True)


def test_plain_hydra_multirun_of_an_experiment_finds_the_same_runs(tmp_path):
    """`selfref pretrain -m +experiment=...` (Hydra's basic launcher) runs in the directories the
    driver computes: with their summary.json there, every job reports itself complete."""
    args = ["agent=rnd", "domain=walker", "seed=0,1", f"root_dir={tmp_path}"]
    plan = sweep.plan("ablation_hidden_pretrain", args)
    for run in plan.runs:
        run.run_dir.mkdir(parents=True)
        (run.run_dir / "summary.json").write_text("{}")
    out = run_cli("pretrain", "-m", "+experiment=ablation_hidden_pretrain", *args, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("already complete") == 2
    assert sorted(p.parent for p in tmp_path.rglob("summary.json")) == sorted(
        r.run_dir for r in plan.runs
    )


# ----------------------------------------------------------------------------- scale-down overrides
def test_scale_down_overrides_reach_the_right_phase(tmp_path):
    root = f"root_dir={tmp_path}"
    plan = sweep.plan(
        "main",
        [
            "agent=rnd",
            "sr=off",
            "seed=0",
            "task=walker_run",
            "pretrain.snapshots=[1000]",
            "finetune.snapshot_ts=1000",
            "num_train_frames=2000",
            root,
        ],
    )
    pre, fin = plan.runs
    assert rel(pre, tmp_path) == Path("pretrain/walker/rnd/seed0")  # task= → its domain
    assert pre.produces == (pre.run_dir / "snapshots/snapshot_1000.pt",)
    assert rel(fin, tmp_path) == Path("finetune/walker_run/rnd/pt1000/seed0")
    assert fin.snapshot == pre.produces[0]
    assert "num_train_frames=2000" in pre.overrides and "num_train_frames=2000" in fin.overrides
    plan = sweep.plan("main", ["agent=rnd", "sr=off", "seed=0", "domain=jaco", root])
    assert [rel(r, tmp_path).parts[1] for r in plan.runs] == ["jaco", *TASKS["jaco"]]


def test_runs_two_stages_share_are_run_once(tmp_path):
    # agent=rnd turns the scratch stage into RND from the default 100k snapshot: the budget
    # stage's pt100000 runs, with equal configs, so they are kept once.
    args = ["agent=rnd", "seed=0", "task=quadruped_walk", f"root_dir={tmp_path}"]
    plan = sweep.plan("ablation_budget", args)
    assert Counter(r.stage for r in plan.runs) == {
        "ablation_budget_pretrain": 2,
        "ablation_budget_finetune": 2 * 5,
    }


def test_runs_that_share_a_directory_but_not_a_config_are_refused(tmp_path):
    # Run names do not carry ddpg.hidden_dim (why ablation_hidden files its runs apart).
    same_dir = ["agent=rnd", "domain=walker", f"root_dir={tmp_path}"]
    a = sweep.Run("a", "pretrain", tuple(same_dir), tmp_path, tmp_path)
    b = sweep.Run("b", "pretrain", (*same_dir, "ddpg.hidden_dim=1024"), tmp_path, tmp_path)
    with hydra_context(), pytest.raises(ConfigError, match="differ in ddpg"):
        sweep._check_same(a, b)


# ----------------------------------------------------------------------------------------- skipping
def touch(path: Path, text: str = "{}") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_finished_runs_are_skipped(tmp_path):
    args = ["ablation_budget", f"root_dir={tmp_path}"]
    _, plan = dry_run(args)
    pre = [r for r in plan.runs if r.phase == "pretrain"]
    for run in pre[:2]:  # finished pretraining runs, with their snapshots
        touch(run.run_dir / "summary.json")
        for snap in run.produces:
            touch(snap)
    finished_dirs = {r.run_dir for r in pre[:2]}
    ft = [r for r in plan.runs if r.stage == "ablation_budget_finetune"]
    done_ft = [r for r in ft if r.snapshot.parent.parent not in finished_dirs][:3]
    for run in done_ft:
        touch(run.run_dir / "result.json")
    text, again = dry_run(args)
    counts = stage_counts(text)
    assert counts["ablation_budget_pretrain"] == (6, 2, 4)
    # 117 to run; each pretraining run feeds 4 tasks x 5 budgets = 20 of them: 40 can start now.
    assert counts["ablation_budget_finetune"] == (120, 3, 117, 117 - 2 * 20)
    assert counts["ablation_budget_finetune_scratch"] == (24, 0, 24, 0)
    skipped = {r.key for r in [*pre[:2], *done_ft]}
    assert {r.key for r in again.todo} == {r.key for r in plan.runs} - skipped


def test_the_dry_run_says_how_far_started_runs_are_and_whether_they_run(tmp_path):
    """A run with a train.csv is started: its last row's frame out of its config's frames;
    running while a process holds its flock (the lock file's text outlives its holder),
    otherwise stopped, to resume from its checkpoint or, without one, to start again."""
    from selfref.utils import RunLock

    args = ["efficiency_quadruped", f"root_dir={tmp_path}"]
    _, plan = dry_run(args)
    running, resumable, restarts = plan.runs[:3]
    for run in (running, resumable, restarts):
        touch(run.run_dir / "config.yaml", "num_train_frames: 100010\n")
        (run.run_dir / "train.csv").write_text("frame,episode\n1000,1\n2000,2\n")
    touch(resumable.run_dir / "checkpoint.pt", "")
    lock = RunLock(running.run_dir)
    lock.acquire()
    stale = RunLock(resumable.run_dir)  # its text stays after the lock is dropped
    stale.acquire()
    stale.release()
    try:
        text, _ = dry_run(args)
    finally:
        lock.release()
    where = "frame 2,000 of 100,010"
    assert f"started: {running.run_dir}: {where}, running (pid {os.getpid()})" in text
    assert f"started: {resumable.run_dir}: {where}, stopped: resumes from its checkpoint" in text
    assert f"started: {restarts.run_dir}: {where}, stopped before its first checkpoint" in text
    assert text.count("started: ") == 3
    assert f"started: {running.run_dir}: {where}, stopped" in dry_run(args)[0]  # released


def test_a_missing_snapshot_nobody_writes_is_a_one_line_error(tmp_path, capsys):
    args = ["ablation_budget", "seed=0", "sr=off", f"root_dir={tmp_path}", "--dry-run"]
    (pre,) = [r for r in sweep.plan(*args[:1], args[1:4]).runs if r.phase == "pretrain"]
    touch(pre.run_dir / "summary.json")  # finished, but its snapshots are gone
    with pytest.raises(SystemExit) as exit_:
        sweep.main(args)
    assert exit_.value.code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("selfref: error: 20 finetune run(s) need a snapshot that does not exist")
    assert str(pre.run_dir / "snapshots") in line


# ---------------------------------------------------------------------------- the pool (fake runs)
class FakeRunner:
    """Stands in for `selfref <phase>`: a pretraining run writes its snapshots (failing after
    `fail[key]` of them, if listed) then summary.json; a finetune run checks its snapshot and
    writes result.json. Events are logged in the order they happen."""

    def __init__(self, fail: dict[str, int] | None = None, after_first_snapshot=None):
        self.fail = fail or {}
        self.after_first_snapshot = after_first_snapshot
        self.events: list[tuple[str, str]] = []
        self.lock = threading.Lock()

    def note(self, kind: str, what: str) -> None:
        with self.lock:
            self.events.append((kind, what))

    def __call__(self, run: sweep.Run, log: Path | None) -> int:
        self.note("start", run.key)
        if run.phase == "pretrain":
            for i, snap in enumerate(run.produces):
                if self.fail.get(run.key) == i:
                    self.note("end", run.key)
                    return 1
                touch(snap, "")
                self.note("snapshot", os.path.abspath(snap))
                if i == 0 and self.after_first_snapshot:
                    self.after_first_snapshot(run)
            touch(run.run_dir / "summary.json")
        else:
            if run.snapshot is not None and not run.snapshot.exists():
                self.note("MISSING", str(run.snapshot))
            touch(run.run_dir / "result.json")
        self.note("end", run.key)
        return 0

    def index(self, kind: str, what: str) -> int:
        return self.events.index((kind, what))


def pool(plan: sweep.Plan, runner: FakeRunner, workers: int) -> sweep.Outcome:
    return sweep.run_pool(plan, workers, runner, logs=False, poll_s=0.01, echo=lambda _: None)


def test_pool_starts_each_finetune_after_its_snapshot_and_skips_on_rerun(tmp_path):
    args = [f"root_dir={tmp_path}"]
    plan = sweep.plan("ablation_budget", args)
    runner = FakeRunner()
    outcome = pool(plan, runner, workers=3)
    assert len(outcome.ok) == 150 and not outcome.failed and not outcome.blocked
    assert not [e for e in runner.events if e[0] == "MISSING"]
    for run in plan.todo:
        if run.snapshot is not None:
            snap = runner.index("snapshot", os.path.abspath(run.snapshot))
            assert snap < runner.index("start", run.key)
    # Everything is finished now: a rerun plans nothing and starts no process.
    again = sweep.plan("ablation_budget", args)
    assert again.todo == []
    assert sweep.run_pool(again, 3, lambda run, log: pytest.fail("started")).ok == []


def test_one_worker_runs_all_pretraining_first(tmp_path):
    plan = sweep.plan("ablation_budget", ["seed=0", f"root_dir={tmp_path}"])
    runner = FakeRunner()
    pool(plan, runner, workers=1)
    starts = [key for kind, key in runner.events if kind == "start"]
    phases = {r.key: r.phase for r in plan.runs}
    assert [phases[k] for k in starts] == ["pretrain"] * 2 + ["finetune"] * (2 * 20 + 2 * 4)


def test_a_finetune_starts_once_its_snapshot_exists_while_pretraining_goes_on(tmp_path):
    plan = sweep.plan(
        "ablation_budget", ["sr=off", "seed=0", "task=quadruped_walk", f"root_dir={tmp_path}"]
    )
    started = threading.Event()
    waited: list[bool] = []
    runner = FakeRunner(after_first_snapshot=lambda run: waited.append(started.wait(timeout=20)))
    inner = runner.__call__

    def run_and_signal(run: sweep.Run, log: Path | None) -> int:
        if run.snapshot is not None:
            started.set()
        return inner(run, log)

    outcome = sweep.run_pool(plan, 2, run_and_signal, logs=False, poll_s=0.01, echo=lambda _: None)
    assert waited == [True] and len(outcome.ok) == 1 + 5 + 1  # pretrain, budgets, scratch
    (pre,) = [r for r in plan.runs if r.phase == "pretrain"]
    (first,) = [r for r in plan.runs if r.snapshot and r.snapshot.name == "snapshot_50000.pt"]
    assert runner.index("start", first.key) < runner.index("end", pre.key)


def test_a_failed_pretraining_blocks_only_the_finetunes_it_did_not_feed(tmp_path, capsys):
    plan = sweep.plan("ablation_budget", ["seed=0", f"root_dir={tmp_path}"])
    (bad,) = [r for r in plan.runs if r.phase == "pretrain" and r.run_dir.parent.name == "rnd_sr"]
    runner = FakeRunner(fail={bad.key: 1})  # crashes after writing its 50k snapshot
    lines: list[str] = []
    outcome = sweep.run_pool(plan, 2, runner, logs=False, poll_s=0.01, echo=lines.append)
    assert [r.key for r, _ in outcome.failed] == [bad.key]
    # Each finished run says how far the grid is; the last one, how it ended.
    done = [line for line in lines if line.startswith("[sweep] done (")]
    tallies = [line.split("; ")[1].split(")")[0] for line in done]
    assert len(done) == len(outcome.ok)
    assert [t.split(" of ")[0] for t in tallies] == [str(i + 1) for i in range(len(done))]
    assert all(f" of {len(plan.todo)} done" in t for t in tallies)
    assert tallies[-1].endswith("done, 1 failed")  # the failure is a pretraining run: early
    # rnd_sr: 4 tasks from the 50k snapshot ran; the 4 x 4 from 100k..2M could not start.
    assert len(outcome.blocked) == 4 * 4
    assert {b.snapshot.name for b in outcome.blocked} == {f"snapshot_{b}.pt" for b in BUDGETS[1:]}
    assert len(outcome.ok) == 1 + 20 + 4 + 2 * 4
    assert not [e for e in runner.events if e[0] == "MISSING"]
    assert sweep._report(plan, outcome) == 1
    assert "1 failed, 16 not started" in capsys.readouterr().out


# ----------------------------------------------------------------------------- slurm (fake sbatch)
@pytest.fixture
def fake_slurm(tmp_path, monkeypatch) -> Path:
    """`sbatch` that keeps each submission file as <job id>.sh and answers like Slurm, `srun`
    (submitit looks for it), and `squeue` listing the ids in the `queue` file."""
    bin_dir, state = tmp_path / "bin", tmp_path / "slurm"
    bin_dir.mkdir()
    state.mkdir()
    scripts = {
        "sbatch": 'n=$(cat "$FAKE_SLURM/counter" 2>/dev/null || echo 1000)\n'
        'echo $((n + 1)) > "$FAKE_SLURM/counter"\ncp "$1" "$FAKE_SLURM/$n.sh"\n'
        'echo "Submitted batch job $n"\n',
        "srun": "exit 0\n",
        "squeue": 'cat "$FAKE_SLURM/queue" 2>/dev/null\n',
    }
    for name, body in scripts.items():
        (bin_dir / name).write_text("#!/bin/sh\n" + body)
        (bin_dir / name).chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_SLURM", str(state))
    return state


def sbatch_flags(state: Path) -> dict[int, dict[str, str]]:
    """The #SBATCH flags of every submission, by job id."""
    flag = re.compile(r"^#SBATCH --([\w-]+)(?:=(.*))?$", re.M)
    return {int(p.stem): dict(flag.findall(p.read_text())) for p in state.glob("*.sh")}


def test_slurm_finetune_arrays_wait_on_the_job_writing_their_snapshot(tmp_path, fake_slurm):
    from submitit.core.utils import DelayedSubmission

    root = tmp_path / "runs"
    args = [
        "ablation_budget",
        "--launcher",
        "slurm",
        "hydra.launcher.partition=gpu",
        "hydra.launcher.cpus_per_task=4",
        "pretrain.hydra.launcher.timeout_min=100",
        f"root_dir={root}",
    ]
    sweep.main(args)
    flags = sbatch_flags(fake_slurm)
    # one pretraining array, one finetune array per pretraining run, one for the scratch runs
    assert sorted(flags) == list(range(1000, 1000 + 1 + 6 + 1))
    assert flags[1000]["array"] == "0-5%6" and flags[1000]["time"] == "100"
    assert flags[1000]["job-name"] == "selfref-pretrain" and "dependency" not in flags[1000]
    assert all(f["partition"] == "gpu" and f["cpus-per-task"] == "4" for f in flags.values())
    manifest = json.loads((root / "slurm_jobs.json").read_text())
    assert len(manifest) == 150
    for key, job in manifest.items():
        parts = Path(key).relative_to(root).parts
        if parts[0] != "finetune":
            continue
        name, seed = parts[2], parts[4]  # finetune/<task>/<name>/pt<frames>/seed<n>
        f = flags[int(job.split("_")[0])]
        assert f["time"] == "360" and f["job-name"] == "selfref-finetune"
        if name.startswith("ddpg"):
            assert "dependency" not in f
        else:  # the pretraining run of the same name and seed, by its recorded job id
            producer = root / "pretrain" / "quadruped" / name / seed
            assert f["dependency"] == f"afterok:{manifest[str(producer)]}"
            assert f["kill-on-invalid-dep"] == "yes" and f["array"] == "0-19%20"
    # What a job runs: that run's own command, with torch threads = the job's CPUs.
    runs = {r.key: r for r in sweep.plan("ablation_budget", [f"root_dir={root}"]).runs}
    for key in list(manifest)[::37]:
        job = manifest[key]
        pickled = root / ".submitit" / job / f"{job}_submitted.pkl"
        command = DelayedSubmission.load(pickled).function
        assert command.argv[2:] == [
            "selfref",
            runs[key].phase,
            *runs[key].overrides,
            "torch_threads=4",
        ]

    # Run again while everything is queued: nothing is resubmitted.
    (fake_slurm / "queue").write_text("\n".join(manifest.values()) + "\n")
    sweep.main(args)
    assert len(sbatch_flags(fake_slurm)) == 8
    # The pretraining jobs are still queued but the finetune jobs are gone: only those are
    # resubmitted, waiting on the recorded pretraining jobs.
    pre_ids = [job for key, job in manifest.items() if "/pretrain/" in key]
    (fake_slurm / "queue").write_text("\n".join(pre_ids) + "\n")
    sweep.main(args)
    new = {k: f for k, f in sbatch_flags(fake_slurm).items() if k >= 1008}
    assert len(new) == 6 + 1
    assert sorted(f["dependency"] for f in new.values() if "dependency" in f) == sorted(
        f"afterok:{j}" for j in pre_ids
    )


@pytest.mark.slow
def test_a_slurm_jobs_checkpoint_lets_the_run_checkpoint_then_requeues_it(tmp_path):
    """What submitit calls on SIGUSR2 before a time limit: the run is told to stop, writes its
    checkpoint and exits; the requeued command resumes it to the end."""
    run = tmp_path / "pretrain" / "point_mass_maze" / "rnd" / "seed0"
    argv = [sys.executable, "-m", "selfref", "pretrain", "agent=rnd", "domain=point_mass_maze",
            "num_train_frames=5000", "snapshots=[5000]", "agent.rep_dim=16",
            "checkpoint_every_frames=0", f"root_dir={tmp_path}", *TINY]  # fmt: skip
    command = sweep.SlurmCommand(argv, str(tmp_path))
    failure: list[BaseException] = []

    def job() -> None:
        try:
            command()
        except BaseException as exc:
            failure.append(exc)

    thread = threading.Thread(target=job)
    thread.start()
    deadline = time.monotonic() + 120
    while not (run / "train.csv").exists() or not (run / "train.csv").read_text().count("\n") > 1:
        assert time.monotonic() < deadline and thread.is_alive(), "the run did not start"
        time.sleep(0.2)
    requeued = command.checkpoint()
    thread.join(timeout=60)
    assert isinstance(failure[0], subprocess.CalledProcessError)
    assert failure[0].returncode == 128 + signal.SIGUSR2
    assert (run / "checkpoint.pt").exists() and not (run / "summary.json").exists()
    assert requeued.function.argv == argv
    requeued.function()  # the requeued job
    assert json.loads((run / "summary.json").read_text())["pretrain_frames"] == 5000


# --------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["nope"],
            "unknown experiment 'nope'; valid choices: ablation_D, ablation_budget, "
            "ablation_hidden, ablation_k, ablation_mode, ablation_window, efficiency_quadruped, "
            "main, maze (or one stage of one, e.g. main_pretrain)",
        ),
        (
            ["main", "--launcher", "cloud"],
            "unknown launcher 'cloud'; valid choices: local, pool, slurm",
        ),
        (
            ["main", "--launcher", "pool", "--workers", "0"],
            "--workers='0' is invalid; valid values: integers >= 1",
        ),
        (["main", "--workers", "2"], "--workers applies to --launcher pool, not local"),
        (
            ["main", "--launcher", "slurm", "hydra.launcher.partitio=gpu"],
            "unknown hydra.launcher key 'partitio'",
        ),
        (
            ["main", "hydra.launcher.partition=gpu"],
            "hydra.launcher.* settings apply to --launcher slurm",
        ),
        (["ablation_budget", "agent=rndd"], "unknown agent 'rndd'; valid choices: "),
        (["ablation_budget", "domain=mars"], "unknown domain 'mars'; valid choices: walker"),
        (["ablation_budget", "nokey=1"], "ablation_budget_pretrain: Could not override 'nokey'."),
    ],
)
def test_bad_input_is_one_line_exit_2(args, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_:
        sweep.main([*args, f"root_dir={tmp_path}", "--dry-run"])
    assert exit_.value.code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"selfref: error: {message}")
    assert not any(tmp_path.iterdir())


def test_usage_lists_the_experiments(capsys):
    sweep.main([])
    out = capsys.readouterr().out
    assert out.startswith("usage: selfref sweep <experiment>")
    assert "main             main_pretrain main_finetune" in out


# ------------------------------------------------------------------------------ a real tiny sweep
def test_tiny_real_sweep_runs_pretrain_then_finetune_then_skips(tmp_path, capsys, monkeypatch):
    args = [
        "main",
        "agent=rnd",
        "sr=off",
        "seed=0",
        "task=point_mass_maze_reach_top_left",
        "num_train_frames=1000",
        "pretrain.snapshots=[1000]",
        "finetune.snapshot_ts=1000",
        "finetune.eval_every_frames=0",
        "finetune.num_eval_episodes=1",
        "agent.rep_dim=16",
        f"root_dir={tmp_path}",
        *TINY,
    ]
    sweep.main(args)
    assert "main: 2 done, 0 failed" in capsys.readouterr().out
    summary = json.loads((tmp_path / "pretrain/point_mass_maze/rnd/seed0/summary.json").read_text())
    assert list(summary["snapshots"]) == ["1000"]
    result = json.loads(
        (
            tmp_path / "finetune/point_mass_maze_reach_top_left/rnd/pt1000/seed0/result.json"
        ).read_text()
    )
    assert result["pretrain_frames"] == 1000 and result["finetune_frames"] == 1000
    monkeypatch.setattr(sweep, "run_process", lambda run, log: pytest.fail("started a run"))
    sweep.main(args)
    counts = stage_counts(capsys.readouterr().out)
    assert counts == {"main_pretrain": (1, 1, 0), "main_finetune": (1, 1, 0, 0)}


def test_a_stop_signal_to_the_sweep_stops_its_runs_after_their_checkpoint(tmp_path, monkeypatch):
    """SIGTERM to the sweep (a batch system stopping the pool): no further run starts, the
    running ones get SIGTERM (they checkpoint and exit 128 + 15), and the pool waits for them."""
    # A run that, on SIGTERM, takes a while to write its checkpoint (a marker file) and exits.
    child = (
        "import pathlib, signal, sys, time\n"
        "def stop(*a):\n"
        "    time.sleep(0.5)\n"
        "    pathlib.Path(sys.argv[1]).write_text('checkpoint')\n"
        "    sys.exit(128 + signal.SIGTERM)\n"
        "signal.signal(signal.SIGTERM, stop)\n"
        "time.sleep(60)\n"
    )
    marks = tmp_path / "checkpoints"
    marks.mkdir()

    def argv(self: sweep.Run) -> list[str]:
        return [sys.executable, "-c", child, str(marks / f"{self.key.replace('/', '_')}.pt")]

    monkeypatch.setattr(sweep.Run, "argv", argv)
    plan = sweep.plan("ablation_budget", ["seed=0", f"root_dir={tmp_path}"])

    def signal_once_both_run() -> None:
        deadline = time.monotonic() + 30
        while len(sweep._LIVE) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(1.0)  # the children install their handler
        os.kill(os.getpid(), signal.SIGTERM)

    lines: list[str] = []
    timer = threading.Thread(target=signal_once_both_run)
    with StopRequest() as stop:
        timer.start()
        outcome = sweep.run_pool(plan, 2, sweep.run_process, logs=False, poll_s=0.01,
                                 echo=lines.append, stop=stop)  # fmt: skip
    timer.join()
    assert outcome.signal_name == "SIGTERM" and len(outcome.stopped) == 2, outcome.failed
    assert len(list(marks.glob("*.pt"))) == 2  # the pool returned after both checkpoints
    assert not outcome.ok and not outcome.failed and not sweep._LIVE
    assert "[sweep] SIGTERM: no more runs start; the running ones checkpoint" in lines
    assert sum("stopped (exit 143)" in line for line in lines) == 2
    assert sum(line.startswith("[sweep 1/") or line.startswith("[sweep 2/") for line in lines) == 2
