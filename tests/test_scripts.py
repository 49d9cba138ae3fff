"""The repository scripts that handle committed results: scripts/collect_runs.py."""

from __future__ import annotations

import subprocess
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
    assert hours(_train_csv(tmp_path / "nofps.csv", [(1, 1000, 1000)])) is None
    assert hours(tmp_path / "missing.csv") is None
