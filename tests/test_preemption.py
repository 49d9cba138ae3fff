"""Stop signals (selfref.utils.StopRequest): a run signalled mid-episode finishes its step,
checkpoints the episode in progress, exits with 128 + the signal's number, and resumed by the
same command ends exactly where an uninterrupted run ends.

The in-process tests send a real signal to the test process itself, from inside a chosen env
step, so the moment is exact; the last test signals a real `selfref` process from outside."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import TINY, TINY_SR, compose_cfg
from fake_env import FakeEnv

from selfref.envs.wrapper import Env
from selfref.errors import Preempted, StoppedAsAsked
from selfref.train.workspace import Workspace
from selfref.utils import verified_torch_load

MAZE = "point_mass_maze"
TASK = "point_mass_maze_reach_top_left"


def _signal_at(
    monkeypatch, ws: Workspace, signum: int, step: int, env: str = "env", cls: type = Env
) -> Any:
    """Send `signum` to this process during the `step`-th step (counted from 1) of `ws.env`
    (or `ws.eval_env`), as a scheduler would while that step runs; `cls`: the env's class."""
    calls = 0
    original = cls.step

    def step_and_signal(self, action: np.ndarray):
        nonlocal calls
        if self is getattr(ws, env, None):
            calls += 1
            if calls == step:
                os.kill(os.getpid(), signum)
        return original(self, action)

    monkeypatch.setattr(cls, "step", step_and_signal)
    return original


def _run(config: str, root: Path, overrides: list[str], signum: int | None = None,
         step: int = 0, env: str = "env", monkeypatch=None,
         cls: type = Env) -> Workspace:  # fmt: skip
    cfg = compose_cfg(config, [f"root_dir={root}", *overrides])
    ws = Workspace(cfg, cfg.run_dir)
    if signum is None:
        ws.run()
        return ws
    original = _signal_at(monkeypatch, ws, signum, step, env, cls)
    with pytest.raises(Preempted) as info:
        ws.run()
    monkeypatch.setattr(cls, "step", original)  # the fake_env fixture's patch stays
    assert info.value.exit_code == 128 + signum
    message = str(info.value)
    assert f"stopped by {signal.Signals(signum).name}" in message, message
    assert f"checkpoint written to {Path(cfg.run_dir) / 'checkpoint.pt'}" in message
    assert not (Path(cfg.run_dir) / ws.done_file.name).exists()
    assert signal.getsignal(signum) is not ws.stop._handle  # the handlers were put back
    return ws


def _assert_same_tensors(a: dict, b: dict, where: str = "") -> None:
    assert a.keys() == b.keys(), where
    for key, value in a.items():
        if isinstance(value, dict):
            _assert_same_tensors(value, b[key], f"{where}{key}.")
        elif isinstance(value, torch.Tensor):
            assert torch.equal(value, b[key]), f"{where}{key} differs after the resume"


PRE = ["agent=rnd", f"domain={MAZE}", "num_train_frames=3000", "snapshots=[3000]",
       "agent.rep_dim=16", *TINY]  # fmt: skip


def test_sigterm_mid_episode_resumes_to_the_uninterrupted_snapshot(tmp_path, monkeypatch, fake_env):
    """On the fake environment (100-step episodes). That the real one's mid-episode state
    continues exactly is test_envs.py's check; the last test here stops a real process."""
    pre = [*PRE, "num_train_frames=600", "snapshots=[600]", "num_seed_frames=200"]
    ref = _run("pretrain", tmp_path / "ref", pre)
    # Step 450: halfway through the fifth episode, after the seed frames.
    stopped = _run("pretrain", tmp_path / "cut", pre, signal.SIGTERM, 450, monkeypatch=monkeypatch,
                   cls=FakeEnv)  # fmt: skip
    ckpt = verified_torch_load(stopped.run_dir / "checkpoint.pt", "", weights_only=False)
    assert ckpt["counters"]["global_step"] == 450 and ckpt["episode"]["steps"] == 50
    resumed = _run("pretrain", tmp_path / "cut", pre)
    snap = "snapshots/snapshot_600.pt"
    a = torch.load(ref.run_dir / snap, weights_only=True)
    b = torch.load(resumed.run_dir / snap, weights_only=True)
    _assert_same_tensors(a["state"], b["state"])
    assert a["intrinsic_return"] == b["intrinsic_return"]
    train_a = pd.read_csv(ref.run_dir / "train.csv")
    train_b = pd.read_csv(resumed.run_dir / "train.csv")
    assert train_b["frame"].tolist() == [100, 200, 300, 400, 500, 600]
    cols = ["episode_reward", "train/intr_return", "train/critic_loss", "train/actor_loss"]
    pd.testing.assert_frame_equal(train_a[cols], train_b[cols])


def test_stop_at_frame_is_the_full_runs_prefix_and_resumes_to_its_end(tmp_path, fake_env):
    """`stop_at_frame`: the run's first frames exactly (its schedules planned for the whole
    run), a checkpoint, exit status 0; the same command without it ends as the uninterrupted
    run does."""
    pre = [*PRE, "num_train_frames=600", "snapshots=[600]", "num_seed_frames=200"]
    ref = _run("pretrain", tmp_path / "ref", pre)
    cfg = compose_cfg("pretrain", [f"root_dir={tmp_path / 'cut'}", *pre, "stop_at_frame=450"])
    ws = Workspace(cfg, cfg.run_dir)
    with pytest.raises(StoppedAsAsked) as info:
        ws.run()
    assert info.value.exit_code == 0
    assert "stopped at frame 450 (stop_at_frame=450)" in str(info.value)
    ckpt = verified_torch_load(ws.run_dir / "checkpoint.pt", "", weights_only=False)
    assert ckpt["counters"]["global_step"] == 450 and ckpt["episode"]["steps"] == 50
    assert not (ws.run_dir / ws.done_file.name).exists()
    train_a = pd.read_csv(ref.run_dir / "train.csv")
    prefix = pd.read_csv(ws.run_dir / "train.csv")
    cols = ["frame", "episode_reward", "train/intr_return", "train/critic_loss"]
    pd.testing.assert_frame_equal(prefix[cols], train_a[cols].iloc[:4])
    resumed = _run("pretrain", tmp_path / "cut", pre)  # without stop_at_frame
    snap = "snapshots/snapshot_600.pt"
    a = torch.load(ref.run_dir / snap, weights_only=True)
    b = torch.load(resumed.run_dir / snap, weights_only=True)
    _assert_same_tensors(a["state"], b["state"])
    train_b = pd.read_csv(resumed.run_dir / "train.csv")
    pd.testing.assert_frame_equal(train_a[cols], train_b[cols])


@pytest.mark.slow
def test_sigusr2_mid_episode_with_self_reference(tmp_path, monkeypatch):
    """Self-Reference's episode in progress (its states, the query rollout) travels too."""
    overrides = [*PRE, "sr=on", *TINY_SR]  # 500-step episodes, 128-step PPO rollouts
    ref = _run("pretrain", tmp_path / "ref", overrides)
    _run("pretrain", tmp_path / "cut", overrides, signal.SIGUSR2, 700, monkeypatch=monkeypatch)
    resumed = _run("pretrain", tmp_path / "cut", overrides)
    snap = "snapshots/snapshot_3000.pt"
    a = torch.load(ref.run_dir / snap, weights_only=True)
    b = torch.load(resumed.run_dir / snap, weights_only=True)
    _assert_same_tensors(a["state"], b["state"])


def test_stop_at_an_evaluation_frame_evaluates_first_and_resumes_to_the_same_result(
    tmp_path, fake_env
):
    """A finetune with the forgetting probes stopped at frame 200, where an evaluation is due:
    the prefix has it (eval.csv's rows up to frame 200 are the uninterrupted run's), and the
    resumed run does not redo it and reports what the uninterrupted run reports."""
    tiny = [*TINY, "num_seed_frames=100"]
    pre = ["agent=diayn", f"domain={MAZE}", "num_train_frames=300", "snapshots=[300]", *tiny]
    fin = ["agent=diayn", f"task={TASK}", "num_train_frames=400", "snapshot_ts=300",
           "eval_every_frames=200", "num_eval_episodes=2", "forgetting=true",
           "forgetting_step=100", *tiny]  # fmt: skip
    for root in ("ref", "cut"):
        _run("pretrain", tmp_path / root, pre)
    ref = _run("finetune", tmp_path / "ref", fin)
    cfg = compose_cfg("finetune", [f"root_dir={tmp_path / 'cut'}", *fin, "stop_at_frame=200"])
    ws = Workspace(cfg, cfg.run_dir)
    with pytest.raises(StoppedAsAsked):
        ws.run()
    eval_a = pd.read_csv(ref.run_dir / "eval.csv")
    prefix = pd.read_csv(ws.run_dir / "eval.csv")
    assert prefix["frame"].tolist() == [0, 200]
    pd.testing.assert_frame_equal(prefix[["frame", "episode_reward"]],
                                  eval_a[["frame", "episode_reward"]].iloc[:2])  # fmt: skip
    resumed = _run("finetune", tmp_path / "cut", fin)
    a = json.loads((ref.run_dir / "result.json").read_text())
    b = json.loads((resumed.run_dir / "result.json").read_text())
    a.pop("snapshot"), b.pop("snapshot")
    assert a == b  # score, evaluation returns, KL and intrinsic return
    assert pd.read_csv(resumed.run_dir / "eval.csv")["frame"].tolist() == [0, 200, 400]


def test_sigint_during_an_evaluation_redoes_it_and_ends_with_the_same_result(
    tmp_path, monkeypatch, fake_env
):
    """Finetuning with the forgetting probes; SIGINT arrives in the evaluation at frame 200:
    it is rolled back and redone on resume, and everything the run reports is unchanged."""
    tiny = [*TINY, "num_seed_frames=100"]
    pre = ["agent=diayn", f"domain={MAZE}", "num_train_frames=300", "snapshots=[300]", *tiny]
    fin = ["agent=diayn", f"task={TASK}", "num_train_frames=400", "snapshot_ts=300",
           "eval_every_frames=200", "num_eval_episodes=2", "forgetting=true",
           "forgetting_step=100", "keep_checkpoint=true", *tiny]  # fmt: skip
    for root in ("ref", "cut"):
        _run("pretrain", tmp_path / root, pre)
    ref = _run("finetune", tmp_path / "ref", fin)
    # Evaluations of two 100-step episodes at frames 0 and 200: signal in the first episode
    # of the second; the evaluation stops before its next episode.
    _run("finetune", tmp_path / "cut", fin, signal.SIGINT, 200 + 30, "eval_env", monkeypatch,
         FakeEnv)  # fmt: skip
    ckpt = verified_torch_load(
        Path(ref.run_dir.as_posix().replace("/ref/", "/cut/")) / "checkpoint.pt",
        "",
        weights_only=False,
    )
    assert ckpt["counters"]["global_step"] == 200 and ckpt["next_eval_frame"] == 200
    resumed = _run("finetune", tmp_path / "cut", fin)
    a = json.loads((ref.run_dir / "result.json").read_text())
    b = json.loads((resumed.run_dir / "result.json").read_text())
    for key in ("snapshot",):
        a.pop(key), b.pop(key)
    assert a == b  # score, evaluation returns, KL and intrinsic return
    eval_b = pd.read_csv(resumed.run_dir / "eval.csv")
    assert eval_b["frame"].tolist() == [0, 200, 400]
    ca = verified_torch_load(ref.run_dir / "checkpoint.pt", "", weights_only=False)
    cb = verified_torch_load(resumed.run_dir / "checkpoint.pt", "", weights_only=False)
    _assert_same_tensors(ca["agent"]["actor"], cb["agent"]["actor"])
    _assert_same_tensors(ca["agent"]["critic"], cb["agent"]["critic"])


@pytest.mark.slow  # a real process and signal (~20 s); the in-process SIGTERM/SIGINT tests stay
def test_a_real_process_stops_with_one_line_and_resumes(tmp_path):
    args = [sys.executable, "-m", "selfref", *("pretrain", *PRE), "num_train_frames=3000",
            "snapshots=[3000]", f"root_dir={tmp_path}"]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)  # fmt: skip
    assert proc.stdout is not None
    for line in proc.stdout:  # the first episode's row: training is under way
        if "frame 1,000/" in line:
            break
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("selfref: [pretrain point_mass_maze rnd s0] stopped by SIGTERM at frame")
    assert "run the same command again to resume from it" in last and "Traceback" not in err
    again = subprocess.run(args, capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "resuming from" in again.stdout
    assert (tmp_path / "pretrain" / MAZE / "rnd" / "seed0" / "summary.json").exists()
