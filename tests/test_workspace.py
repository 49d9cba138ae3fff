"""The training loop end to end, in-process: pretrain → snapshot → finetune, determinism,
resume, snapshot checks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch
from conftest import compose_cfg
from helpers import kill_after_checkpoint_and_resume

from selfref.config import changed_settings, compose
from selfref.errors import ConfigError, NonFiniteError, WriteFailed
from selfref.train.checkpoint import snapshot_path
from selfref.train.workspace import Workspace
from selfref.utils import CorruptFileError, atomic_torch_save, verified_torch_load

MAZE = "point_mass_maze"
TASK = "point_mass_maze_reach_top_left"


def pretrain(root: Path, tiny: list[str], frames: int = 2000, **extra: str) -> Workspace:
    overrides = [
        "agent=rnd",
        f"domain={MAZE}",
        f"num_train_frames={frames}",
        f"snapshots=[{frames}]",
        f"root_dir={root}",
        "agent.rep_dim=16",
        *tiny,
        *(f"{k}={v}" for k, v in extra.items()),
    ]
    cfg = compose_cfg("pretrain", overrides)
    ws = Workspace(cfg, cfg.run_dir)
    ws.run()
    return ws


def finetune(root: Path, tiny: list[str], agent: str = "rnd", frames: int = 2000, **extra: str):
    overrides = [
        f"agent={agent}",
        f"task={TASK}",
        f"num_train_frames={frames}",
        "snapshot_ts=2000",
        "eval_every_frames=1000",
        "num_eval_episodes=1",
        f"root_dir={root}",
        *tiny,
        *(f"{k}={v}" for k, v in extra.items()),
    ]
    if agent == "rnd":
        overrides.append("agent.rep_dim=16")
    cfg = compose_cfg("finetune", overrides)
    return Workspace(cfg, cfg.run_dir)


def test_pretrain_then_finetune_writes_documented_outputs(tmp_path, tiny):
    pre = pretrain(tmp_path, tiny, tensorboard="true")
    run = tmp_path / "pretrain" / MAZE / "rnd" / "seed0"
    assert pre.run_dir == run
    snap = snapshot_path(tmp_path / "pretrain", MAZE, "rnd", 0, 2000)
    assert snap.is_file()
    assert (run / "config.yaml").is_file() and (run / "summary.json").is_file()
    assert list((run / "tb").glob("events.out.tfevents.*"))
    train = pd.read_csv(run / "train.csv")
    assert list(train["frame"]) == [1000, 2000]
    assert "intr/rnd_loss" in train.columns and "train/intr_reward" in train.columns
    assert not (run / "checkpoint.pt").exists()  # removed once finished

    ws = finetune(tmp_path, tiny)
    result = ws.run()
    assert result is not None
    saved = json.loads((ws.run_dir / "result.json").read_text())
    for key in (
        "agent",
        "sr",
        "domain",
        "task",
        "seed",
        "pretrain_frames",
        "finetune_frames",
        "score",
    ):
        assert key in saved
    assert saved["agent"] == "rnd" and saved["domain"] == MAZE and saved["task"] == TASK
    assert saved["pretrain_frames"] == 2000 and saved["finetune_frames"] == 2000
    evals = pd.read_csv(ws.run_dir / "eval.csv")
    assert list(evals["frame"]) == [0, 1000, 2000]
    assert saved["score"] == pytest.approx(evals["episode_reward"].iloc[-1])
    # The snapshot holds an actor of the finetuned agent's layout (that finetuning starts from
    # its weights: test_snapshot_round_trip_restores_pretrained_networks).
    state = torch.load(snap, weights_only=True)["state"]
    assert state["actor"].keys() == ws.agent.actor.state_dict().keys()


def test_init_settings_reach_the_copy_from_the_snapshot(tmp_path, tiny):
    """`init.*` choose what finetuning copies: URLB's trunk by default, the whole critic with
    `init.critic_heads=true` (Algorithm 1 read literally), no critic with `init.critic=false`."""
    pretrain(tmp_path, tiny)
    snap = snapshot_path(tmp_path / "pretrain", MAZE, "rnd", 0, 2000)
    critic = torch.load(snap, weights_only=True)["state"]["critic"]

    def copied(ws: Workspace) -> set[str]:
        ws._build()  # the agent, initialised from the snapshot
        own = ws.agent.critic.state_dict()
        return {k for k, v in critic.items() if torch.equal(own[k], v)}

    trunk = {k for k in critic if k.startswith("trunk.")}
    assert copied(finetune(tmp_path, tiny)) == trunk
    assert copied(finetune(tmp_path, tiny, **{"init.critic_heads": "true"})) == set(critic)
    assert copied(finetune(tmp_path, tiny, **{"init.critic": "false"})) == set()
    with pytest.raises(ConfigError, match=r"init\.critic_heads=true .* needs init\.critic=true"):
        finetune(tmp_path, tiny, **{"init.critic": "false", "init.critic_heads": "true"})


def test_ddpg_from_scratch_needs_no_snapshot(tmp_path, tiny):
    ws = finetune(tmp_path, tiny, agent="ddpg", frames=1000)
    result = ws.run()
    assert result["pretrain_frames"] == 0 and result["snapshot"] is None
    assert ws.run_dir == tmp_path / "finetune" / TASK / "ddpg" / "pt0" / "seed0"


@pytest.mark.slow  # the loop's determinism: test_loop.py (fake env), every env's: test_envs.py
def test_seeded_runs_are_identical(tmp_path, tiny):
    a = pretrain(tmp_path / "a", tiny)
    b = pretrain(tmp_path / "b", tiny)
    ta, tb = (pd.read_csv(w.run_dir / "train.csv") for w in (a, b))
    cols = [c for c in ta.columns if c not in ("fps", "total_time") and not c.startswith("time/")]
    pd.testing.assert_frame_equal(ta[cols], tb[cols])
    sa, sb = (
        torch.load(w.run_dir / "snapshots/snapshot_2000.pt", weights_only=True) for w in (a, b)
    )
    for k, v in sa["state"]["actor"].items():
        assert torch.equal(v, sb["state"]["actor"][k])


def test_missing_snapshot_lists_what_exists(tmp_path, tiny):
    pretrain(tmp_path, tiny)
    with pytest.raises(ConfigError, match=r"snapshot not found.*available frames there: 2000"):
        finetune(tmp_path, tiny, snapshot_ts="5000")
    with pytest.raises(ConfigError, match=r"selfref pretrain agent=rnd domain=point_mass_maze"):
        finetune(tmp_path, tiny, seed="3")


def test_incompatible_snapshot_is_refused(tmp_path, tiny):
    pretrain(tmp_path, tiny)
    snap = snapshot_path(tmp_path / "pretrain", MAZE, "rnd", 0, 2000)
    cfg = compose_cfg("finetune", ["agent=rnd", "task=walker_run", f"snapshot={snap}", *tiny])
    with pytest.raises(ConfigError, match=r"domain=point_mass_maze, not domain=walker"):
        Workspace(cfg, tmp_path / "x")
    cfg = compose_cfg(
        "finetune", ["agent=rnd", f"task={TASK}", f"snapshot={snap}", *tiny, "ddpg.hidden_dim=64"]
    )
    with pytest.raises(ConfigError, match=r"hidden_dim=32, not hidden_dim=64"):
        Workspace(cfg, tmp_path / "x")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a snapshot")
    cfg = compose_cfg("finetune", ["agent=rnd", f"task={TASK}", f"snapshot={junk}", *tiny])
    with pytest.raises(ConfigError, match=r"cannot read .*junk\.pt \(not a torch\.save file\)"):
        Workspace(cfg, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_finished_run_is_not_overwritten(tmp_path, tiny):
    ws = finetune(tmp_path, tiny, agent="ddpg", frames=1000)
    ws.run()
    before = (ws.run_dir / "result.json").read_text()
    again = finetune(tmp_path, tiny, agent="ddpg", frames=1000)
    assert again.run() == json.loads(before)
    assert (ws.run_dir / "result.json").read_text() == before


def test_resume_with_changed_settings_is_refused_naming_them(tmp_path, tiny):
    """An interrupted run (checkpoint, no summary) resumed with other replay settings is refused
    before anything is written; changing where and how it logs is allowed."""
    ws = pretrain(tmp_path, tiny, frames=1000, keep_checkpoint="true")
    (ws.run_dir / "summary.json").unlink()  # as if killed after its last checkpoint
    saved = (ws.run_dir / "config.yaml").read_text()
    for extra, named in (
        ({"replay.nstep": "1", "replay.discount": "0.5"},
         "replay.discount: 0.99 → 0.5; replay.nstep: 3 → 1"),
        ({"replay.capacity": "500"}, "replay.capacity: 20000 → 500"),
        ({"num_seed_frames": "100"}, "num_seed_frames: 500 → 100"),
        ({"action_repeat": "2"}, "action_repeat: 1 → 2"),
    ):  # fmt: skip
        with pytest.raises(ConfigError) as info:
            pretrain(tmp_path, tiny, frames=1000, keep_checkpoint="true", **extra)
        message = str(info.value)
        assert "\n" not in message and f"({named})" in message, message
        assert (ws.run_dir / "config.yaml").read_text() == saved
        assert not (ws.run_dir / "summary.json").exists()
    # Logging, threads and checkpoint cadence may change: it resumes and finishes.
    pretrain(tmp_path, tiny, frames=1000, keep_checkpoint="true", torch_threads="2",
             checkpoint_every_frames="500")  # fmt: skip
    assert (ws.run_dir / "summary.json").exists()


def test_changed_settings_compares_a_key_added_since_with_its_default():
    """Hand-built configs: `b` and the group `g` are new since the run (`old` lacks them), `z`
    was removed since. A new key at its default is no change; off its default it is one; a
    removed key and the resumable `root_dir` are never reported."""
    old = {"a": 1, "z": 5, "root_dir": "/x", "n": {"p": 1}}
    defaults = {"a": 1, "b": 2, "g": {"u": 0, "v": 0}, "n": {"p": 1, "q": 7}, "root_dir": "."}
    same = {"a": 1, "b": 2, "g": {"u": 0, "v": 0}, "n": {"p": 1, "q": 7}, "root_dir": "/y"}
    assert changed_settings(old, same, defaults=defaults) == []
    moved = {"a": 3, "b": 4, "g": {"u": 0, "v": 1}, "n": {"p": 1, "q": 8}, "root_dir": "/y"}
    assert changed_settings(old, moved, defaults=defaults) == [
        "a: 1 → 3",
        "b: (not a setting then; its default 2) → 4",
        "g.v: (not a setting then; its default 0) → 1",
        "n.q: (not a setting then; its default 7) → 8",
    ]
    # Without the defaults only the shared keys can be compared (the maze's finished-run check).
    assert changed_settings(old, moved) == ["a: 1 → 3"]


def test_a_resume_setting_a_setting_added_since_the_run_started_is_refused(tmp_path, tiny):
    """A checkpoint written before `replay.nstep` existed (its config lacks the key) ran the
    default, URLB's 3: resuming it with nstep 1 is refused naming that default; resuming with
    the default resumes and finishes."""
    ws = pretrain(tmp_path, tiny, frames=1000, keep_checkpoint="true")
    (ws.run_dir / "summary.json").unlink()  # as if killed after its last checkpoint
    path = ws.run_dir / "checkpoint.pt"
    ckpt = verified_torch_load(path, "", weights_only=False)
    del ckpt["config"]["replay"]["nstep"]  # as if the run's selfref had no such setting
    atomic_torch_save(ckpt, path)
    with pytest.raises(ConfigError) as info:
        pretrain(tmp_path, tiny, frames=1000, keep_checkpoint="true", **{"replay.nstep": "1"})
    message = str(info.value)
    assert "(replay.nstep: (not a setting then; its default 3) → 1)" in message, message
    assert not (ws.run_dir / "summary.json").exists()
    pretrain(tmp_path, tiny, frames=1000, keep_checkpoint="true")
    assert (ws.run_dir / "summary.json").exists()


def test_an_absurd_learning_rate_stops_before_anything_non_finite_is_saved(tmp_path, tiny):
    """ddpg.lr=1e6: the critic's Adam second moment overflows within the first episode while
    the losses stay finite; the episode's check stops the run with one line and exit 1, long
    before its first checkpoint (at the default 100k frames) or snapshot."""
    args = ["pretrain", "agent=rnd", f"domain={MAZE}", "num_train_frames=6000",
            "snapshots=[6000]", "agent.rep_dim=16", "ddpg.lr=1e6", f"root_dir={tmp_path}",
            *tiny]  # fmt: skip
    proc = subprocess.run(_cli(*args), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("selfref: [pretrain point_mass_maze rnd s0] non-finite "), last
    assert "critic_opt.state.4.exp_avg_sq among the weights and optimiser moments" in last
    assert "at frame 1,000" in last and "no checkpoint had been written yet" in last
    assert "Traceback" not in proc.stderr
    run = tmp_path / "pretrain" / MAZE / "rnd" / "seed0"
    assert not (run / "checkpoint.pt").exists() and not (run / "snapshots").exists()


def test_a_non_finite_action_keeps_the_last_good_checkpoint(tmp_path, tiny, monkeypatch):
    """Weights turned NaN after the checkpoint at frame 1000: the next action stops the run,
    naming the quantity, the frame and that checkpoint, which is left as it was."""
    from selfref.agents.ddpg import DDPG

    update = DDPG.update

    def poisoned(self, batch, step, reward_free):
        metrics = update(self, batch, step, reward_free)
        if step == 1500:
            with torch.no_grad():
                next(self.actor.parameters()).fill_(float("nan"))
        return metrics

    monkeypatch.setattr(DDPG, "update", poisoned)
    with pytest.raises(NonFiniteError) as info:
        pretrain(tmp_path, tiny, frames=3000, checkpoint_every_frames="1000")
    run = tmp_path / "pretrain" / MAZE / "rnd" / "seed0"
    message = str(info.value)
    assert "non-finite action ([nan, nan]) at frame 1,500" in message, message
    assert f"the last good checkpoint (frame 1,000) is kept: {run / 'checkpoint.pt'}" in message
    ckpt = verified_torch_load(run / "checkpoint.pt", "", weights_only=False)
    assert ckpt["counters"]["global_step"] == 1000
    assert all(torch.isfinite(v).all() for v in ckpt["agent"]["actor"].values())
    assert not (run / "snapshots").exists() and not (run / "summary.json").exists()


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full (Linux)")
def test_a_full_disk_stops_the_run_in_one_line_keeping_the_last_checkpoint(
    tmp_path, tiny, monkeypatch
):
    """The second checkpoint is written to /dev/full (every write fails with ENOSPC, as on a
    full disk): one line naming the file, and the first checkpoint is still whole."""
    import tempfile as real_tempfile

    from selfref import utils

    calls = {"checkpoint.pt": 0}
    mkstemp = real_tempfile.mkstemp

    def full_on_second_checkpoint(prefix: str = "", suffix: str = "", dir=None):
        fd, name = mkstemp(prefix=prefix, suffix=suffix, dir=dir)
        if prefix == ".checkpoint.pt.":
            calls["checkpoint.pt"] += 1
            if calls["checkpoint.pt"] == 2:
                os.close(fd)
                return os.open("/dev/full", os.O_RDWR), name
        return fd, name

    monkeypatch.setattr(utils.tempfile, "mkstemp", full_on_second_checkpoint)
    with pytest.raises(WriteFailed) as info:
        pretrain(tmp_path, tiny, frames=3000, checkpoint_every_frames="1000")
    run = tmp_path / "pretrain" / MAZE / "rnd" / "seed0"
    message = str(info.value)
    assert "\n" not in message
    assert f"cannot write {run / 'checkpoint.pt'}: No space left on device" in message, message
    assert "resumes from its last complete checkpoint (frame 1,000)" in message
    ckpt = verified_torch_load(run / "checkpoint.pt", "", weights_only=False)
    assert ckpt["counters"]["global_step"] == 1000
    assert not list(run.glob(".*.tmp"))


def test_atomic_save_never_leaves_a_truncated_file(tmp_path, monkeypatch):
    target = tmp_path / "snap.pt"
    atomic_torch_save({"v": torch.ones(3)}, target)

    def broken(obj, f, *a, **k):
        f.write(b"partial")
        raise KeyboardInterrupt  # killed mid-write

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(KeyboardInterrupt):
        atomic_torch_save({"v": torch.zeros(3)}, target)
    monkeypatch.undo()
    loaded = verified_torch_load(target, "", weights_only=True)
    assert torch.equal(loaded["v"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["snap.pt"]


def test_a_damaged_checkpoint_is_never_loaded_silently(tmp_path):
    """The checksum covers every byte: 4 KB overwritten in the middle, a truncated file and an
    empty one each give one line naming the file and what to do; a file written by torch.save
    before checksums existed still loads."""
    target = tmp_path / "checkpoint.pt"
    atomic_torch_save({"v": torch.arange(100_000, dtype=torch.float32)}, target)
    good = target.read_bytes()
    # Still a plain torch file: the checksum sits in the zip comment, which torch.load ignores.
    assert torch.equal(
        torch.load(target, weights_only=True)["v"][-3:], torch.tensor([99997.0, 99998, 99999])
    )
    fix = "delete it to rerun this run from its start"
    middle = len(good) // 2
    damaged = {
        "overwritten": good[:middle] + bytes(4096) + good[middle + 4096 :],
        "truncated": good[: len(good) // 3],
        "empty": b"",
    }
    for name, data in damaged.items():
        target.write_bytes(data)
        with pytest.raises(CorruptFileError) as err:
            verified_torch_load(target, fix, weights_only=True)
        (line,) = str(err.value).splitlines()
        assert str(target) in line and line.endswith(fix), name
    legacy = tmp_path / "legacy.pt"
    torch.save({"v": torch.ones(2)}, legacy)
    assert torch.equal(verified_torch_load(legacy, fix, weights_only=True)["v"], torch.ones(2))


def test_a_resumed_run_removes_the_temp_files_of_an_interrupted_write(tmp_path, tiny):
    ws = finetune(tmp_path, tiny, agent="ddpg", frames=1000)
    ws.run_dir.mkdir(parents=True)
    (ws.run_dir / "snapshots").mkdir()
    (ws.run_dir / "eval_video").mkdir()
    stale = [
        ws.run_dir / ".checkpoint.pt.x1y2.tmp",
        ws.run_dir / "snapshots" / ".snapshot_2000.pt.abcd.tmp",
        ws.run_dir / "eval_video" / ".1000.mp4.q9.tmp.mp4",
    ]
    keep = ws.run_dir / "notes.txt"
    keep.write_text("mine")
    for p in stale:
        p.write_bytes(b"partial")
    ws.run()
    assert not any(p.exists() for p in stale) and keep.read_text() == "mine"


def test_a_second_writer_on_a_run_directory_is_refused(tmp_path, tiny):
    """While one process holds a run directory, another start on it is refused in one line
    naming the holder; the lock dies with its holder (kill -9), so it never stays stuck."""
    ws = finetune(tmp_path, tiny, agent="ddpg", frames=1000)
    ws.run_dir.mkdir(parents=True)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from selfref.utils import RunLock; "
            f"RunLock({str(ws.run_dir)!r}).acquire(); print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(ConfigError) as err:
            ws.run()
        (line,) = str(err.value).splitlines()
        assert f"is in use by pid {holder.pid} on " in line
        assert not (ws.run_dir / "train.csv").exists()
    finally:
        holder.kill()
        holder.wait()
    assert finetune(tmp_path, tiny, agent="ddpg", frames=1000).run() is not None


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "selfref", *args]


@pytest.mark.slow
def test_resume_after_kill_matches_an_uninterrupted_run(tmp_path, tiny):
    """Kill -9 a pretraining run after its first checkpoint; the same command resumes it, and
    the final snapshot equals that of a run that was never interrupted."""
    args = [
        "pretrain",
        "agent=rnd",
        f"domain={MAZE}",
        "num_train_frames=5000",
        "snapshots=[5000]",
        "checkpoint_every_frames=1000",
        "agent.rep_dim=16",
        *tiny,
    ]
    ref = pretrain(tmp_path / "ref", tiny, frames=5000, checkpoint_every_frames="1000")
    root = tmp_path / "killed"
    cmd = _cli(*args, f"root_dir={root}")
    run = root / "pretrain" / MAZE / "rnd" / "seed0"
    kill_after_checkpoint_and_resume(cmd, run)
    a = torch.load(ref.run_dir / "snapshots/snapshot_5000.pt", weights_only=True)["state"]
    b = torch.load(run / "snapshots/snapshot_5000.pt", weights_only=True)["state"]
    for part in ("actor", "critic"):
        for k, v in a[part].items():
            assert torch.equal(v, b[part][k]), f"{part}.{k} differs after resume"
    frames = pd.read_csv(run / "train.csv")["frame"].tolist()
    assert frames == [1000, 2000, 3000, 4000, 5000]  # no duplicated rows from the killed part


def test_snapshot_round_trip_restores_pretrained_networks(tmp_path, tiny):
    pre = pretrain(tmp_path, tiny)
    snap_file = snapshot_path(tmp_path / "pretrain", MAZE, "rnd", 0, 2000)
    from selfref.train.checkpoint import load_snapshot

    snap = load_snapshot(snap_file, "rnd", MAZE, hidden_dim=32)
    assert snap["frames"] == 2000 and snap["seed"] == 0 and snap["sr"] is False
    fresh = finetune(tmp_path, tiny)
    fresh._build()  # builds the agent and applies the snapshot, as run() does
    for name, value in pre.agent.actor.state_dict().items():
        assert torch.equal(value, fresh.agent.actor.state_dict()[name]), name
    for name, value in pre.agent.critic.trunk.state_dict().items():
        assert torch.equal(value, fresh.agent.critic.trunk.state_dict()[name]), name
    for name, value in pre.agent.method.state_dict().items():
        assert torch.equal(value, fresh.agent.method.state_dict()[name]), name


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("replay.nstep=0", r"replay.nstep=0 is invalid; valid values: integers >= 1"),
        ("ddpg.batch_size=-4", r"ddpg.batch_size=-4 is invalid"),
        ("replay.discount=1.5", r"replay.discount=1.5 is invalid; valid range: \(0, 1\]"),
        ("matmul_precision=fast", r"'fast'; valid choices: highest, high, medium"),
        ("device=tpu", r"device='tpu' is invalid; valid choices: auto, cpu, cuda, cuda:<index>"),
        ("snapshots=[abc]", r"snapshots=\['abc'\] is invalid; valid values: a list of frame"),
        ("snapshots=5", r"snapshots=5 is invalid"),
        ("agent=diayn agent.skill_dim=0", r"agent.skill_dim=0 is invalid; valid values: integers"),
        ("agent=rnd agent.rep_dim=2.5", r"agent.rep_dim=2.5 is invalid; valid values: integers"),
        ("agent=cic agent.temperature=-1", r"agent.temperature=-1.0 is invalid; valid range: \(0,"),
        ("agent=icm agent.icm_scale=nan", r"agent.icm_scale=nan is invalid; valid range"),
        ("agent=apt agent.knn_avg=maybe", r"agent.knn_avg=.maybe. is invalid; valid values: true"),
        ("agent=proto agent.predictor_target_tau=2", r"valid range: \(0, 1\]"),
    ],
)
def test_bad_numbers_are_refused_before_anything_is_written(tmp_path, tiny, override, message):
    """When composed (a value of the wrong type) or in the constructor, before the check for a
    finished run: a bad value is refused even where a finished run's directory would have been
    reused."""
    *agent, override = override.split(" ")
    with pytest.raises(ConfigError, match=message):
        cfg = compose("finetune", [*(agent or ["agent=ddpg"]), f"task={TASK}", *tiny, override])
        Workspace(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()
