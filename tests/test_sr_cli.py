"""Self-Reference through the training loop and the CLI: pretrain → finetune with `sr=on` for
every method (and DDPG from scratch), run-directory names, snapshot checks, config errors on the
command line, and bit-identical resume of an SR run."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import TINY, TINY_SR, compose_cfg, run_cli
from helpers import kill_after_checkpoint_and_resume

from selfref.agents import METHODS
from selfref.errors import ConfigError
from selfref.train.checkpoint import snapshot_path
from selfref.train.workspace import Workspace

MAZE = "point_mass_maze"
TASK = "point_mass_maze_reach_top_left"
SR = ["sr=on", *TINY_SR]
PRE = ["domain=" + MAZE, "num_train_frames=2000", "snapshots=[1000]"]
FIN = [
    f"task={TASK}",
    "num_train_frames=2000",
    "snapshot_ts=1000",
    "eval_every_frames=1000",
    "num_eval_episodes=1",
]
#: The run-name suffix these settings give: the mode, then every changed setting in field order.
TAG = "_sr-window600-ref_dim16-heads2-ppo.num_steps128-ppo.num_minibatches4-ppo.update_epochs2"
NOISY = ("fps", "total_time")  # wall-clock columns of train.csv


def timing_free(df: pd.DataFrame) -> pd.DataFrame:
    cols = [
        c
        for c in df.columns
        if c not in NOISY and not c.startswith("time/") and c != "sr/retrieval_ms"
    ]
    return df[cols]


def check_pretrain_outputs(run: Path, name: str) -> None:
    assert run.parent.name == f"{name}{TAG}"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["sr"] is True and summary["sr_mode"] == "query"
    snap = torch.load(run / "snapshots/snapshot_1000.pt", weights_only=True)
    assert snap["sr"]["enabled"] is True and snap["sr"]["window"] == 600
    assert snap["state"]["sr"]["memory"]["total"] == 501  # one finished episode of 500 steps
    train = pd.read_csv(run / "train.csv")
    # Episode 0 queries with the module, episode 1 with the state: half of the episodes.
    assert train["sr/query_episode_frac"].tolist() == [1.0, 0.5]
    assert train["sr/memory_size"].tolist() == [501.0, 600.0]  # the window is full
    assert "sr/ppo_lr" in train.columns and "sr/query_identity_loss" in train.columns


def check_finetune_outputs(run: Path, name: str, pretrained: bool) -> dict:
    assert run.parent.parent.name == f"{name}{TAG}"
    result = json.loads((run / "result.json").read_text())
    assert result["sr"] is True and result["sr_mode"] == "query"
    assert math.isfinite(result["score"]) and result["finetune_frames"] == 2000
    assert result["pretrain_frames"] == (1000 if pretrained else 0)
    train = pd.read_csv(run / "train.csv")
    assert train["sr/query_episode_frac"].tolist() == [1.0, 1.0]  # finetuning: every episode
    # From a snapshot the memory starts with its 501 states; from scratch it starts empty.
    assert train["sr/memory_size"].tolist() == [600.0 if pretrained else 501.0, 600.0]
    assert pd.read_csv(run / "eval.csv")["frame"].tolist() == [0, 1000, 2000]
    return result


# ------------------------------------------------------------------- 13. smoke runs in-process
#: The same checks on the fake environment (tests/fake_env.py): at action_repeat=2 an episode is
#: 50 steps, 51 states in the memory; a 60-state window fills in the second episode and a
#: 32-step rollout mid-episode.
FAKE_SR = [o for o in SR if not o.startswith(("sr.window=", "sr.ppo.num_steps="))] + [
    "sr.window=60",
    "sr.ppo.num_steps=32",
]
FAKE_TAG = TAG.replace("window600", "window60").replace("num_steps128", "num_steps32")


@pytest.mark.parametrize("name", ["ddpg", *sorted(n for n in METHODS if n != "rnd")])
def test_pretrain_then_finetune_with_sr(name, tmp_path, fake_env):
    """Every method (rnd: through the real CLI and env below) and DDPG from scratch, in-process
    on the fake environment: 4 pretraining episodes (snapshot after 2), 2 finetuning ones."""
    common = [f"agent={name}", f"root_dir={tmp_path}", *TINY, *FAKE_SR, "num_seed_frames=100"]
    if name != "ddpg":
        pre = compose_cfg(
            "pretrain", [f"domain={MAZE}", "num_train_frames=400", "snapshots=[200]", *common]
        )
        Workspace(pre, pre.run_dir).run()
        run = Path(pre.run_dir)
        assert run.parent.name == f"{name}{FAKE_TAG}"
        snap = torch.load(run / "snapshots/snapshot_200.pt", weights_only=True)
        assert snap["sr"]["enabled"] is True and snap["sr"]["window"] == 60
        assert snap["state"]["sr"]["memory"]["total"] == 2 * 51  # two finished episodes
        train = pd.read_csv(run / "train.csv")
        # Episodes 0 and 2 query with the module, 1 and 3 with the state.
        assert train["sr/query_episode_frac"].tolist() == [1.0, 1 / 2, 2 / 3, 2 / 4]
        assert train["sr/memory_size"].tolist() == [51.0, 60.0, 60.0, 60.0]
        assert "sr/ppo_lr" in train.columns and "sr/query_identity_loss" in train.columns
    fin = compose_cfg(
        "finetune",
        [
            f"task={TASK}",
            "num_train_frames=200",
            "snapshot_ts=200",
            "eval_every_frames=100",
            "num_eval_episodes=1",
            *common,
        ],
    )
    result = Workspace(fin, fin.run_dir).run()
    run = Path(fin.run_dir)
    assert run.parent.parent.name == f"{name}{FAKE_TAG}"
    assert result["sr"] is True and result["sr_mode"] == "query"
    assert math.isfinite(result["score"]) and result["finetune_frames"] == 200
    assert result["pretrain_frames"] == (200 if name != "ddpg" else 0)
    train = pd.read_csv(run / "train.csv")
    assert train["sr/query_episode_frac"].tolist() == [1.0, 1.0]  # finetuning: every episode
    # From a snapshot the memory starts with its 102 states (60 searchable); from scratch empty.
    assert train["sr/memory_size"].tolist() == [60.0 if name != "ddpg" else 51.0, 60.0]
    assert pd.read_csv(run / "eval.csv")["frame"].tolist() == [0, 100, 200]


@pytest.mark.slow
def test_cli_pretrain_then_finetune_with_sr(tmp_path):
    """rnd with SR through the real CLI and environment."""
    root = f"root_dir={tmp_path}"
    out = run_cli("pretrain", "agent=rnd", *PRE, root, *TINY, *SR)
    assert out.returncode == 0, out.stderr
    run = tmp_path / "pretrain" / MAZE / f"rnd{TAG}" / "seed0"
    check_pretrain_outputs(run, "rnd")
    out = run_cli("finetune", "agent=rnd", *FIN, root, *TINY, *SR)
    assert out.returncode == 0, out.stderr
    result = check_finetune_outputs(
        tmp_path / "finetune" / TASK / f"rnd{TAG}" / "pt1000" / "seed0", "rnd", pretrained=True
    )
    sr_snap = snapshot_path(tmp_path / "pretrain", MAZE, f"rnd{TAG}", 0, 1000)
    assert result["snapshot"] == str(sr_snap)


def test_snapshot_mismatches_are_refused(tmp_path, fake_env):
    """Snapshots pretrained in-process on the fake environment (point_mass_maze's shapes), with
    and without SR; the refusals come before any environment is built."""
    fake = ["num_seed_frames=100", "num_train_frames=200", "snapshots=[200]", "agent.rep_dim=16"]
    fin = [*FIN, "snapshot_ts=200"]
    root = f"root_dir={tmp_path}"
    pre = compose_cfg("pretrain", ["agent=rnd", f"domain={MAZE}", root, *TINY, *FAKE_SR, *fake])
    Workspace(pre, pre.run_dir).run()
    sr_snap = snapshot_path(tmp_path / "pretrain", MAZE, f"rnd{FAKE_TAG}", 0, 200)
    assert sr_snap.is_file()

    # Finetune-only settings name the finetuning run but start from the same snapshot.
    for override in (
        "sr.freeze_critic_aggregator=false",
        "sr.requery=true",
        "sr.reuse_critic_reference=true",
    ):
        cfg = compose_cfg("finetune", ["agent=rnd", *fin, root, *TINY, *FAKE_SR, override])
        ws = Workspace(cfg, cfg.run_dir)
        assert ws.snapshot_file == sr_snap, override
        assert ws.run_name != f"rnd{FAKE_TAG}"
        assert Path(cfg.run_dir).parent.parent.name == ws.run_name

    # An sr=off snapshot cannot start an sr=on finetune: one line from the real CLI.
    off_root = tmp_path / "off"
    pre = compose_cfg(
        "pretrain",
        ["agent=rnd", f"domain={MAZE}", f"root_dir={off_root}", "action_repeat=2", *TINY, *fake],
    )
    Workspace(pre, pre.run_dir).run()
    off_snap = snapshot_path(off_root / "pretrain", MAZE, "rnd", 0, 200)
    assert off_snap.is_file()
    bad_root = tmp_path / "bad"
    out = run_cli(
        "finetune", "agent=rnd", *fin, f"snapshot={off_snap}", f"root_dir={bad_root}", *TINY, *SR
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("selfref: error:"), out.stderr
    assert "pretrained with sr=off" in lines[0] and "finetune with sr=off" in lines[0]
    assert not (bad_root / "finetune").exists()

    # The other way round, and SR architecture keys that differ (checked before building).
    def finetune_cfg(*extra: str):
        return compose_cfg("finetune", ["agent=rnd", *fin, f"root_dir={bad_root}", *TINY, *extra])

    off = [o for o in FAKE_SR if o != "sr=on"]
    with pytest.raises(ConfigError, match=r"pretrained with sr=on; finetune with sr=on"):
        Workspace(finetune_cfg(f"snapshot={sr_snap}", *off), bad_root / "x")
    for key, saved, asked in (("k", 10, 5), ("D", 5, 3), ("mode", "query", "nn")):
        with pytest.raises(ConfigError, match=rf"sr\.{key}={saved}, not sr\.{key}={asked}"):
            Workspace(
                finetune_cfg(f"snapshot={sr_snap}", *FAKE_SR, f"sr.{key}={asked}"), bad_root / "x"
            )
    assert not (bad_root / "x").exists()


@pytest.mark.parametrize(
    ("override", "pattern"),
    [("sr.k=0", "sr.k=0 is invalid"), ("sr.backend=gpu", "unknown sr.backend 'gpu'")],
)
def test_cli_bad_sr_value_is_a_one_line_error(tmp_path, override, pattern):
    out = run_cli("pretrain", "sr=on", override, f"root_dir={tmp_path}", *TINY)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("selfref: error:"), out.stderr
    assert pattern in lines[0]
    assert not any(tmp_path.iterdir())  # the run directory Hydra made is removed


@pytest.mark.parametrize(
    ("mode", "suffix"),
    [("query", "_sr"), ("nn", "_sr-nn"), ("random", "_sr-random"), ("noise", "_sr-noise")],
)
def test_run_directories_are_named_by_sr_mode(tmp_path, mode, suffix):
    pre = compose_cfg("pretrain", ["agent=rnd", f"root_dir={tmp_path}", "sr=on", f"sr.mode={mode}"])
    assert Path(pre.run_dir) == tmp_path / "pretrain" / "walker" / f"rnd{suffix}" / "seed0"
    fin = compose_cfg(
        "finetune", ["agent=ddpg", f"root_dir={tmp_path}", "sr=on", f"sr.mode={mode}"]
    )
    assert Path(fin.run_dir).parts[-3:] == (f"ddpg{suffix}", "pt0", "seed0")
    off = compose_cfg("pretrain", ["agent=rnd", f"root_dir={tmp_path}", f"sr.mode={mode}"])
    assert Path(off.run_dir).parent.name == "rnd"  # sr off: no suffix, whatever the mode


@pytest.mark.parametrize(
    ("overrides", "name"),
    [
        (["sr.k=5"], "rnd_sr-k5"),
        (["sr.mode=nn", "sr.k=5", "sr.D=3"], "rnd_sr-nn-k5-D3"),
        (["sr.backend=faiss"], "rnd_sr"),  # speed only: same directory
        (["sr.ppo.identity_coef=0.0"], "rnd_sr-ppo.identity_coef0.0"),
    ],
)
def test_ablations_get_their_own_run_directories(tmp_path, overrides, name):
    cfg = compose_cfg("pretrain", ["agent=rnd", f"root_dir={tmp_path}", "sr=on", *overrides])
    assert Path(cfg.run_dir).parent.name == name


# -------------------------------------------------------------------------------- 14. resume
RESUME = [
    "agent=rnd",
    f"domain={MAZE}",
    "num_train_frames=3000",
    "snapshots=[3000]",
    "checkpoint_every_frames=1000",
    "agent.rep_dim=16",
    *TINY,
    *SR,
]


class Crash(Exception):
    pass


def compare_sr_runs(a: Path, b: Path, frames: int = 3000, episode: int = 1000) -> None:
    sa = torch.load(a / f"snapshots/snapshot_{frames}.pt", weights_only=True)["state"]
    sb = torch.load(b / f"snapshots/snapshot_{frames}.pt", weights_only=True)["state"]
    for part in ("actor", "critic"):
        for k, v in sa[part].items():
            assert torch.equal(v, sb[part][k]), f"{part}.{k} differs after resume"
    for k, v in sa["sr"]["query"].items():
        assert torch.equal(v, sb["sr"]["query"][k]), f"query policy {k} differs after resume"
    for k in ("states", "ids", "episode_last", "traj_start"):
        assert torch.equal(sa["sr"]["memory"][k], sb["sr"]["memory"][k]), k
    ta, tb = (timing_free(pd.read_csv(r / "train.csv")) for r in (a, b))
    assert ta["frame"].tolist() == list(range(episode, frames + 1, episode))
    pd.testing.assert_frame_equal(ta, tb)


#: RESUME on the fake environment: 50-step episodes, a checkpoint after 5 of them, when the
#: query episodes 0, 2 and 4 have filled 150 steps of 32-step PPO rollouts (22 of the next).
FAKE_RESUME = [
    "agent=rnd",
    f"domain={MAZE}",
    "num_train_frames=1500",
    "snapshots=[1500]",
    "checkpoint_every_frames=500",
    "agent.rep_dim=16",
    *TINY,
    *FAKE_SR,
]


def test_resume_with_sr_is_bit_identical(tmp_path, monkeypatch, capsys, fake_env):
    """A query-mode SR pretrain that dies right after its first checkpoint (a query episode
    left a partly filled PPO rollout; episodes alternate between querying with the module and
    with the state) resumes to the same snapshot and logs as an uninterrupted run."""
    ref = compose_cfg("pretrain", [*FAKE_RESUME, f"root_dir={tmp_path / 'ref'}"])
    Workspace(ref, ref.run_dir).run()

    cfg = compose_cfg("pretrain", [*FAKE_RESUME, f"root_dir={tmp_path / 'crashed'}"])
    original = Workspace.save_checkpoint
    rollout_filled: list[int] = []

    def save_then_crash(self: Workspace) -> None:
        original(self)
        rollout_filled.append(self.sr.query.filled)
        raise Crash

    with monkeypatch.context() as patched, pytest.raises(Crash):  # the fake env stays
        patched.setattr(Workspace, "save_checkpoint", save_then_crash)
        Workspace(cfg, cfg.run_dir).run()
    run = Path(cfg.run_dir)
    assert (run / "checkpoint.pt").exists() and not (run / "summary.json").exists()
    assert 0 < rollout_filled[0] < 32  # a partial rollout is in the checkpoint
    capsys.readouterr()
    Workspace(cfg, cfg.run_dir).run()
    assert "resuming from" in capsys.readouterr().out
    compare_sr_runs(Path(ref.run_dir), run, frames=1500, episode=100)


@pytest.mark.slow
def test_resume_with_sr_after_kill_9(tmp_path):
    """The same through the CLI with a real SIGKILL 0.3 s after a checkpoint was written."""
    ref = compose_cfg("pretrain", [*RESUME, f"root_dir={tmp_path / 'ref'}"])
    Workspace(ref, ref.run_dir).run()
    root = tmp_path / "killed"
    cmd = [sys.executable, "-m", "selfref", "pretrain", *RESUME, f"root_dir={root}"]
    run = root / "pretrain" / MAZE / f"rnd{TAG}" / "seed0"
    kill_after_checkpoint_and_resume(cmd, run)
    compare_sr_runs(Path(ref.run_dir), run)
    assert np.isfinite(pd.read_csv(run / "train.csv")["sr/memory_size"]).all()
