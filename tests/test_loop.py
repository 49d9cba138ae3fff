"""The training loop's hook points (selfref.train.hooks), on the fake environment: which point
is called when, with which step, and what becomes of what a hook measures."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from conftest import TINY, compose_cfg
from fake_env import FakeEnv

from selfref.errors import NonFiniteError
from selfref.train.hooks import Episode, Hook
from selfref.train.workspace import Workspace

FRAMES, LENGTH = 300, 100  # three fake episodes


class Recorder(Hook):
    """Writes down every call: (point, step, the episode's steps so far)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int | None, int]] = []

    def start(self, step: int) -> None:
        self.calls.append(("start", step, -1))

    def episode_start(self, ep: Episode) -> None:
        self.calls.append(("episode_start", None, ep.steps))

    def before_act(self, ep: Episode, step: int) -> dict[str, float]:
        self.calls.append(("before_act", step, ep.steps))
        return {}

    def after_step(self, ep, action, next_step, step) -> dict[str, float]:
        assert next_step.reward == next_step.reward  # a TimeStep, after the env step
        self.calls.append(("after_step", step, ep.steps))
        return {}

    def final_state(self, ep: Episode) -> dict[str, float]:
        assert ep.time_step.last()
        self.calls.append(("final_state", None, ep.steps))
        return {}

    def episode_end(self, ep: Episode, step: int) -> dict[str, float]:
        self.calls.append(("episode_end", step, ep.steps))
        return {}

    def before_eval_act(self, ep: Episode) -> None:
        self.calls.append(("before_eval_act", None, -1))


def workspace(tmp_path, hooks, phase="pretrain", **extra) -> Workspace:
    overrides = [*TINY, "num_seed_frames=100", f"num_train_frames={FRAMES}", f"root_dir={tmp_path}"]
    if phase == "pretrain":
        overrides += ["agent=rnd", "agent.rep_dim=16", "domain=point_mass_maze", "snapshots=[]"]
    else:
        overrides += ["agent=ddpg", "task=point_mass_maze_reach_top_left", "num_eval_episodes=2"]
    overrides += [f"{k}={v}" for k, v in extra.items()]
    cfg = compose_cfg(phase, overrides)
    return Workspace(cfg, cfg.run_dir, hooks=hooks)


def test_each_point_is_called_once_per_step_or_episode_in_the_documented_order(tmp_path, fake_env):
    rec = Recorder()
    workspace(tmp_path, [rec]).run()
    expected: list[tuple[str, int | None, int]] = [("start", 0, -1)]
    for episode in range(FRAMES // LENGTH):
        expected.append(("episode_start", None, 0))
        for t in range(LENGTH):
            step = episode * LENGTH + t
            expected += [("before_act", step, t), ("after_step", step + 1, t)]
        end = (episode + 1) * LENGTH
        expected += [("final_state", None, LENGTH), ("episode_end", end, LENGTH)]
    # The loop resets after the last episode too (a new episode starts: it never runs).
    expected.append(("episode_start", None, 0))
    assert rec.calls == expected


def test_evaluation_calls_only_before_eval_act(tmp_path, fake_env):
    rec = Recorder()
    workspace(tmp_path, [rec], phase="finetune", eval_every_frames=FRAMES).run()
    evals = [i for i, c in enumerate(rec.calls) if c[0] == "before_eval_act"]
    # Evaluations at frame 0 and at the end, two episodes each.
    assert len(evals) == 2 * 2 * LENGTH
    assert rec.calls[evals[0] - 1] == ("episode_start", None, 0)  # between episodes
    assert rec.calls[evals[-1] + 1 :] == []  # the final one, after the loop


class Measures(Hook):
    def __init__(self, bad_at: int | None = None) -> None:
        self.bad_at = bad_at

    def after_step(self, ep, action, next_step, step) -> dict[str, float]:
        return {"custom/step": math.nan if step == self.bad_at else float(step)}


def test_what_a_hook_measures_is_averaged_into_each_episodes_row(tmp_path, fake_env):
    ws = workspace(tmp_path, [Measures()])
    ws.run()
    train = pd.read_csv(ws.run_dir / "train.csv")
    # Episode e logs the mean of steps e·100+1 … e·100+100.
    assert train["custom/step"].tolist() == [50.5, 150.5, 250.5]


def test_a_non_finite_hook_measure_stops_the_run_naming_it(tmp_path, fake_env):
    with pytest.raises(NonFiniteError, match=r"non-finite custom/step \(nan\) at frame 150"):
        workspace(tmp_path, [Measures(bad_at=150)]).run()


def test_fake_env_runs_are_seeded(tmp_path, fake_env):
    a = workspace(tmp_path / "a", [])
    a.run()
    b = workspace(tmp_path / "b", [])
    b.run()
    ta, tb = (pd.read_csv(w.run_dir / "train.csv") for w in (a, b))
    cols = [c for c in ta.columns if c not in ("fps", "total_time") and not c.startswith("time/")]
    pd.testing.assert_frame_equal(ta[cols], tb[cols])
    assert "intr/rnd_loss" in cols  # updates ran (after the 100 seed frames)


def test_fake_env_episodes_follow_the_seed():
    a, b, c = FakeEnv("t", 1), FakeEnv("t", 1), FakeEnv("t", 2)
    assert np.array_equal(a.reset().observation, b.reset().observation)
    assert not np.array_equal(a.reset().observation, c.reset().observation)
