"""`selfref distill`: relabelled targets against the teacher's own act path, the student's
architecture, the fit on a toy dataset, identical evaluation episodes, refusals, no overwrite."""

from __future__ import annotations

import json
import math
import shutil
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY, TINY_SR, compose_cfg
from omegaconf import OmegaConf

from selfref import distill as D
from selfref import envs
from selfref.agents.ddpg import Actor
from selfref.replay import ReplayBuffer
from selfref.train.workspace import Workspace

#: One worker runs this file, so its module-scoped fixture is built once.
pytestmark = pytest.mark.xdist_group("distill")

TASK = "point_mass_maze_reach_top_left"
SR = ["sr=on", *TINY_SR]  # two 500-step episodes at action_repeat=2
FIN = [
    f"task={TASK}",
    "num_train_frames=2000",
    "eval_every_frames=1000",
    "num_eval_episodes=1",
    "keep_checkpoint=true",
]
EPISODE = 500  # steps of a point-mass-maze episode at action_repeat=2
QUICK = ["--epochs", "2", "--episodes", "1"]


def finetune(root: Path, *extra: str) -> Path:
    cfg = compose_cfg("finetune", ["agent=ddpg", *FIN, f"root_dir={root}", *TINY, *SR, *extra])
    Workspace(cfg, cfg.run_dir).run()
    return Path(cfg.run_dir)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A finished SR finetune (DDPG from scratch) that kept its final checkpoint."""
    return finetune(tmp_path_factory.mktemp("distill"))


@pytest.fixture
def copy(run, tmp_path) -> Path:
    """A private copy of the run, free to edit or to distill into."""
    return Path(shutil.copytree(run, tmp_path / "run"))


def independent_workspace(run_dir: Path) -> Workspace:
    """The run restored by the training loop's own code (not distill's loader)."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    ws = Workspace(cfg, run_dir)
    ws._build()
    ws.load_checkpoint(run_dir / "checkpoint.pt")
    return ws


def listing(path: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_mtime_ns, p.stat().st_size) for p in path.rglob("*")}


# ------------------------------------------------------------------------------ relabelling
def test_relabelled_targets_are_the_teachers_act_time_means(run):
    teacher = D.load_teacher(run, torch.device("cpu"))
    data = D.relabel(teacher)
    # Two episodes of 500 transitions; rows 500 and 1001 hold their final states (no action).
    expected = [*range(EPISODE), *range(EPISODE + 1, 2 * EPISODE + 1)]
    assert data.rows.tolist() == expected
    ws = independent_workspace(run)
    keys_all = ws.replay.extras["sr_keys"]
    for i in (0, 1, 137, EPISODE - 1, EPISODE + 1, 2 * EPISODE):
        j = int(np.flatnonzero(data.rows == i)[0])
        obs = ws.replay.obs[i]
        mean = ws.agent.act(obs, {}, ws.counters.global_step, True, extra_keys=keys_all[i])
        torch.testing.assert_close(data.target[j], torch.as_tensor(mean), atol=1e-5, rtol=1e-5)
        assert torch.equal(data.obs[j], torch.as_tensor(obs))
        # The references matter: other keys (from the second episode, when the memory held the
        # first; the first episode's keys are all -1) give another action.
        other_keys = keys_all[EPISODE + 1 + (i + 250) % EPISODE]
        assert not np.array_equal(other_keys, keys_all[i])
        other = ws.agent.act(obs, {}, 0, True, extra_keys=other_keys)
        assert not np.allclose(other, mean, atol=1e-4)


@pytest.mark.parametrize(("capacity", "rows"), [(7, [1, 2, 4, 5, 6]), (20, [0, 1, 2, 4, 5, 6])])
def test_transition_rows_with_and_without_a_wrapped_ring(capacity, rows):
    """Two episodes of 3 transitions (4 rows each). Capacity 7: episode 1's final state has
    overwritten row 0, so rows 1, 2 and 4, 5, 6 start transitions (by hand); capacity 20: rows
    0-2 and 4-6, and the final states at rows 3 and 7 do not."""
    replay = ReplayBuffer(obs_dim=1, action_dim=1, capacity=capacity, nstep=1)
    for _ in range(2):
        for _ in range(3):
            replay.add(np.zeros(1), np.zeros(1), 0.0, 1.0)
        replay.end_episode(np.zeros(1))
    written = replay.state_dict()["arrays"]["episode"].numpy()  # what a checkpoint holds
    assert D.transition_rows(written, capacity).tolist() == rows


# ------------------------------------------------------------------------------- the student
def test_student_is_the_plain_actor_without_sr_parameters(copy):
    D.main([str(copy), *QUICK])
    saved = torch.load(copy / "student.pt", weights_only=True)
    state = saved["actor"]
    assert not any("aggregator" in k or "ref_weight" in k for k in state)
    o, a, h = 4, 2, 32  # point-mass maze observations and actions, ddpg.hidden_dim=32
    assert (saved["obs_dim"], saved["action_dim"], saved["hidden_dim"]) == (o, a, h)
    # URLB's states actor: trunk Linear + LayerNorm, then H → H → A (Linear layers with bias).
    count = (o * h + h) + 2 * h + (h * h + h) + (h * a + a)
    assert sum(v.numel() for v in state.values()) == count
    assert state["policy.0.weight"].shape == (h, h)  # no reference columns
    Actor(o, a, h).load_state_dict(state)  # strict: exactly the baseline actor
    result = json.loads((copy / "distill.json").read_text())
    assert result["parameters"]["student"] == count
    assert result["parameters"]["teacher_actor"] > count  # the teacher's aggregator and u-columns


def test_training_fits_a_toy_dataset_with_a_cosine_schedule():
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(256, 5, generator=g)
    target = torch.tanh(obs @ torch.randn(5, 2, generator=g))

    def mse(net: Actor) -> float:
        with torch.no_grad():
            return float(((net(obs) - target) ** 2).mean())

    torch.manual_seed(0)
    student = D.make_student(5, 2, 32)
    before = mse(student)
    hist = D.train_student(student, obs, target, epochs=40, lr=1e-3, batch_size=64, seed=0)
    assert mse(student) < 0.2 * before
    assert hist["loss"][-1] < 0.2 * hist["loss"][0]
    steps, total = 4, 40 * 4  # 256 / 64 batches per epoch
    for e in (0, 1, 20, 39):
        assert hist["lr"][e] == pytest.approx(0.5e-3 * (1 + math.cos(math.pi * e * steps / total)))
    # Same seed, same student (CPU).
    torch.manual_seed(0)
    again = D.make_student(5, 2, 32)
    D.train_student(again, obs, target, epochs=40, lr=1e-3, batch_size=64, seed=0)
    for p, q in zip(student.parameters(), again.parameters(), strict=True):
        assert torch.equal(p, q)


# ------------------------------------------------------------------------------- evaluation
def test_teacher_and_student_play_the_same_episodes(copy, monkeypatch):
    made: list[tuple[int, list[np.ndarray]]] = []
    real_make = envs.make

    def recording_make(task, seed, action_repeat=1):
        env = real_make(task, seed, action_repeat)
        starts: list[np.ndarray] = []
        made.append((seed, starts))
        reset = env.reset

        def recorded_reset():
            ts = reset()
            starts.append(ts.observation.copy())
            return ts

        env.reset = recorded_reset
        return env

    monkeypatch.setattr(envs, "make", recording_make)
    D.main([str(copy), "--epochs", "2", "--episodes", "2"])
    monkeypatch.undo()
    played = [(seed, starts) for seed, starts in made if starts]
    assert len(played) == 2  # one env per policy
    (seed_t, starts_t), (seed_s, starts_s) = played
    assert seed_t == seed_s == 10_000  # the run's own evaluation seed (seed 0 + 10,000)
    fresh = real_make(TASK, 10_000, 2)
    truth = [fresh.reset().observation for _ in range(2)]
    for a, b, c in zip(starts_t, starts_s, truth, strict=True):
        assert np.array_equal(a, c) and np.array_equal(b, c)
    assert not np.array_equal(truth[0], truth[1])  # two different episodes

    # The teacher's returns are what the training loop's own evaluation gives on those episodes.
    result = json.loads((copy / "distill.json").read_text())
    ws = independent_workspace(copy)
    ws.eval_env = real_make(TASK, 10_000, 2)
    ws.cfg.num_eval_episodes = 2
    ws.logger = types.SimpleNamespace(log=lambda *a, **k: {}, console=lambda *a, **k: None)
    assert ws.evaluate()["returns"] == pytest.approx(result["teacher_returns"], abs=1e-6)
    assert len(result["student_returns"]) == 2
    pct = 100 * np.mean(result["student_returns"]) / np.mean(result["teacher_returns"])
    assert result["student_percent_of_teacher"] == pytest.approx(pct)


def test_same_seed_same_student(run, tmp_path):
    for name in ("a", "b"):
        D.main([str(run), *QUICK, "--out", str(tmp_path / name)])
    a, b = (torch.load(tmp_path / n / "student.pt", weights_only=True)["actor"] for n in "ab")
    assert all(torch.equal(a[k], b[k]) for k in a)
    ra, rb = (json.loads((tmp_path / n / "distill.json").read_text()) for n in "ab")
    assert ra["student_returns"] == rb["student_returns"]
    assert not (run / "distill.json").exists()  # --out: the run directory is left alone


# -------------------------------------------------------------------------------- refusals
def edit_config(run_dir: Path, key: str, value: object) -> None:
    cfg = OmegaConf.load(run_dir / "config.yaml")
    OmegaConf.update(cfg, key, value)
    OmegaConf.save(cfg, run_dir / "config.yaml")


def break_run(kind: str, run_dir: Path) -> tuple[Path, str]:
    """Make `run_dir` (a copy of a good run) bad in one way; returns what to pass and what the
    error must name."""
    if kind == "missing":
        return run_dir / "nope", "nope"
    if kind == "file":
        return run_dir / "result.json", "result.json"
    if kind == "no config":
        (run_dir / "config.yaml").unlink()
        return run_dir, "config.yaml"
    if kind == "pretrain":
        edit_config(run_dir, "phase", "pretrain")
        return run_dir, "phase=pretrain"
    if kind == "sr off":
        edit_config(run_dir, "sr.enabled", False)
        return run_dir, "sr=off"
    if kind == "noise":
        edit_config(run_dir, "sr.mode", "noise")
        return run_dir, "sr.mode=noise"
    if kind == "unfinished":
        (run_dir / "result.json").unlink()
        return run_dir, "unfinished"
    if kind == "no checkpoint":
        (run_dir / "checkpoint.pt").unlink()
        return run_dir, "keep_checkpoint=true"
    if kind == "stale checkpoint":
        result = json.loads((run_dir / "result.json").read_text())
        result["finetune_frames"] = 4000
        (run_dir / "result.json").write_text(json.dumps(result))
        return run_dir, "not the final frame 4000"
    raise AssertionError(kind)


@pytest.mark.parametrize(
    "kind",
    [
        "missing",
        "file",
        "no config",
        "pretrain",
        "sr off",
        "noise",
        "unfinished",
        "no checkpoint",
        "stale checkpoint",
    ],
)
def test_bad_run_is_a_one_line_error(copy, capsys, kind):
    target, named = break_run(kind, copy)
    before = listing(copy)
    with pytest.raises(SystemExit) as exc:
        D.main([str(target), *QUICK])
    assert exc.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("selfref: error:"), lines
    assert named in lines[0]
    assert listing(copy) == before  # nothing written or touched


@pytest.mark.parametrize(
    ("args", "named"),
    [(["--epochs", "0"], "epochs=0"), (["--lr", "-1"], "lr=-1.0"), (["--batch-size", "0"], "")],
)
def test_bad_setting_is_a_one_line_error(copy, capsys, args, named):
    with pytest.raises(SystemExit) as exc:
        D.main([str(copy), *args])
    assert exc.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and (named or "batch_size=0") in lines[0]
    assert not (copy / "distill.json").exists()


def test_existing_result_is_not_overwritten_without_force(copy, capsys):
    (copy / "distill.json").write_text("sentinel")
    with pytest.raises(SystemExit) as exc:
        D.main([str(copy), *QUICK])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert str(copy / "distill.json") in err and "--force" in err
    assert (copy / "distill.json").read_text() == "sentinel"
    assert not (copy / "student.pt").exists()
    D.main([str(copy), *QUICK, "--force"])
    result = json.loads((copy / "distill.json").read_text())
    assert math.isfinite(result["student_return"]) and result["settings"]["epochs"] == 2
    assert "%" in capsys.readouterr().out  # the one-line summary


# ---------------------------------------------------------------------------- with skills
@pytest.mark.slow
def test_skill_method_distils_with_its_skill(tmp_path):
    """DIAYN + SR: the skill is a student input, and targets use the stored skill."""
    root = tmp_path
    pre = compose_cfg(
        "pretrain",
        [
            "agent=diayn",
            "domain=point_mass_maze",
            "num_train_frames=1000",
            "snapshots=[1000]",
            f"root_dir={root}",
            *TINY,
            *SR,
        ],
    )
    Workspace(pre, pre.run_dir).run()
    cfg = compose_cfg(
        "finetune", ["agent=diayn", *FIN, "snapshot_ts=1000", f"root_dir={root}", *TINY, *SR]
    )
    Workspace(cfg, cfg.run_dir).run()
    run_dir = Path(cfg.run_dir)
    data = D.relabel(D.load_teacher(run_dir, torch.device("cpu")))
    ws = independent_workspace(run_dir)
    assert data.skill is not None
    for i in (3, 700):
        j = int(np.flatnonzero(data.rows == i)[0])
        meta = {"skill": ws.replay.extras["skill"][i]}
        keys = ws.replay.extras["sr_keys"][i]
        mean = ws.agent.act(ws.replay.obs[i], meta, 0, True, extra_keys=keys)
        torch.testing.assert_close(data.target[j], torch.as_tensor(mean), atol=1e-5, rtol=1e-5)
        assert torch.equal(data.skill[j], torch.as_tensor(meta["skill"]))
    D.main([str(run_dir), *QUICK])
    state = torch.load(run_dir / "student.pt", weights_only=True)["actor"]
    assert state["trunk.0.weight"].shape[1] == 4 + ws.agent.skill_dim
