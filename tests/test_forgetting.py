"""Forgetting measures: the KL from the frozen pretrained policy and the normalised intrinsic
return (selfref.train.forgetting), in isolation and through real tiny runs."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import TINY, TINY_SR, compose_cfg
from helpers import load_script

from selfref.agents.ddpg import Actor
from selfref.errors import ConfigError
from selfref.train.forgetting import IntrinsicReturn, PolicyDrift
from selfref.train.workspace import Workspace

#: One worker runs this file, so its module-scoped fixture is built once.
pytestmark = pytest.mark.xdist_group("forgetting")

MAZE = "point_mass_maze"
TASK = "point_mass_maze_reach_top_left"
EPISODE = ["action_repeat=2"]  # 500-step episodes
PRE = [f"domain={MAZE}", "num_train_frames=2000", "snapshots=[2000]", *EPISODE]
FIN = [
    f"task={TASK}",
    "num_train_frames=2000",
    "snapshot_ts=2000",
    "eval_every_frames=1000",
    "num_eval_episodes=1",
    *EPISODE,
]


def test_policy_drift_is_the_gaussian_kl_step_by_step():
    torch.manual_seed(0)
    actor = Actor(4, 3, 16)
    drift = PolicyDrift(actor)
    with torch.no_grad():  # finetuning moves the live actor away from the frozen copy
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    obs = torch.randn(5, 1, 4)
    std = 0.2
    want = []
    for o in obs:
        with torch.no_grad():
            ft = torch.distributions.Normal(actor(o), std)
            pt = torch.distributions.Normal(drift.frozen(o), std)
        want.append(float(torch.distributions.kl_divergence(ft, pt).sum()))
        assert drift.step(actor, o, None, None, std) == pytest.approx(want[-1], rel=1e-5)
    assert drift.end_episode() == {"kl": pytest.approx(np.mean(want), rel=1e-5)}
    assert drift.end_episode() == {}  # nothing since
    assert drift.mean == pytest.approx(np.mean(want), rel=1e-5)
    assert all(not p.requires_grad for p in drift.frozen.parameters())


class _ReadsRefs(torch.nn.Module):
    """An actor whose mean is known by hand: tanh(w·obs + the mean of its references)."""

    def __init__(self, w: float) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(w))

    def forward(self, obs, skill, refs):
        return torch.tanh(self.w * obs + refs.mean(dim=1))


def test_policy_drift_splits_the_kl_by_whose_references_the_frozen_actor_reads():
    """`forgetting_own_retrieval`: beside the reported KL (both actors on the finetuning
    agent's references r), `own` compares the live actor on r with the frozen actor on the
    pretrained agent's own references r′, and `refs` the frozen actor on r with itself on r′."""
    actor = _ReadsRefs(0.5)
    drift = PolicyDrift(actor)  # frozen at w 0.5
    with torch.no_grad():
        actor.w.fill_(-0.25)  # finetuning moved it
    std = 0.2
    rng = np.random.default_rng(0)
    sums = {"kl": [], "own": [], "refs": []}
    for i in range(4):
        obs = torch.as_tensor(rng.standard_normal((1, 3)), dtype=torch.float32)
        r = torch.as_tensor(rng.standard_normal((1, 5, 3)), dtype=torch.float32)
        r_own = torch.as_tensor(rng.standard_normal((1, 5, 3)), dtype=torch.float32)
        mu = np.tanh(-0.25 * obs.numpy() + r.numpy().mean(axis=1))
        pt = np.tanh(0.5 * obs.numpy() + r.numpy().mean(axis=1))
        pt_own = np.tanh(0.5 * obs.numpy() + r_own.numpy().mean(axis=1))
        want = {"kl": ((mu - pt) ** 2).sum() / (2 * std**2),
                "own": ((mu - pt_own) ** 2).sum() / (2 * std**2),
                "refs": ((pt - pt_own) ** 2).sum() / (2 * std**2)}  # fmt: skip
        own = r_own if i < 3 else None  # the last step without: `own` and `refs` skip it
        assert drift.step(actor, obs, None, r, std, own) == pytest.approx(want["kl"], rel=1e-5)
        for part in sums:
            if part == "kl" or own is not None:
                sums[part].append(want[part])
    means = drift.end_episode()
    assert means == {part: pytest.approx(np.mean(v), rel=1e-5) for part, v in sums.items()}
    assert drift.mean == pytest.approx(np.mean(sums["kl"]), rel=1e-5)
    assert drift.part_mean("own") == pytest.approx(np.mean(sums["own"]), rel=1e-5)
    assert drift.part_mean("refs") == pytest.approx(np.mean(sums["refs"]), rel=1e-5)
    # The sums travel with a checkpoint, mid-episode too.
    obs, r, r_own = (torch.full(shape, 0.1) for shape in ((1, 3), (1, 5, 3), (1, 5, 3)))
    drift.step(actor, obs, None, r, std, r_own + 1.0)
    again = PolicyDrift(_ReadsRefs(0.5))  # a resumed run rebuilds it from the snapshot
    again.load_state_dict(drift.state_dict())
    for d in (drift, again):
        d.step(actor, obs, None, r, std, r_own)
    assert again.end_episode() == drift.end_episode()
    assert again.part_mean("refs") == drift.part_mean("refs") and again.mean == drift.mean


def test_policy_drift_loads_a_checkpoint_from_before_the_split():
    drift = PolicyDrift(_ReadsRefs(0.5))
    drift.load_state_dict({"total": 3.0, "steps": 2, "episode_total": 1.0, "episode_steps": 1})
    assert drift.mean == 1.5 and drift.part_mean("own") is None
    assert drift.end_episode() == {"kl": 1.0}


def test_frozen_retrieval_keeps_the_snapshots_memory_and_query_policy():
    """The pretrained agent's own retrieval is taken at the snapshot and stays there while the
    live memory grows and the live query policy learns; in `nn` mode its references are the
    trajectories of its own best cosine matches (brute force), never the new episode's."""
    from selfref.schema import SRConfig
    from selfref.sr.module import SelfReference
    from selfref.train.forgetting import frozen_retrieval, own_references

    cpu = torch.device("cpu")
    rng = np.random.default_rng(3)
    old = [rng.standard_normal((6, 3)).astype(np.float32) for _ in range(3)]
    obs = np.array([1.0, 2.0, 3.0], np.float32)
    for mode in ("query", "nn"):
        cfg = SRConfig(enabled=True, mode=mode, k=2, D=2, window=40, backend="torch")
        sr = SelfReference(cfg, 3, 0, cpu, archive=60)
        for episode in old:
            sr.memory.add_episode(episode)
        own = frozen_retrieval(sr)
        query = {k: v.clone() for k, v in sr.query.policy.state_dict().items()} if sr.query else {}
        # Finetuning: an episode of exact matches of obs, and a query policy step.
        sr.memory.add_episode(np.stack([obs * (1 + i) for i in range(6)]))
        if sr.query is not None:
            with torch.no_grad():
                for p in sr.query.policy.parameters():
                    p.add_(1.0)
        assert (own.memory.total, sr.memory.total) == (18, 24)
        if own.query is not None:
            for k, v in own.query.policy.state_dict().items():
                assert torch.equal(v, query[k]), k
        refs = own_references(own, obs, None)[0].numpy()  # (k·D, obs)
        seen = np.concatenate(old)
        assert all(any(np.array_equal(r, x) for x in seen) for r in refs)  # the old states only
        if mode == "nn":
            cos = seen @ obs / (np.linalg.norm(seen, axis=1) * np.linalg.norm(obs))
            assert any(np.array_equal(r, seen[int(np.argmax(cos))]) for r in refs)
            live = sr.act_inputs(sr.retrieve(obs, None, store=False)[0], False)[0].numpy()
            assert any(np.allclose(r / np.linalg.norm(r), obs / np.linalg.norm(obs)) for r in live)


def test_intrinsic_return_sums_the_reward_over_the_episode():
    # A reward whose value we know: the first coordinate of the next state.
    probe = IntrinsicReturn(lambda b: b.next_obs[:, :1], torch.device("cpu"))
    rng = np.random.default_rng(0)
    episodes = [rng.standard_normal((n, 3)).astype(np.float32) for n in (4, 6, 5)]
    got = []
    for i, states in enumerate(episodes):
        for s, s2 in itertools.pairwise(states):
            probe.add(s, np.zeros(2, np.float32), s2, None)
        got.append(probe.end_episode(count=i > 0))  # the first is "before the seed frames"
    want = [float(states[1:, 0].sum()) for states in episodes]
    assert got == pytest.approx(want, rel=1e-6)
    assert probe.episodes == 2
    assert probe.mean == pytest.approx(np.mean(want[1:]), rel=1e-6)
    assert probe.end_episode() is None


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("forgetting")
    cfg = compose_cfg("pretrain", ["agent=rnd", f"root_dir={root}", *PRE, *TINY])
    Workspace(cfg, cfg.run_dir).run()
    return root


def _finetune(root: Path, *extra: str) -> tuple[dict, pd.DataFrame]:
    cfg = compose_cfg("finetune", ["agent=rnd", f"root_dir={root}", *FIN, *TINY, *extra])
    Workspace(cfg, cfg.run_dir).run()
    run = Path(cfg.run_dir)
    return json.loads((run / "result.json").read_text()), pd.read_csv(run / "train.csv")


def test_pretraining_logs_intrinsic_returns_and_snapshots_their_mean(pretrained):
    run = pretrained / "pretrain" / MAZE / "rnd" / "seed0"
    train = pd.read_csv(run / "train.csv")
    assert len(train) == 2 and np.isfinite(train["train/intr_return"]).all()
    snap = torch.load(run / "snapshots" / "snapshot_2000.pt", weights_only=True)
    # Seed frames (500) end inside the first episode, so both episodes count.
    assert snap["intrinsic_return"] == pytest.approx(train["train/intr_return"].mean(), rel=1e-6)


def test_finetuning_measures_forgetting_without_changing_the_run(pretrained, tmp_path):
    result, train = _finetune(pretrained, "forgetting=true", "forgetting_step=500")
    f = result["forgetting"]
    assert f["kl_mean"] > 0 and np.isfinite(f["kl_mean"])
    # Only the steps where the policy acts count: not the 250 steps of uniform seed actions
    # (500 frames at action repeat 2), which would add zeros. So the first episode's mean is over
    # its last 250 steps, the second's over all 500.
    assert f["kl_steps"] == 1000 - 250
    kl = train["forget/kl"].to_numpy()
    assert f["kl_mean"] == pytest.approx((kl[0] * 250 + kl[1] * 500) / 750, rel=1e-6)
    # The first episode ends at step 500 = forgetting_step.
    assert f["intr_return_step"] == 500
    assert f["intr_return"] == pytest.approx(train["train/intr_return"].iloc[0], rel=1e-6)
    snap = torch.load(result["snapshot"], weights_only=True)
    assert f["pretrain_intr_return"] == pytest.approx(snap["intrinsic_return"])
    assert f["intr_return_norm"] == pytest.approx(f["intr_return"] / snap["intrinsic_return"])
    # Measuring runs on forked RNG streams: the same run without it scores identically.
    plain, _ = _finetune(pretrained, f"hydra.run.dir={tmp_path}", f"run_dir={tmp_path / 'plain'}")
    assert "forgetting" not in plain
    assert plain["eval_returns"] == result["eval_returns"]


def test_own_retrieval_splits_the_sr_kl_without_changing_the_run(tmp_path):
    """With SR: `forgetting_own_retrieval=true` adds `forget/kl_own` and `forget/kl_refs`
    and changes nothing else (the run, its KL, its scores); the pretrained agent's own
    references differ from the finetuning agent's, so the frozen actor's `refs` part is not
    zero; without SR the setting is refused in one line."""
    sr = ["sr=on", *TINY_SR]
    cfg = compose_cfg("pretrain", ["agent=rnd", f"root_dir={tmp_path}", *PRE, *TINY, *sr])
    Workspace(cfg, cfg.run_dir).run()
    runs = {}
    for name, extra in (("plain", []), ("own", ["forgetting_own_retrieval=true"])):
        over = [f"run_dir={tmp_path / name}", "forgetting=true", "forgetting_step=500", *extra]
        runs[name] = _finetune(tmp_path, *sr, *over)
    (plain, plain_train), (own, own_train) = runs["plain"], runs["own"]
    assert own["eval_returns"] == plain["eval_returns"]
    shared = [c for c in plain_train.columns if c not in ("fps", "total_time")
              and not c.startswith(("time/", "sr/retrieval_ms"))]  # fmt: skip
    pd.testing.assert_frame_equal(own_train[shared], plain_train[shared])
    assert {"forget/kl_own", "forget/kl_refs"} <= set(own_train.columns)
    assert "forget/kl_own" not in plain_train.columns
    f = own["forgetting"]
    assert f["kl_mean"] == plain["forgetting"]["kl_mean"]
    assert f["kl_mean_refs"] > 0 and np.isfinite(f["kl_mean_own"])
    # Over the same acting steps as the KL (250 in episode 1, 500 in episode 2).
    refs = own_train["forget/kl_refs"].to_numpy()
    assert f["kl_mean_refs"] == pytest.approx((refs[0] * 250 + refs[1] * 500) / 750, rel=1e-6)
    assert "kl_mean_own" not in plain["forgetting"]
    bad = compose_cfg("finetune", ["agent=rnd", f"root_dir={tmp_path}", *FIN,
                                   "forgetting=true", "forgetting_own_retrieval=true"])  # fmt: skip
    with pytest.raises(ConfigError, match=r"forgetting_own_retrieval=true .* sr=off\)$"):
        Workspace(bad, bad.run_dir)


def test_own_retrieval_needs_a_searched_retrieval(tmp_path):
    over = ["agent=rnd", f"root_dir={tmp_path}", *FIN, "forgetting=true", "sr=on", "sr.mode=random",
            "forgetting_own_retrieval=true"]  # fmt: skip
    cfg = compose_cfg("finetune", over)
    with pytest.raises(ConfigError, match=r"sr\.mode=random: .* sr\.mode=query or nn"):
        Workspace(cfg, cfg.run_dir)


def test_forgetting_needs_a_pretrained_policy(tmp_path):
    cfg = compose_cfg("finetune", ["agent=ddpg", f"root_dir={tmp_path}", *FIN, "forgetting=true"])
    with pytest.raises(ConfigError, match=r"forgetting=true .* agent=ddpg"):
        Workspace(cfg, cfg.run_dir)


def test_the_snapshot_normaliser_scores_the_pretrained_policy_by_the_snapshots_model(
    pretrained, monkeypatch
):
    """scripts/snapshot_normaliser.py: episodes of the snapshot's actor with the run's noise
    (σ 0.2 around its mean), each scored by the snapshot's RND, loaded here on its own; the run's
    files are left as they were, and the same call gives the same numbers."""
    from selfref.agents.rnd import RND
    from selfref.replay import Batch
    from selfref.train import forgetting

    result, _ = _finetune(pretrained, "forgetting=true", "forgetting_step=500")
    run = pretrained / "finetune" / TASK / "rnd" / "pt2000" / "seed0"
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    steps: list[tuple] = []
    add = forgetting.IntrinsicReturn.add
    monkeypatch.setattr(
        forgetting.IntrinsicReturn, "add", lambda self, *a: (steps.append(a), add(self, *a))
    )
    script = load_script("snapshot_normaliser")
    row = script.row(run, episodes=2)
    assert {p: p.stat().st_mtime_ns for p in run.rglob("*")} == before
    assert row is not None and row["episodes"] == 2 and len(steps) == 2 * 500
    snap = torch.load(result["snapshot"], weights_only=True)
    rnd = RND(2 * 2, 2, hidden_dim=32)  # point_mass_maze: 4-d states, 2-d actions
    rnd.load_full_state_dict(snap["state"]["method"])
    actor = Actor(4, 2, 32)
    actor.load_state_dict(snap["state"]["actor"])
    returns = []
    for episode in (steps[:500], steps[500:]):
        obs, action, next_obs = (
            torch.as_tensor(np.stack([s[i] for s in episode])) for i in range(3)
        )
        n = len(obs)
        batch = Batch(obs, action, torch.zeros(n, 1), torch.ones(n, 1), next_obs)
        returns.append(float(rnd.compute_reward(batch).sum()))
        with torch.no_grad():
            noise = (action - actor(obs)).numpy()
        inside = np.abs(action.numpy()).max(1) < 1  # away from the clamp to [-1, 1]
        assert abs(noise[inside].std() - 0.2) < 0.03
    mean = sum(returns) / 2
    assert row["snapshot_intr_return"] == pytest.approx(mean, rel=1e-5)
    assert row["intr_return"] == result["forgetting"]["intr_return"]
    # What keeps an ablation's runs apart from the default arm's (efficiency_verdicts.py).
    assert (row["sr_mode"], row["run_name"], row["hidden_dim"]) == (None, "rnd", 32)
    assert row["intr_return_norm_snapshot"] == pytest.approx(row["intr_return"] / mean, rel=1e-5)
    steps.clear()
    assert script.row(run, episodes=2)["snapshot_intr_return"] == row["snapshot_intr_return"]
