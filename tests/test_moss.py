"""MOSS against independent truths: the explore/control schedule and its encoding in the skill
(sign and half), the standardised, sign-flipped reward by brute force, and the search options."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from helpers import (
    assert_intrinsic_reward,
    assert_shares_no_parameters,
    brute_knn_dists,
    random_batch,
    restore_into,
)

from selfref.agents.ddpg import DDPG
from selfref.agents.moss import MOSS
from selfref.errors import ConfigError
from selfref.replay import Batch

OBS, ACT, B, Z = 5, 3, 32, 8


def make(**kw) -> MOSS:
    torch.manual_seed(0)
    return MOSS(OBS, ACT, hidden_dim=32, skill_dim=Z, **kw)


def batch(skill: torch.Tensor, seed: int = 0) -> Batch:
    return random_batch(OBS, ACT, B, seed, skill=skill)


def mixed_skills(mode: str) -> tuple[torch.Tensor, np.ndarray]:
    """Half the batch in explore mode, half in control mode, encoded by hand."""
    u = torch.rand(B, Z, generator=torch.Generator().manual_seed(3))
    control = np.arange(B) % 2 == 1
    if mode == "sign":
        skill = torch.where(torch.as_tensor(control)[:, None], -u, u)
    else:
        skill = u.clone()
        skill[~control, Z // 2 :] = 0.0
        skill[control, : Z // 2] = 0.0
    return skill, control


def run_episode(moss: MOSS, steps: int, start: int = 0) -> list[np.ndarray]:
    meta = moss.init_meta()
    skills = []
    for t in range(steps):
        meta = moss.update_meta(meta, start + t, None)  # type: ignore[arg-type]
        skills.append(meta["skill"])
    moss.observe_episode(meta, 0.0)
    return skills


@pytest.mark.parametrize("mode", ["sign", "half"])
def test_episode_alternates_explore_and_control_and_the_skill_encodes_it(mode):
    np.random.seed(0)
    moss = make(skill_mode=mode, partitions=4, update_skill_every_step=30)
    first = run_episode(moss, 100)  # the episode length is not known yet: all explore
    assert int(moss.episode_steps) == 100
    skills = run_episode(moss, 100, start=100)
    for t, z in enumerate(skills):
        control = (t // 25) % 2 == 1  # 4 parts of 25 steps: explore, control, explore, control
        if mode == "sign":
            assert np.all(z < 0) if control else np.all(z > 0)
        else:
            zeroed = z[: Z // 2] if control else z[Z // 2 :]
            active = z[Z // 2 :] if control else z[: Z // 2]
            assert np.all(zeroed == 0) and np.all(active > 0)
        assert bool(moss.is_control(z)) == control
    assert not any(moss.is_control(z) for z in first)
    # New skills at each global multiple of 30 and at each switch of mode, and only then.
    changes = [t for t in range(1, 100) if not np.array_equal(skills[t], skills[t - 1])]
    assert changes == [20, 25, 50, 75, 80]  # global steps 120 / 150 / 180 and the 3 switches


@pytest.mark.parametrize("mode", ["sign", "half"])
def test_reward_is_standardised_entropy_negated_in_control_mode(mode):
    moss = make(skill_mode=mode)
    skill, control = mixed_skills(mode)
    b = batch(skill)
    with torch.no_grad():
        rep = moss.state_net(b.next_obs).numpy()
    dists = brute_knn_dists(rep, 16)
    n, eps = dists.size, 1e-4
    mean = dists.sum() / (eps + n)  # running statistics after one batch (prior 0, 1, weight eps)
    var = (eps + dists.var() * n + dists.mean() ** 2 * eps * n / (eps + n)) / (eps + n)
    z = np.maximum((dists - mean) / np.sqrt(var) - 5e-4, 0.0)
    expected = np.log1p(z.mean(axis=1, keepdims=True)) * np.where(control, -1.0, 1.0)[:, None]
    reward, metrics = moss.update_and_reward(b, step=0)
    assert_intrinsic_reward(reward, B)
    np.testing.assert_allclose(reward.numpy(), expected, rtol=1e-4, atol=1e-5)
    assert (reward[torch.as_tensor(control)] <= 0).all() and (reward[~control] >= 0).all()
    assert metrics["intr/moss_control_frac"] == pytest.approx(0.5)
    assert "intr/moss_loss" in metrics


def test_update_through_the_backbone_is_disjoint_from_the_critic():
    moss = make()
    ag = DDPG(OBS, ACT, torch.device("cpu"), method=moss, hidden_dim=32)
    before = copy.deepcopy(list(moss.parameters()))
    ag.update(batch(mixed_skills("sign")[0]), step=10, reward_free=True)
    assert any(not torch.equal(a, p) for a, p in zip(before, moss.parameters(), strict=True))
    assert_shares_no_parameters(ag.critic, moss)


def test_constant_search_is_the_half_explore_skill():
    for mode, expected in (("sign", [0.5] * Z), ("half", [0.5] * (Z // 2) + [0.0] * (Z // 2))):
        moss = make(skill_mode=mode, skill_search="constant")
        moss.start_finetune(100)
        meta = moss.init_meta()
        np.testing.assert_array_equal(meta["skill"], np.array(expected, np.float32))
        assert moss.update_meta(meta, 50, None) is meta  # type: ignore[arg-type]


def test_grid_search_alternates_modes_and_keeps_the_best_episode():
    moss = make(skill_search="grid", search_size=4)
    moss.start_finetune(100)
    tried = []
    for ret in (1.0, 4.0, 2.0, 3.0, 0.0, 0.0):
        meta = moss.init_meta()
        tried.append(float(meta["skill"][0]))
        assert np.all(meta["skill"] == meta["skill"][0])
        moss.observe_episode(meta, ret)
    assert tried == [0.25, -0.25, 0.75, -0.75, -0.25, -0.25]  # best: the 2nd (control, 0.25)


def test_random_search_draws_pretraining_skills_and_keeps_the_best_across_a_resume():
    np.random.seed(1)
    moss = make(skill_search="random", search_size=3)
    moss.start_finetune(100)
    metas = []
    for i, ret in enumerate((2.0, 9.0, 5.0)):
        if i == 2:
            moss = restore_into(moss, make(skill_search="random", search_size=3))
            moss.start_finetune(100)
        meta = moss.init_meta()
        assert np.all(np.abs(meta["skill"]) <= 1) and len(set(np.sign(meta["skill"]))) == 1
        metas.append(meta["skill"])
        moss.observe_episode(meta, ret)
    assert not moss.searching
    for _ in range(2):
        np.testing.assert_array_equal(moss.init_meta()["skill"], metas[1])


def test_bad_options_are_config_errors():
    with pytest.raises(ConfigError, match="skill_mode"):
        make(skill_mode="flip")
    with pytest.raises(ConfigError, match="valid choices: constant, grid, random"):
        make(skill_search="none")
