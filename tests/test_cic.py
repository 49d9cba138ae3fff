"""CIC against independent truths: the CPC loss by hand, the kNN entropy reward by brute force,
the skill schedule, and the finetuning skill choice (fixed 0.5, grid search by return)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import (
    assert_backbone_updates_lower_the_loss,
    assert_intrinsic_reward,
    brute_entropy,
    random_batch,
    restore_into,
    skill_change_steps,
)

from selfref.agents.cic import CIC, cpc_loss
from selfref.agents.ddpg import DDPG
from selfref.errors import ConfigError
from selfref.replay import Batch

OBS, ACT, B, Z = 5, 3, 32, 8


def batch(seed: int = 0) -> Batch:
    return random_batch(OBS, ACT, B, seed, skill=lambda g: torch.rand(B, Z, generator=g))


def make(**kw) -> CIC:
    torch.manual_seed(0)
    return CIC(OBS, ACT, hidden_dim=32, skill_dim=Z, **kw)


def test_cpc_loss_is_cross_entropy_of_cosine_logits_with_diagonal_targets():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(6, 4, generator=g), torch.randn(6, 4, generator=g)
    loss, logits = cpc_loss(q, k, temperature=0.5)
    qn, kn = q.numpy(), k.numpy()
    total = 0.0
    for i in range(6):
        row = [
            float(qn[i] @ kn[j]) / (np.linalg.norm(qn[i]) * np.linalg.norm(kn[j])) / 0.5
            for j in range(6)
        ]
        assert logits[i].numpy() == pytest.approx(row, rel=1e-5)
        total += -(row[i] - math.log(sum(math.exp(x) for x in row)))
    assert loss.item() == pytest.approx(total / 6, rel=1e-5)


def test_reward_is_knn_entropy_of_next_state_features():
    cic, b = make(), batch()
    with torch.no_grad():
        rep = cic.state_net(b.next_obs).numpy()
    reward, metrics = cic.update_and_reward(b, step=0)
    assert_intrinsic_reward(reward, B)
    np.testing.assert_allclose(reward.numpy(), brute_entropy(rep, 16, 5e-4), rtol=1e-4, atol=1e-5)
    assert set(metrics) == {"intr/cic_loss", "intr/cic_accuracy"}


def test_update_lowers_cpc_loss_and_is_disjoint_from_the_critic():
    cic = make(lr=1e-3)
    ag = DDPG(OBS, ACT, torch.device("cpu"), method=cic, hidden_dim=32)
    assert ag.actor.trunk[0].in_features == OBS + Z
    assert_backbone_updates_lower_the_loss(ag, cic, batch(), "intr/cic_loss", updates=30)


def test_skill_is_uniform_and_resampled_exactly_every_50_steps():
    np.random.seed(0)
    cic = make()
    meta = cic.init_meta()
    assert meta["skill"].shape == (Z,) and meta["skill"].dtype == np.float32

    def in_unit_cube(skill: np.ndarray) -> None:
        assert skill.min() >= 0.0 and skill.max() <= 1.0

    assert skill_change_steps(cic, meta, 200, in_unit_cube) == [50, 100, 150, 200]


def test_finetuning_uses_the_fixed_half_skill():
    cic = make()
    cic.start_finetune(100)
    meta = cic.init_meta()
    np.testing.assert_array_equal(meta["skill"], np.full(Z, 0.5, np.float32))
    assert cic.update_meta(meta, 50, None) is meta  # type: ignore[arg-type]
    cic.observe_episode(meta, 10.0)
    np.testing.assert_array_equal(cic.init_meta()["skill"], np.full(Z, 0.5, np.float32))


def test_grid_search_tries_each_candidate_once_and_keeps_the_best_across_a_resume():
    cic = make(skill_search="grid", search_size=4)
    cic.start_finetune(100)
    returns = {0.125: 3.0, 0.375: 1.0, 0.625: 7.0, 0.875: 5.0}
    tried = []
    for episode in range(6):
        if episode == 2:  # checkpoint and resume mid-search
            cic = restore_into(cic, make(skill_search="grid", search_size=4))
            cic.start_finetune(100)
        meta = cic.init_meta()
        level = float(meta["skill"][0])
        assert np.all(meta["skill"] == meta["skill"][0])
        tried.append(level)
        cic.observe_episode(meta, returns.get(level, 0.0))
    assert tried == [0.125, 0.375, 0.625, 0.875, 0.625, 0.625]
    assert float(cic.best_return) == 7.0 and not cic.searching


def test_bad_search_option_is_a_config_error():
    with pytest.raises(ConfigError, match="valid choices: none, grid"):
        make(skill_search="random")


def test_works_at_hidden_1024():
    cic = CIC(OBS, ACT, hidden_dim=1024)
    b = batch()
    b = Batch(b.obs, b.action, b.reward, b.discount, b.next_obs, {"skill": torch.rand(B, 64)})
    reward, _ = cic.update_and_reward(b, 0)
    assert_intrinsic_reward(reward, B, detached=False)
