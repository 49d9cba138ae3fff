"""Log files read as one uninterrupted run after a resume."""

from __future__ import annotations

import pandas as pd

from selfref.train.logger import Logger


def test_resume_drops_rows_from_the_killed_part(tmp_path):
    log = Logger(tmp_path, total_frames=5000, tag="t", tb=False)
    for frame in (1000, 2000, 3000):
        log.log("train", frame, {"episode_reward": frame / 1000})
    for frame in (0, 2000, 3000):  # the eval at 2000 came after the checkpoint at 2000
        log.log("eval", frame, {"episode_reward": 1.0})
    log.add_metrics({"train/critic_loss": 2.0})
    log.add_metrics({"train/critic_loss": 4.0})
    log.log("train", 4000, {"episode_reward": 4.0})
    # Checkpoint at frame 2000 whose next evaluation was due at frame 2000.
    Logger(tmp_path, total_frames=5000, tag="t", resume_frame=2000, next_eval_frame=2000, tb=False)
    assert pd.read_csv(tmp_path / "train.csv")["frame"].tolist() == [1000, 2000]
    assert pd.read_csv(tmp_path / "eval.csv")["frame"].tolist() == [0]


def test_meters_average_between_rows_and_header_grows(tmp_path):
    log = Logger(tmp_path, total_frames=10, tag="t", tb=False)
    log.log("train", 1, {"episode_reward": 0.0})
    log.add_metrics({"train/critic_loss": 2.0})
    log.add_metrics({"train/critic_loss": 4.0})
    log.log("train", 2, {"episode_reward": 1.0})
    df = pd.read_csv(tmp_path / "train.csv")
    assert df["train/critic_loss"].isna().tolist() == [True, False]
    assert df["train/critic_loss"].iloc[1] == 3.0
