"""Every URL method through the shared backbone: one update on a random batch, and a real
pretrain → finetune run of the training loop on point_mass_maze (tiny networks)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import compose_cfg

from selfref.agents import METHODS, make_agent
from selfref.replay import Batch
from selfref.train.workspace import Workspace

OBS, ACT, B = 6, 2, 64
DDPG_CFG = dict(
    hidden_dim=32, lr=1e-3, critic_target_tau=0.01, stddev_schedule=0.2, stddev_clip=0.3
)
ALL = sorted(METHODS)


def random_batch(skill_dim: int, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    extras = {"skill": torch.rand(B, skill_dim, generator=g)} if skill_dim else {}
    return Batch(
        obs=torch.randn(B, OBS, generator=g),
        action=torch.rand(B, ACT, generator=g) * 2 - 1,
        reward=torch.rand(B, 1, generator=g),
        discount=torch.full((B, 1), 0.99**3),
        next_obs=torch.randn(B, OBS, generator=g),
        extras=extras,
        next_extras=extras,
    )


@pytest.mark.parametrize("name", ALL)
def test_one_pretraining_update_through_the_backbone(name):
    torch.manual_seed(0)
    np.random.seed(0)
    agent = make_agent(name, OBS, ACT, torch.device("cpu"), DDPG_CFG, {}, num_expl_steps=0)
    method = agent.method
    assert method is not None
    if method.skill_dim:
        skill = method.init_meta()["skill"]
        assert skill.shape == (method.skill_dim,) and skill.dtype == np.float32
        assert agent.actor.trunk[0].in_features == OBS + method.skill_dim
    batch = random_batch(method.skill_dim)
    if method.skill_dim:  # feed the method skills of its own kind
        skills = np.stack([method.init_meta()["skill"] for _ in range(B)])
        batch.extras["skill"] = torch.as_tensor(skills)
    before = {k: v.clone() for k, v in method.state_dict().items()}
    critic_ids = {id(p) for p in agent.critic.parameters()} | {
        id(p) for p in agent.actor.parameters()
    }
    assert not critic_ids & {id(p) for p in method.parameters()}

    reward, _ = method.update_and_reward(batch, step=10)
    assert reward.shape == (B, 1) and torch.isfinite(reward).all() and not reward.requires_grad
    metrics = agent.update(batch, step=10, reward_free=True)
    assert all(np.isfinite(v) for v in metrics.values()), metrics
    if list(method.parameters()):
        changed = any(not torch.equal(before[k], v) for k, v in method.state_dict().items())
        assert changed, f"{name}: update changed none of the method's parameters"


@pytest.mark.parametrize("name", ALL)
def test_pretrain_then_finetune_runs_for_every_method(name, tmp_path, tiny, fake_env):
    """Through the loop on the fake environment (100-step episodes): 401 pretraining updates
    and 201 finetuning ones (from the 200th frame on), then a finite score."""
    common = [f"agent={name}", f"root_dir={tmp_path}", *tiny, "ddpg.batch_size=64"]
    common.append("num_seed_frames=200")
    pre = compose_cfg(
        "pretrain",
        ["domain=point_mass_maze", "num_train_frames=600", "snapshots=[600]", *common],
    )
    summary = Workspace(pre, pre.run_dir).run()
    assert summary is not None and summary["pretrain_frames"] == 600
    train = pd.read_csv(Path(pre.run_dir) / "train.csv")
    assert train["frame"].tolist() == [100, 200, 300, 400, 500, 600]
    # Updates start at the step that completes the seed frames: the second episode's last.
    assert train["train/intr_reward"].notna().tolist() == [False] + [True] * 5
    fin = compose_cfg(
        "finetune",
        [
            "task=point_mass_maze_reach_top_left",
            "num_train_frames=400",
            "snapshot_ts=600",
            "eval_every_frames=0",
            "num_eval_episodes=1",
            *common,
        ],
    )
    result = Workspace(fin, fin.run_dir).run()
    assert result is not None and result["agent"] == name and np.isfinite(result["score"])
    assert result["pretrain_frames"] == 600 and result["finetune_frames"] == 400


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL)
def test_every_method_works_at_hidden_1024(name):
    cfg = {**DDPG_CFG, "hidden_dim": 1024}
    agent = make_agent(name, 24, 6, torch.device("cpu"), cfg, {}, num_expl_steps=0)
    method = agent.method
    assert method is not None
    g = torch.Generator().manual_seed(0)
    extras = {}
    if method.skill_dim:
        extras = {
            "skill": torch.as_tensor(np.stack([method.init_meta()["skill"] for _ in range(64)]))
        }
    batch = Batch(
        obs=torch.randn(64, 24, generator=g),
        action=torch.rand(64, 6, generator=g) * 2 - 1,
        reward=torch.rand(64, 1, generator=g),
        discount=torch.ones(64, 1),
        next_obs=torch.randn(64, 24, generator=g),
        extras=extras,
        next_extras=extras,
    )
    metrics = agent.update(batch, step=10, reward_free=True)
    assert all(np.isfinite(v) for v in metrics.values())


@pytest.mark.parametrize("name", ["icm", "disagreement", "diayn"])
def test_reward_after_update_is_urlbs_second_pass(name):
    """URLB's order, one switch away: the batch's reward by the networks just updated, i.e. the
    pure reward after the same update; the default reuses the loss's pre-update pass."""
    torch.manual_seed(0)
    after = METHODS[name](OBS, ACT, hidden_dim=16, reward_after_update=True)
    before, twin = (copy.deepcopy(after) for _ in range(2))
    before.reward_after_update = False
    b = random_batch(after.skill_dim)
    with torch.no_grad():
        pre = twin.compute_reward(b)
    reward, _ = after.update_and_reward(b, 0)
    twin.update(b, 0)
    torch.testing.assert_close(reward, twin.compute_reward(b))
    torch.testing.assert_close(before.update_and_reward(b, 0)[0], pre)
    assert not torch.allclose(reward, pre)


@pytest.mark.parametrize(("name", "key"), [("rnd", "reward_after_update"), ("apt", "knn_rms")])
def test_a_switch_that_is_not_true_or_false_is_refused(name, key):
    from selfref.errors import ConfigError

    with pytest.raises(ConfigError, match=rf"agent\.{key}='maybe' is invalid; valid values: true"):
        make_agent(name, OBS, ACT, torch.device("cpu"), DDPG_CFG, {key: "maybe"}, num_expl_steps=0)


@pytest.mark.parametrize("name", list(METHODS))
def test_each_setting_is_declared_once_in_its_config(name):
    """`agent=<name>` composes to the method's config, whose defaults the constructor takes;
    a key the config lacks is refused in one line naming the valid ones."""
    from dataclasses import asdict

    from helpers import composed_agent

    from selfref.errors import ConfigError
    from selfref.schema import METHOD_CONFIGS

    method = METHODS[name](OBS, ACT, hidden_dim=16)
    assert type(method.cfg) is METHOD_CONFIGS[name]
    assert asdict(method.cfg) == composed_agent(name)
    with pytest.raises(
        ConfigError, match=rf"unknown setting agent.no_such_key for agent={name}; valid keys: \w"
    ):
        METHODS[name](OBS, ACT, hidden_dim=16, no_such_key=1)
    assert set(METHOD_CONFIGS) == {"ddpg", *METHODS}
