"""The repository scripts that handle committed results: scripts/collect_runs.py, rerun.py,
efficiency_verdicts.py."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import load_script


def _runs(root: Path) -> None:
    """A finished pretraining run (with its snapshot and checkpoint), a finished finetune (with
    replay) and an unfinished finetune."""
    pre = root / "pretrain" / "quadruped" / "rnd" / "seed0"
    (pre / "snapshots").mkdir(parents=True)
    for name in ("summary.json", "config.yaml", "train.csv", "checkpoint.pt"):
        (pre / name).write_text(name)
    (pre / "snapshots" / "snapshot_100000.pt").write_text("big")
    fine = root / "finetune" / "quadruped_walk" / "rnd" / "pt100000" / "seed0"
    fine.mkdir(parents=True)
    for name in ("result.json", "config.yaml", "train.csv", "eval.csv", "replay.npz"):
        (fine / name).write_text(name)
    todo = root / "finetune" / "quadruped_walk" / "rnd" / "pt100000" / "seed1"
    todo.mkdir(parents=True)
    (todo / "config.yaml").write_text("unfinished")


def _git_repo(path: Path, ignore: str = "") -> Path:
    path.mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(path)], check=True)
    (path / ".gitignore").write_text(ignore)
    return path


def test_collect_runs_copies_the_small_outputs_of_finished_runs_and_counts_them(tmp_path, capsys):
    collect = load_script("collect_runs")
    _runs(tmp_path / "root")
    dest = _git_repo(tmp_path / "repo") / "results" / "grid" / "runs"
    collect.main([str(tmp_path / "root"), str(dest), "--expect", "5"])
    copied = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert copied == [
        "COUNT.md",
        "finetune/quadruped_walk/rnd/pt100000/seed0/config.yaml",
        "finetune/quadruped_walk/rnd/pt100000/seed0/eval.csv",
        "finetune/quadruped_walk/rnd/pt100000/seed0/result.json",
        "finetune/quadruped_walk/rnd/pt100000/seed0/train.csv",
        "pretrain/quadruped/rnd/seed0/config.yaml",
        "pretrain/quadruped/rnd/seed0/summary.json",
        "pretrain/quadruped/rnd/seed0/train.csv",
    ]
    count = (dest / "COUNT.md").read_text()
    assert count.startswith("# Finished runs: 2 of 5") and "- `pretrain/`: 1" in count
    assert "collect_runs: 2 of 5 finished, 2 copied now" in capsys.readouterr().out
    collect.main([str(tmp_path / "root"), str(dest), "--expect", "5"])  # nothing new
    assert "2 of 5 finished, 0 copied now" in capsys.readouterr().out
    # A new machine without the pretraining run: the committed one still counts.
    shutil.rmtree(tmp_path / "root" / "pretrain")
    collect.main([str(tmp_path / "root"), str(dest), "--expect", "5"])
    assert "2 of 5 finished, 0 copied now" in capsys.readouterr().out
    count = (dest / "COUNT.md").read_text()
    assert count.startswith("# Finished runs: 2 of 5")
    assert "| pretrain/quadruped/rnd/seed0 |" in count


def test_collect_runs_refuses_a_destination_git_ignores(tmp_path):
    """Committing is the point: a destination under an ignored directory (a `runs/` pattern
    matches results/<grid>/runs too) is one line, not a silent loss."""
    collect = load_script("collect_runs")
    _runs(tmp_path / "root")
    dest = _git_repo(tmp_path / "repo", ignore="runs/\n") / "results" / "grid" / "runs"
    with pytest.raises(SystemExit, match=r"runs is ignored by git \(\.gitignore\)"):
        collect.main([str(tmp_path / "root"), str(dest)])


def _train_csv(path: Path, episodes: list[tuple[int, int, int]], repeat: int = 1) -> Path:
    """train.csv rows (episode, frame at its end, its length in frames), at action repeat
    `repeat` (steps = frames / repeat)."""
    lines = ["frame,step,episode,episode_length"]
    lines += [f"{frame},{frame // repeat},{ep},{length}" for ep, frame, length in episodes]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_collect_runs_checks_that_each_train_csv_is_one_continuous_run(tmp_path):
    """A resumed run's train.csv must read as if it never stopped: a resume that repeated or
    lost an episode is named (issue 13: check after each resume that the run went on where it
    was)."""
    check = load_script("collect_runs").continuity_problem
    whole = [(1, 1000, 1000), (2, 2000, 1000), (3, 2500, 500)]
    assert check(_train_csv(tmp_path / "a.csv", whole)) is None
    assert check(_train_csv(tmp_path / "r.csv", whole, repeat=2)) is None  # lengths in frames
    repeated = [(1, 1000, 1000), (2, 2000, 1000), (2, 2000, 1000), (3, 3000, 1000)]
    assert check(_train_csv(tmp_path / "b.csv", repeated)) == "row 3 is episode 2"
    lost_steps = [(1, 1000, 1000), (2, 3000, 1000)]
    found = check(_train_csv(tmp_path / "c.csv", lost_steps))
    assert found == "episode 2 ends at frame 3000, not 2000"
    assert check(tmp_path / "missing.csv") == "no train.csv"
    # And the committed runs of the efficiency grid pass it.
    runs = Path(__file__).parent.parent / "results" / "efficiency_quadruped" / "runs"
    for train in sorted(runs.rglob("train.csv")):
        assert check(train) is None, train


def test_collect_runs_sums_a_runs_training_time_over_its_resumes(tmp_path):
    """Each row's FPS covers the frames since the previous row, so 1000 frames at 20 FPS and
    500 at 10 FPS took 50 s + 50 s, whatever stops came between them."""
    hours = load_script("collect_runs").training_hours
    train = tmp_path / "train.csv"
    train.write_text("frame,episode,episode_length,fps\n1000,1,1000,20.0\n1500,2,500,10.0\n")
    assert hours(train) == pytest.approx(100 / 3600)
    # On a committed run that never stopped it is the run's own clock, evaluations included.
    runs = Path(__file__).parent.parent / "results" / "efficiency_quadruped" / "runs"
    fine = runs / "finetune" / "quadruped_walk" / "rnd" / "pt100000" / "seed0" / "train.csv"
    with fine.open(newline="") as f:
        total_time = float(list(csv.DictReader(f))[-1]["total_time"])
    assert hours(fine) * 3600 == pytest.approx(total_time, rel=1e-3)
    assert hours(_train_csv(tmp_path / "nofps.csv", [(1, 1000, 1000)])) is None
    assert hours(tmp_path / "missing.csv") is None


def _run_outputs(path: Path, loss: str = "0.25", fps: str = "40.0", score: float = 500.0) -> Path:
    path.mkdir(parents=True)
    (path / "train.csv").write_text(
        f"frame,fps,time/update_ms,train/critic_loss\n1000,{fps},3,{loss}\n"
    )
    (path / "eval.csv").write_text("frame,episode_reward\n0,12.5\n")
    (path / "result.json").write_text(f'{{"score": {score}}}')
    (path / "config.yaml").write_text(f"seed: 0\ntorch_threads: 1\nrun_dir: {path}\n")
    return path


def test_rerun_compares_a_rerun_cell_for_cell_apart_from_the_clock(tmp_path):
    """A rerun matches when every cell and the score are equal as written; the wall-clock
    columns and the run's own paths may differ, a setting or any other cell may not."""
    difference = load_script("rerun").difference
    committed = _run_outputs(tmp_path / "committed")
    assert difference(committed, _run_outputs(tmp_path / "same", fps="12.0")) is None
    found = difference(committed, _run_outputs(tmp_path / "loss", loss="0.2500001"))
    assert found == "train.csv row 1 (train/critic_loss): 0.2500001, committed 0.25"
    found = difference(committed, _run_outputs(tmp_path / "score", score=500.5))
    assert found == "score 500.5, committed 500.0"
    threads = _run_outputs(tmp_path / "threads")
    (threads / "config.yaml").write_text("seed: 0\ntorch_threads: 2\n")
    assert difference(committed, threads).startswith("config.yaml: torch_threads=2, committed 1")
    newer = _run_outputs(tmp_path / "newer")  # a setting added since, at its default
    (newer / "config.yaml").write_text("seed: 0\ntorch_threads: 1\ninit:\n  critic_heads: false\n")
    assert difference(committed, newer) is None
    (newer / "eval.csv").unlink()
    assert difference(committed, newer) == "the rerun wrote no eval.csv"


def test_a_rerun_with_a_measuring_setting_is_compared_without_it(tmp_path, capsys):
    """`--measure forgetting_own_retrieval=true`: the setting and the columns it adds are left
    out of the comparison (a committed run that had it at false still matches); any other added
    column, or a cell of a shared one, still differs; an unknown key is refused in one line."""
    rerun = load_script("rerun")
    committed = _run_outputs(tmp_path / "committed")
    (committed / "config.yaml").write_text("seed: 0\nforgetting_own_retrieval: false\n")
    measured = _run_outputs(tmp_path / "measured")
    (measured / "config.yaml").write_text("seed: 0\nforgetting_own_retrieval: true\n")
    (measured / "train.csv").write_text(
        "frame,fps,time/update_ms,train/critic_loss,forget/kl_own,forget/kl_refs\n"
        "1000,40.0,3,0.25,7.5,2.5\n"
    )
    measures = ("forgetting_own_retrieval",)
    assert rerun.difference(committed, measured, measures=measures) is None
    assert rerun.difference(committed, measured).startswith("config.yaml: forgetting_own")
    (committed / "config.yaml").write_text("seed: 0\n")
    assert rerun.difference(committed, measured) == (
        "train.csv row 1: columns ['forget/kl_own', 'forget/kl_refs'] in only one"
    )
    other = _run_outputs(tmp_path / "other")
    (other / "train.csv").write_text(
        "frame,fps,time/update_ms,train/critic_loss,forget/kl_own,train/new\n1000,40,3,0.25,1,2\n"
    )
    found = rerun.difference(committed, other, measures=measures)
    assert found == "train.csv row 1: columns ['train/new'] in only one"
    with pytest.raises(SystemExit, match=r"--measure 'stddev=1': one of forgetting_own_retrieval"):
        rerun.main(["g", str(committed), "x", "--root", str(tmp_path), "--measure", "stddev=1"])
    # A named run the measure does not fit is refused before anything runs (here: no SR).
    plain = "finetune/quadruped_walk/rnd/pt100000/seed0"
    (tmp_path / "runs" / plain).mkdir(parents=True)
    root = tmp_path / "rerun"
    args = ["efficiency_quadruped", str(tmp_path / "runs"), plain, "--root", str(root),
            "--measure", "forgetting_own_retrieval=true"]  # fmt: skip
    with pytest.raises(SystemExit, match=rf"{plain} has sr\.enabled=False, the measure needs"):
        rerun.main(args)
    assert not root.exists()


def test_a_prefix_rerun_is_compared_up_to_its_frame_only(tmp_path):
    """`--frames`: the committed rows after the prefix's frame and the score are not compared;
    a committed row within it that the prefix lacks, or a differing cell, is a difference."""
    difference = load_script("rerun").difference
    committed = _run_outputs(tmp_path / "committed")
    with (committed / "train.csv").open("a") as f:
        f.write("2000,40.0,3,0.125\n")
    prefix = _run_outputs(tmp_path / "prefix", score=1.0)  # rows up to frame 1000, no score
    (prefix / "result.json").unlink()
    assert difference(committed, prefix, frames=1500) is None
    assert difference(committed, prefix) == "train.csv: 1 rows, committed 2"
    assert difference(committed, prefix, frames=2000) == "train.csv: 1 rows, committed 2"
    changed = _run_outputs(tmp_path / "changed", loss="0.3")
    assert difference(committed, changed, frames=1500).startswith("train.csv row 1 (train/")


def test_snapshot_normaliser_update_keeps_the_rows_of_snapshots_not_on_this_machine(
    tmp_path, monkeypatch, capsys
):
    """A run whose snapshot is gone: an error without --update (nothing written); with it, its
    snapshot's figures from the earlier file and its result's read again (300 / 250), and the
    other runs' rows computed (intr_return over the mean of the policy's returns: 300 / 150)."""
    from selfref.errors import SnapshotNotFound

    mod = load_script("snapshot_normaliser")
    root = tmp_path / "root"
    for name, sr in (("rnd", False), ("rnd_sr", True)):
        run = root / name
        run.mkdir(parents=True)
        (run / "config.yaml").write_text(
            f"phase: finetune\nforgetting: true\nagent:\n  name: rnd\nsr:\n  enabled: "
            f"{str(sr).lower()}\ntask: quadruped_walk\nseed: 0\nsnapshot_ts: 100000\n"
        )
        forgetting = {"intr_return": 300.0, "pretrain_intr_return": 600.0, "intr_return_norm": 0.5}
        (run / "result.json").write_text(json.dumps({"run_name": name, "forgetting": forgetting}))

    def returns(cfg, episodes):
        if not cfg.sr.enabled:
            raise SnapshotNotFound("snapshot not found: ...", "/gone/snapshot_100000.pt")
        return [100.0, 200.0]

    monkeypatch.setattr(mod, "snapshot_intrinsic_returns", returns)
    out = tmp_path / "normaliser.csv"
    assert mod.main([str(root), "--out", str(out)]) == 1
    assert not out.exists()
    err = capsys.readouterr().err
    assert "/gone/snapshot_100000.pt is not on this machine; pass --update" in err
    header = ",".join(mod.FIELDS)
    out.write_text(f"{header}\n")  # no row to keep
    assert mod.main([str(root), "--out", str(out), "--update"]) == 1
    assert "--out has no row of it to keep" in capsys.readouterr().err
    # Written before the RND run finished: its snapshot's figures, none of its result's.
    earlier = "rnd,False,quadruped_walk,0,100000,,,,10,250.0,5.0,,,,"
    out.write_text(f"{header}\n{earlier}\n")
    assert mod.main([str(root), "--out", str(out), "--update"]) == 0
    rows = {r["sr"]: r for r in csv.DictReader(out.open())}
    now = "rnd,False,quadruped_walk,0,100000,,rnd,,10,250.0,5.0,600.0,300.0,0.5,1.2"
    assert ",".join(rows["False"].values()) == now  # its result's columns read again
    assert float(rows["True"]["snapshot_intr_return"]) == 150.0
    assert float(rows["True"]["intr_return_norm_snapshot"]) == 2.0
    printed = capsys.readouterr().out
    assert "kept from" in printed
    assert "rnd @ 100000: intr_return / snapshot normaliser 1.2" in printed
    assert "rnd + SR @ 100000: intr_return / snapshot normaliser 2 " in printed


#: The efficiency grid at a toy scale (docs/results.md's rehearsal): RND runs of 2000 frames.
TOY_GRID = [
    "pretrain.num_train_frames=2000",
    "pretrain.snapshots=[2000]",
    "finetune.snapshot_ts=2000",
    "finetune.num_train_frames=2000",
    "finetune.forgetting_step=500",
    "finetune.eval_every_frames=1000",
    "finetune.num_eval_episodes=1",
    "num_seed_frames=500",
    "ddpg.hidden_dim=32",
    "ddpg.batch_size=32",
    "replay.capacity=20000",
    "action_repeat=2",
    "tensorboard=false",
    "torch_threads=1",
]


@pytest.mark.slow  # four quadruped runs of 2000 frames (≈ 1 min)
def test_rerun_repeats_a_finetune_and_its_pretraining_and_finds_a_changed_cell(tmp_path, capsys):
    """The grid's commands, rerun under another root, write what was committed (seeded runs
    on CPU are deterministic); the snapshot comes from rerunning its pretraining; a committed
    cell that the rerun does not reproduce is named and fails the check."""
    from selfref import sweep

    fine = "finetune/quadruped_walk/rnd/pt2000/seed0"
    first = tmp_path / "first"
    plan = sweep.plan("efficiency_quadruped", [f"root_dir={first}", *TOY_GRID])
    wanted = {first / "efficiency_quadruped" / r for r in ("pretrain/quadruped/rnd/seed0", fine)}
    for run in plan.runs:
        if run.run_dir in wanted:
            assert sweep.run_process(run, tmp_path / f"{run.phase}.log") == 0
    committed = tmp_path / "committed"
    load_script("collect_runs").main([str(first / "efficiency_quadruped"), str(committed)])
    rerun = load_script("rerun").main
    args = ["efficiency_quadruped", str(committed), fine, "--root", str(tmp_path / "again")]
    forgot = [o for o in TOY_GRID if o != "ddpg.batch_size=32"]  # found before anything runs
    with pytest.raises(SystemExit, match=r"ran with ddpg\.batch_size=32, the rerun would"):
        rerun([*args, *forgot])
    assert not (tmp_path / "again" / "efficiency_quadruped").exists()
    rerun([*args, *TOY_GRID])
    out = capsys.readouterr().out
    assert "pretrain/quadruped/rnd/seed0: matches the committed run" in out
    assert f"{fine}: matches the committed run" in out
    # The finetune's first 1000 frames only (its pretraining in full, for the snapshot).
    prefix = ["efficiency_quadruped", str(committed), fine, "--root", str(tmp_path / "prefix")]
    rerun([*prefix, "--frames", "1000", *TOY_GRID])
    assert f"{fine}: matches the committed run up to frame 1,000" in capsys.readouterr().out
    run_dir = tmp_path / "prefix" / "efficiency_quadruped" / fine
    assert (run_dir / "checkpoint.pt").exists() and not (run_dir / "result.json").exists()
    train = committed / fine / "train.csv"
    lines = train.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[1].split(",")
    col = header.index("episode_reward")
    cells[col] = "0.5"
    train.write_text("\n".join([lines[0], ",".join(cells), *lines[2:]]) + "\n")
    with pytest.raises(SystemExit, match="1 run"):
        rerun([*args, *TOY_GRID])  # both finished already: compared as they are
    assert "train.csv row 1 (episode_reward): " in capsys.readouterr().out


# ------------------------------------------------------------------ efficiency_verdicts.py
#: URLB's expert returns on quadruped (its published table), so a score is a known fraction.
QUADRUPED_EXPERT = {
    "quadruped_walk": 866,
    "quadruped_run": 888,
    "quadruped_stand": 920,
    "quadruped_jump": 888,
}


def _verdict_arm(
    root: Path,
    agent: str,
    sr: bool,
    frames: int,
    fraction: Callable[[int], float],
    forgetting: Callable[[int], dict[str, float]] | None = None,
    probe_kl: float | None = None,
    run_name: str | None = None,
    seeds: range = range(3),
    tasks: tuple[str, ...] = tuple(QUADRUPED_EXPERT),
    hidden_dim: int = 256,
) -> None:
    """An arm's finetuning results (each task × seed), each scoring `fraction(seed)` of the
    task's expert return; with `forgetting(i)` (i = 0, 1, …, the run's index) its measures,
    and with `probe_kl` a train.csv of one acting episode with that KL up to the probe."""
    name = run_name or agent + ("_sr" if sr else "")
    i = 0
    for task in tasks:
        for seed in seeds:
            run = root / task / f"{name}-h{hidden_dim}" / f"pt{frames}" / f"seed{seed}"
            run.mkdir(parents=True)
            result = {"agent": agent, "run_name": name, "hidden_dim": hidden_dim, "sr": sr,
                      "sr_mode": "query" if sr else None, "task": task, "seed": seed,
                      "pretrain_frames": frames,
                      "score": fraction(seed) * QUADRUPED_EXPERT[task]}  # fmt: skip
            if forgetting is not None:
                result["forgetting"] = {**forgetting(i), "intr_return_step": 1000}
            if probe_kl is not None:
                (run / "config.yaml").write_text("num_seed_frames: 0\naction_repeat: 1\n")
                (run / "train.csv").write_text(
                    f"frame,step,episode,episode_length,forget/kl\n1000,1000,1,1000,{probe_kl}\n"
                )
            (run / "result.json").write_text(json.dumps(result))
            i += 1


def _verdict_grid(root: Path) -> None:
    """1a: RND 0.2/0.5/0.8 of expert by seed (IQM 0.5: the middle six of the twelve), RND + SR
    0.3/0.6/0.9 (0.6), overlapping; 1b: DDPG 0.4 and DDPG + SR 0.45 everywhere (degenerate,
    disjoint intervals). KL: RND 100…111, SR 90…101 (mean 105.5 vs 95.5, each SE √13/√12);
    normalised return 0.50…0.61 against 0.001 more; KL to the probe 50 against 60. Beside
    them, runs that belong to no arm: an SR ablation (k 5), a 50k-frame budget, hidden 1024."""
    rnd = {"kl_mean": 100.0, "intr_return_norm": 0.5}
    _verdict_arm(
        root,
        "rnd",
        False,
        100_000,
        lambda s: (0.2, 0.5, 0.8)[s],
        lambda i: {"kl_mean": 100.0 + i, "intr_return_norm": 0.5 + 0.01 * i},
        50.0,
    )
    _verdict_arm(
        root,
        "rnd",
        True,
        100_000,
        lambda s: (0.3, 0.6, 0.9)[s],
        lambda i: {"kl_mean": 90.0 + i, "intr_return_norm": 0.501 + 0.01 * i},
        60.0,
    )
    _verdict_arm(root, "ddpg", False, 0, lambda s: 0.4)
    _verdict_arm(root, "ddpg", True, 0, lambda s: 0.45)
    _verdict_arm(root, "rnd", True, 100_000, lambda s: 0.01, lambda i: rnd, 1e4, "rnd_sr-k5")
    _verdict_arm(root, "rnd", True, 50_000, lambda s: 0.01, lambda i: rnd, 1e4)
    _verdict_arm(root, "rnd", False, 100_000, lambda s: 0.01, lambda i: rnd, 1e4, hidden_dim=1024)
    _verdict_arm(root, "ddpg", True, 0, lambda s: 0.01, run_name="ddpg_sr-D10")  # fmt: skip


def _normaliser_csv(path: Path, extra: list[str] = ()) -> Path:
    """snapshot_normaliser.py's CSV: RND 0.6 and RND + SR 0.7 on every run, an ablation's rows
    (which must be left out) and `extra` rows."""
    rows = ["agent,sr,task,seed,pretrain_frames,sr_mode,run_name,hidden_dim,"
            "intr_return_norm_snapshot"]  # fmt: skip
    for task in QUADRUPED_EXPERT:
        for seed in range(3):
            rows.append(f"rnd,False,{task},{seed},100000,,rnd,256,0.6")
            rows.append(f"rnd,True,{task},{seed},100000,query,rnd_sr,256,0.7")
            rows.append(f"rnd,True,{task},{seed},100000,query,rnd_sr-k5,256,9.0")
            rows.append(f"rnd,True,{task},{seed},100000,query,rnd_sr,256,")  # unfinished: skipped
    path.write_text("\n".join([*rows, *extra]) + "\n")
    return path


def _claims(text: str) -> dict[str, list[str]]:
    """The claims table's cells by claim."""
    rows = [line.strip("| ").split(" | ") for line in text.splitlines() if line.startswith("| ")]
    return {r[0]: r for r in rows if r[0][:1] in "12"}


def test_efficiency_verdicts_apply_the_preregistered_rules(tmp_path, capsys):
    verdicts = load_script("efficiency_verdicts")
    _verdict_grid(tmp_path / "runs")
    normaliser = _normaliser_csv(tmp_path / "normaliser.csv")
    out = tmp_path / "verdicts.md"
    args = [str(tmp_path / "runs"), "--normaliser", str(normaliser), "--out", str(out)]
    assert verdicts.main([*args, "--reps", "200"]) == 0
    text = out.read_text()
    assert capsys.readouterr().out == text + "\n"  # printed as written
    claims = _claims(text)
    assert claims["1a"][2].startswith("0.500 [") and claims["1a"][3].startswith("0.600 [")
    assert claims["1a"][2].endswith("(12 runs)") and claims["1a"][3].endswith("(12 runs)")
    assert claims["1a"][5] == "inconclusive at 3 seeds"
    assert claims["1b"][2] == "0.400 [0.400, 0.400] (12 runs)"
    assert claims["1b"][3] == "0.450 [0.450, 0.450] (12 runs)"
    assert claims["1b"][5] == "not reproduced"  # SR wholly above
    assert "weak rule" in claims["1b"][4]
    se = math.sqrt(13) / math.sqrt(12)
    assert claims["2a"][2] == f"105.5 ± {se:.2g} (12 runs)"
    assert claims["2a"][3] == f"95.5 ± {se:.2g} (12 runs)"
    assert claims["2a"][4] == f"RND − RND + SR = 10; 2·SE = {2 * math.sqrt(2) * se:.3g}"
    assert claims["2a"][5] == "reproduced"
    assert claims["2a′"][2:4] == ["50 ± 0 (12 runs)", "60 ± 0 (12 runs)"]
    assert claims["2a′"][5] == "not reproduced"  # SR's KL higher, SE 0
    assert claims["2b"][4].startswith("RND + SR − RND = 0.001;")
    assert claims["2b"][5] == "inconclusive at 3 seeds"
    assert claims["2b′"][2].startswith("0.6 ± ") and claims["2b′"][3].startswith("0.7 ± ")
    assert claims["2b′"][2].endswith("(12 runs)") and claims["2b′"][3].endswith("(12 runs)")
    assert claims["2b′"][5] == "reproduced"
    assert "The secondary 2a′ (not reproduced) differs from its primary 2a (reproduced)" in text
    assert "The secondary 2b′ (reproduced) differs from its primary 2b (inconclusive" in text
    assert "0.83, lies inside our interval, 0.600 [" in text  # 0.3…0.9 of expert, all 12 runs
    # The per-task table: KL summed and per action dimension (÷ 12), next to the paper's.
    walk = next(line for line in text.splitlines() if line.startswith("| quadruped_walk"))
    assert walk == (
        "| quadruped_walk | 101.0 (8.4) [3] / 0.51 [3] | 18.9 / 0.46 "
        "| 91.0 (7.6) [3] / 0.51 [3] | 16.9 / 0.59 |"
    )


def test_efficiency_verdicts_leave_a_claim_pending_until_both_arms_have_every_run(tmp_path):
    verdicts = load_script("efficiency_verdicts")
    runs = tmp_path / "runs"
    _verdict_grid(runs)
    shutil.rmtree(runs / "quadruped_jump" / "rnd_sr-h256" / "pt100000" / "seed2")
    # DDPG + SR: 12 runs, but 3 tasks × 4 seeds (quadruped_jump missing).
    shutil.rmtree(runs / "quadruped_jump" / "ddpg_sr-h256")
    _verdict_arm(runs, "ddpg", True, 0, lambda s: 0.45, seeds=range(3, 4),
                 tasks=("quadruped_walk", "quadruped_run", "quadruped_stand"))  # fmt: skip
    out = tmp_path / "verdicts.md"
    normaliser = _normaliser_csv(tmp_path / "n.csv")
    args = [str(runs), "--normaliser", str(normaliser), "--out", str(out), "--reps", "50"]
    assert verdicts.main(args) == 0
    text = out.read_text()
    claims = _claims(text)
    # Seed 2 lacks a task, so the aggregate keeps seeds 0 and 1 (8 runs), as the report does.
    assert claims["1a"][5] == "pending (RND 12, RND + SR 8 of 12 runs)"
    assert claims["1b"][5] == "pending (DDPG 12, DDPG + SR 9 of 12 runs)"
    assert claims["2a"][5] == "pending (RND 12, RND + SR 11 of 12 runs)"
    assert claims["2b′"][5] == "reproduced"  # the CSV still has all 12 of each
    assert "differs from its primary" not in text  # one of each pair pending
    assert "lies outside our interval, 0.450 [" in text  # seeds 0, 1: 0.3 and 0.6
    assert "pending, not all of the arm's runs yet" in text
    for task in QUADRUPED_EXPERT:  # an arm with no runs at all
        shutil.rmtree(runs / task / "ddpg-h256")
    assert verdicts.main([str(runs), "--reps", "50", "--out", str(out)]) == 0
    text = out.read_text()
    assert _claims(text)["1b"][5] == "pending (DDPG 0, DDPG + SR 9 of 12 runs)"
    assert "2b′" not in text.split("Policy change per task")[0]  # no normaliser given


def test_efficiency_verdict_rules_at_their_boundaries():
    verdicts = load_script("efficiency_verdicts")
    iv, ms, full = verdicts.Interval, verdicts.MeanSE, verdicts.FULL
    rnd = iv(0.5, 0.4, 0.6, full)
    assert verdicts.verdict_1a(rnd, iv(0.7, 0.6, 0.8, full)) == verdicts.INCONCLUSIVE  # touching
    assert verdicts.verdict_1a(rnd, iv(0.7, 0.61, 0.8, full)) == verdicts.REPRODUCED
    assert verdicts.verdict_1a(rnd, iv(0.5, 0.45, 0.55, full)) == verdicts.NOT_REPRODUCED  # equal
    assert verdicts.verdict_1a(rnd, iv(0.1, 0.0, 0.2, full)) == verdicts.NOT_REPRODUCED  # lower
    assert verdicts.verdict_1b(rnd, iv(0.7, 0.6, 0.8, full)) == verdicts.REPRODUCED  # touching
    assert verdicts.verdict_1b(rnd, iv(0.7, 0.61, 0.8, full)) == verdicts.NOT_REPRODUCED
    assert verdicts.verdict_1b(rnd, iv(0.1, 0.0, 0.2, full)) == verdicts.REPRODUCED  # lower
    a, b = ms(0.0, 3.0, full), ms(0.0, 4.0, full)  # 2·√(9 + 16) = 10
    assert verdicts.verdict_difference(10.0, a, b) == (10.0, verdicts.INCONCLUSIVE)
    assert verdicts.verdict_difference(-10.0, a, b) == (10.0, verdicts.INCONCLUSIVE)
    assert verdicts.verdict_difference(10.01, a, b) == (10.0, verdicts.REPRODUCED)
    assert verdicts.verdict_difference(-10.01, a, b) == (10.0, verdicts.NOT_REPRODUCED)


def test_efficiency_verdicts_take_the_reports_own_intervals(tmp_path):
    """The IQM and its interval are the ones `selfref report` writes to aggregates.csv."""
    from selfref.report import build_report, write_report

    verdicts = load_script("efficiency_verdicts")
    _verdict_grid(tmp_path / "runs")
    write_report(build_report([tmp_path / "runs"], reps=100), tmp_path / "report")
    with (tmp_path / "report" / "aggregates.csv").open(newline="") as f:
        row = next(r for r in csv.DictReader(f) if r["scope"] == "quadruped"
                   and r["agent"] == "rnd" and r["sr"] == "True" and r["metric"] == "IQM"
                   and r["pretrain_frames"] == "100000" and "k5" not in r["method"])  # fmt: skip
    got = verdicts.iqm(build_report([tmp_path / "runs"], reps=100), "RND + SR")
    assert (got.estimate, got.low, got.high) == pytest.approx(
        (float(row["estimate"]), float(row["ci_low"]), float(row["ci_high"])), abs=1e-12
    )


def test_efficiency_verdicts_refuse_bad_input_in_one_line(tmp_path, capsys):
    verdicts = load_script("efficiency_verdicts")
    assert verdicts.main([str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nowhere" in err and "does not exist" in err and "\n" not in err
    _verdict_grid(tmp_path / "runs")
    assert verdicts.main([str(tmp_path / "runs"), "--normaliser", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--normaliser" in err and "x.csv" in err and "\n" not in err
    twice = _normaliser_csv(
        tmp_path / "n.csv", ["rnd,True,quadruped_run,1,100000,query,rnd_sr,256,0.1"]
    )
    assert verdicts.main([str(tmp_path / "runs"), "--normaliser", str(twice)]) == 2
    err = capsys.readouterr().err.strip()
    assert "two rows for RND + SR on quadruped_run seed 1" in err and "\n" not in err


# ------------------------------------------------------------------ efficiency_diagnostics.py
def test_efficiency_diagnostics_seed_share_is_the_seeds_part_of_the_spread():
    diagnostics = load_script("efficiency_diagnostics")
    # Task means removed: [[.5, .5], [-.5, -.5]], all of it the seed's.
    assert diagnostics.seed_effect(np.array([[1.0, 1.0], [0.0, 0.0]])) == pytest.approx(1.0)
    # [[.5, -.5], [-.5, .5]]: each seed's mean is 0, none of it the seed's.
    assert diagnostics.seed_effect(np.array([[1.0, 0.0], [0.0, 1.0]])) == pytest.approx(0.0)
    # [[1, 0], [-1, 0]] (task means 0): seed means ±0.5, 2·(0.25 + 0.25) of 2.
    assert diagnostics.seed_effect(np.array([[1.0, 0.0], [-1.0, 0.0]])) == pytest.approx(0.5)


def test_efficiency_diagnostics_tables_from_hand_built_runs(tmp_path, capsys):
    """RND scores 0.2/0.5/0.8 of expert by seed and its KL rises with the seed (so the seed
    explains everything and the correlation is 1); each run's train.csv: four seed-frame
    episodes (intrinsic return 10, 20, 30, 40, no KL), then episodes 5 and 6 (KL 100, 300;
    intrinsic return 500, 700). The normaliser: the pretrained policy's own return 50 + seed."""
    diagnostics = load_script("efficiency_diagnostics")
    runs = tmp_path / "runs"
    _verdict_arm(runs, "rnd", False, 100_000, lambda s: (0.2, 0.5, 0.8)[s],
                 lambda i: {"kl_mean": 100.0 + i % 3, "intr_return": 600.0 + i,
                            "intr_return_norm": (600.0 + i) / 900.0,
                            "pretrain_intr_return": 900.0})  # fmt: skip
    rows = ["frame,step,episode,episode_length,train/intr_return,forget/kl"]
    rows += [f"{e * 1000},{e * 1000},{e},1000,{10 * e}," for e in (1, 2, 3, 4)]
    rows += ["5000,5000,5,1000,500,100", "6000,6000,6,1000,700,300"]
    for csv_path in runs.glob("*/rnd-h256/pt100000/seed*"):
        (csv_path / "train.csv").write_text("\n".join(rows) + "\n")
    normaliser = tmp_path / "n.csv"
    lines = ["agent,sr,task,seed,pretrain_frames,sr_mode,run_name,hidden_dim,"
             "snapshot_intr_return,intr_return_norm_snapshot"]  # fmt: skip
    lines += [f"rnd,False,{t},{s},100000,,rnd,256,{50 + s},1.0"
              for t in QUADRUPED_EXPERT for s in range(3)]  # fmt: skip
    normaliser.write_text("\n".join(lines) + "\n")
    out = tmp_path / "d" / "diagnostics.md"
    assert diagnostics.main([str(runs), "--normaliser", str(normaliser), "--out", str(out)]) == 0
    text = out.read_text()
    assert capsys.readouterr().out == text + "\n"
    # The intrinsic return is 600 + i (i: task-major index), so r = corr(seed, 3·task + seed).
    i = np.arange(12)
    r = np.corrcoef(i % 3, i)[0, 1]
    assert f"| RND | 0.200 [4] | 0.500 [4] | 0.800 [4] | 1.00 | 1.00 [12] | {r:.2f} [12] |" in text
    kl, intr, refs = [line for line in text.splitlines() if line.startswith("| RND |")][1:4]
    assert kl == "| RND | – | 100 ± 0 [12] | 300 ± 0 [12] | – | – |"
    assert intr == "| RND | 25 ± 0 [12] | 500 ± 0 [12] | 700 ± 0 [12] | – | – |"
    se = np.std(np.arange(12.0), ddof=1) / math.sqrt(12)  # intr_return 600 … 611
    assert refs == f"| RND | 606 ± {se:.0f} [12] | 51 ± 1 [3] | 900 ± 0 [3] |"
    assert "| RND + SR | – | – | – | – | – | – |" in text  # no runs
    assert (out.parent / "diagnostics.png").stat().st_size > 10_000


def test_efficiency_diagnostics_seed_level_test_takes_one_draw_per_seed(monkeypatch):
    """RND's KL 100/110/120 by seed on every task: seed means 110 ± 10/√3; RND + SR's
    0.25 above 90/100/110 on one task only: 100.25 ± 10/√3, a difference of 9.75 against
    2·√(2·100/3) = 16.3 (within); at 50/60/70 it is 49.75 (beyond, as the paper claims: lower)."""
    diagnostics = load_script("efficiency_diagnostics")
    tasks = diagnostics.TASKS
    sr_base = {"value": 90.0}

    def values(results, normaliser, arm, key):
        if key != "kl_mean":
            return {}
        if arm == "RND":
            return {(t, s): 100.0 + 10 * s for t in tasks for s in range(3)}
        return {(t, s): sr_base["value"] + 10 * s + (1.0 if t == tasks[0] else 0.0)
                for t in tasks for s in range(3)}  # fmt: skip

    monkeypatch.setattr(diagnostics, "_claim_values", values)
    se = 10 / math.sqrt(3)
    rows = {r[0]: r for r in diagnostics.seed_level_rows([], None)}
    assert rows["2a"][1:] == [f"110 ± {se:.2g} [3]", f"100.2 ± {se:.2g} [3]",
                              f"9.75; 2·SE = {2 * math.sqrt(2) * se:.3g}", "within"]  # fmt: skip
    assert rows["2b"] == ["2b", "–", "–", "–", "–"]  # no values
    sr_base["value"] = 50.0
    rows = {r[0]: r for r in diagnostics.seed_level_rows([], None)}
    assert rows["2a"][3].startswith("49.8; ") and rows["2a"][4] == "beyond, as the paper"
    # A seed missing a task is left out of the seed means.
    assert diagnostics.seed_means({(t, 0): 1.0 for t in tasks} | {(tasks[0], 1): 5.0}) == [1.0]


def test_efficiency_diagnostics_split_the_sr_kl_of_measured_reruns(tmp_path):
    """--own-retrieval: per rerun that recorded forget/kl_own, each part's mean over episodes
    5–10 and over the later ones (KL 10·episode, own 1 more, refs 2 less); a run without the
    columns is skipped."""
    diagnostics = load_script("efficiency_diagnostics")
    run = tmp_path / "efficiency_quadruped" / "finetune" / "quadruped_walk" / "seed0"
    run.mkdir(parents=True)
    lines = ["frame,step,episode,forget/kl,forget/kl_own,forget/kl_refs"]
    lines += [f"{e}000,{e}000,{e},,," for e in range(1, 5)]  # the seed frames
    lines += [f"{e}000,{e}000,{e},{10 * e},{10 * e + 1},{10 * e - 2}" for e in range(5, 13)]
    (run / "train.csv").write_text("\n".join(lines) + "\n")
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "train.csv").write_text("frame,step,episode,forget/kl\n1000,1000,1,5\n")
    rows = diagnostics.own_retrieval_rows(tmp_path)
    # Episodes 5–10: mean 75; 11–12: 115.
    assert rows == [["efficiency_quadruped/finetune/quadruped_walk/seed0",
                     "75 / 115", "76 / 116", "73 / 113"]]  # fmt: skip


def _grid_runs(root: Path) -> dict[str, Any]:
    """The grid's kinds of run as `sweep.Run`s under `root`, keyed by a short name; the SR
    pretraining seed 0 has written its snapshot, seed 1's is not there yet (its run writes it)."""
    from selfref.sweep import Run

    snap = {
        s: root / f"pretrain/quadruped/rnd_sr/seed{s}/snapshots/snapshot_100000.pt" for s in (0, 1)
    }
    snap[0].parent.mkdir(parents=True)
    snap[0].write_text("x")

    def run(path: str, snapshot: Path | None = None, produces: tuple[Path, ...] = ()) -> Run:
        phase = path.split("/")[0]
        return Run("s", phase, (), root / path, root, snapshot=snapshot, produces=produces)

    return {
        "rnd_pre": run("pretrain/quadruped/rnd/seed0"),
        "sr_pre1": run("pretrain/quadruped/rnd_sr/seed1", produces=(snap[1],)),
        "sr_pre2": run("pretrain/quadruped/rnd_sr/seed2"),
        "sr_ft0": run("finetune/quadruped_walk/rnd_sr/pt100000/seed0", snapshot=snap[0]),
        "sr_ft1": run("finetune/quadruped_walk/rnd_sr/pt100000/seed1", snapshot=snap[1]),
        "rnd_ft": run("finetune/quadruped_walk/rnd/pt100000/seed0", snapshot=root / "gone.pt"),
        "ddpg_walk2": run("finetune/quadruped_walk/ddpg/pt0/seed2"),
        "ddpg_run2": run("finetune/quadruped_run/ddpg/pt0/seed2"),
        "ddpg_sr0": run("finetune/quadruped_walk/ddpg_sr/pt0/seed0"),
    }


def test_grid_queue_picks_by_kind_then_seed_and_waits_for_snapshots(tmp_path):
    q = load_script("grid_queue")
    runs = _grid_runs(tmp_path)
    todo = list(runs.values())
    producers = {os.path.abspath(p): r for r in todo if r.phase == "pretrain" for p in r.produces}
    kinds = {name: q.kind(r) for name, r in runs.items()}
    assert kinds == {
        "rnd_pre": None,
        "sr_pre1": "rndsr_pre",
        "sr_pre2": "rndsr_pre",
        "sr_ft0": "rndsr_ft",
        "sr_ft1": "rndsr_ft",
        "rnd_ft": None,
        "ddpg_walk2": "ddpg0k",
        "ddpg_run2": "ddpg0k",
        "ddpg_sr0": "ddpgsr0k",
    }

    def pick(order, running=(), failed=None, now=1000.0):
        run = q.pick(todo, producers, {runs[n].key for n in running}, order, failed or {}, now)
        return next(n for n, r in runs.items() if r is run) if run is not None else None

    # quadruped_run sorts before quadruped_walk at the same seed
    assert pick(["ddpg0k", "rndsr_pre"]) == "ddpg_run2"
    assert pick(["ddpg0k"], running=["ddpg_run2"]) == "ddpg_walk2"
    assert pick(["rndsr_pre"]) == "sr_pre1"
    # one pretraining at a time
    assert pick(["rndsr_pre", "ddpgsr0k"], running=["sr_pre1"]) == "ddpg_sr0"
    # seed 0's snapshot exists; seed 1's is neither there nor free of its producer
    assert pick(["rndsr_ft"]) == "sr_ft0"
    assert pick(["rndsr_ft"], running=["sr_ft0"]) is None
    # a failed run waits a minute before it is tried again
    failed = {runs["sr_ft0"].key: 990.0}
    assert pick(["rndsr_ft"], failed=failed) is None
    assert pick(["rndsr_ft"], failed=failed, now=1051.0) == "sr_ft0"


def test_grid_queue_refuses_an_unknown_kind_in_its_order_file(tmp_path):
    q = load_script("grid_queue")
    (tmp_path / "workers").write_text("1\n")
    assert q.read_control(tmp_path) == (False, 1, q.DEFAULT_ORDER)
    (tmp_path / "order").write_text("ddpg0k rnd_sr\n")
    with pytest.raises(ValueError, match="unknown kind 'rnd_sr'; valid: rndsr_pre"):
        q.read_control(tmp_path)
