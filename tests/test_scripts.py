"""The repository scripts that handle committed results: scripts/collect_runs.py, rerun.py,
efficiency_verdicts.py."""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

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
) -> None:
    """An arm's 12 finetuning results (4 tasks × seeds 0–2), each scoring `fraction(seed)` of
    the task's expert return; with `forgetting(i)` (i = 0…11, the run's index) its measures,
    and with `probe_kl` a train.csv of one acting episode with that KL up to the probe."""
    i = 0
    for task in QUADRUPED_EXPERT:
        for seed in range(3):
            run = root / task / f"{agent}{'_sr' if sr else ''}" / f"pt{frames}" / f"seed{seed}"
            run.mkdir(parents=True)
            result = {"agent": agent, "sr": sr, "sr_mode": "query" if sr else None,
                      "task": task, "seed": seed, "pretrain_frames": frames,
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
    normalised return 0.50…0.61 against 0.001 more; KL to the probe 50 against 60."""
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
    _verdict_arm(root, "ddpg", True, 0, lambda s: 0.45)  # fmt: skip


def test_efficiency_verdicts_apply_the_preregistered_rules(tmp_path, capsys):
    verdicts = load_script("efficiency_verdicts")
    _verdict_grid(tmp_path / "runs")
    normaliser = tmp_path / "normaliser.csv"
    rows = ["agent,sr,pretrain_frames,intr_return_norm_snapshot"]
    rows += ["rnd,False,100000,0.6"] * 12 + ["rnd,True,100000,0.7"] * 12
    normaliser.write_text("\n".join(rows) + "\n")
    out = tmp_path / "verdicts.md"
    args = [str(tmp_path / "runs"), "--normaliser", str(normaliser), "--out", str(out)]
    assert verdicts.main([*args, "--reps", "200"]) == 0
    text = out.read_text()
    assert capsys.readouterr().out == text + "\n"  # printed as written
    claims = {line.split(" | ")[0][2:]: line.split(" | ") for line in text.splitlines()
              if line.startswith("| 1") or line.startswith("| 2")}  # fmt: skip
    assert claims["1a"][2].startswith("0.500 [") and claims["1a"][3].startswith("0.600 [")
    assert claims["1a"][-1].rstrip(" |") == "inconclusive at 3 seeds"
    assert claims["1b"][2].startswith("0.400 [0.400, 0.400] (12 runs)")
    assert claims["1b"][-1].rstrip(" |") == "not reproduced"  # SR wholly above
    se = math.sqrt(13) / math.sqrt(12)
    assert claims["2a"][2].startswith(f"105.5 ± {se:.2g}")
    assert f"= 10; 2·SE = {2 * math.sqrt(2) * se:.3g}" in claims["2a"][4]
    assert claims["2a"][-1].rstrip(" |") == "reproduced"
    assert claims["2a′"][-1].rstrip(" |") == "not reproduced"  # SR's KL higher, SE 0
    assert claims["2b"][-1].rstrip(" |") == "inconclusive at 3 seeds"
    assert claims["2b′"][-1].rstrip(" |") == "reproduced"
    assert "The secondary 2a′ (not reproduced) differs from its primary 2a (reproduced)" in text
    assert "The secondary 2b′ (reproduced) differs from its primary 2b (inconclusive" in text
    assert "0.83, lies inside our interval" in text  # 0.3…0.9 of expert
    # The per-task table: KL summed and per action dimension (÷ 12), next to the paper's.
    walk = next(line for line in text.splitlines() if line.startswith("| quadruped_walk"))
    assert "| 101.0 (8.4) / 0.51 [3] | 18.9 / 0.46 | 91.0 (7.6) / 0.51 [3] | 16.9 / 0.59 |" in walk


def test_efficiency_verdicts_leave_a_claim_pending_until_both_arms_have_12_runs(tmp_path):
    verdicts = load_script("efficiency_verdicts")
    _verdict_grid(tmp_path / "runs")
    shutil.rmtree(tmp_path / "runs" / "quadruped_jump" / "rnd_sr" / "pt100000" / "seed2")
    out = tmp_path / "verdicts.md"
    assert verdicts.main([str(tmp_path / "runs"), "--out", str(out), "--reps", "50"]) == 0
    text = out.read_text()
    # Seed 2 lacks a task, so the aggregate keeps seeds 0 and 1 (8 runs), as the report does.
    assert "pending (RND 12, RND + SR 8 of 12 runs)" in text.split("| 1a |")[1].split("\n")[0]
    assert "pending (RND 12, RND + SR 11 of 12 runs)" in text.split("| 2a |")[1].split("\n")[0]
    assert "| 1b |" in text and "not reproduced" in text.split("| 1b |")[1].split("\n")[0]
    assert "2b′" not in text.split("Policy change per task")[0]  # no normaliser given


def test_efficiency_verdict_rules_at_their_boundaries():
    verdicts = load_script("efficiency_verdicts")
    iv, ms = verdicts.Interval, verdicts.MeanSE
    rnd = iv(0.5, 0.4, 0.6, 12)
    assert verdicts.verdict_1a(rnd, iv(0.7, 0.6, 0.8, 12)) == verdicts.INCONCLUSIVE  # touching
    assert verdicts.verdict_1a(rnd, iv(0.7, 0.61, 0.8, 12)) == verdicts.REPRODUCED
    assert verdicts.verdict_1a(rnd, iv(0.5, 0.45, 0.55, 12)) == verdicts.NOT_REPRODUCED  # equal
    assert verdicts.verdict_1b(rnd, iv(0.7, 0.6, 0.8, 12)) == verdicts.REPRODUCED  # touching
    assert verdicts.verdict_1b(rnd, iv(0.7, 0.61, 0.8, 12)) == verdicts.NOT_REPRODUCED
    assert verdicts.verdict_1b(rnd, iv(0.1, 0.0, 0.2, 12)) == verdicts.REPRODUCED  # lower
    a, b = ms(0.0, 3.0, 12), ms(0.0, 4.0, 12)  # 2·√(9 + 16) = 10
    assert verdicts.verdict_difference(10.0, a, b) == (10.0, verdicts.INCONCLUSIVE)
    assert verdicts.verdict_difference(10.01, a, b) == (10.0, verdicts.REPRODUCED)
    assert verdicts.verdict_difference(-10.01, a, b) == (10.0, verdicts.NOT_REPRODUCED)


def test_efficiency_verdicts_refuse_a_missing_input_in_one_line(tmp_path, capsys):
    verdicts = load_script("efficiency_verdicts")
    assert verdicts.main([str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nowhere" in err and "does not exist" in err and "\n" not in err
    _verdict_grid(tmp_path / "runs")
    assert verdicts.main([str(tmp_path / "runs"), "--normaliser", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--normaliser" in err and "x.csv" in err and "\n" not in err
