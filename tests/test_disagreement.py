"""Disagreement against its formulas, recomputed member by member on a fixed batch."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from helpers import (
    assert_critic_step_leaves_method_grads,
    assert_intrinsic_reward,
    assert_round_trip,
    assert_shares_no_parameters,
    flat,
    normal_batch,
    random_batch,
)

from selfref.agents.ddpg import DDPG
from selfref.agents.disagreement import Disagreement
from selfref.replay import Batch

OBS, ACT, B, H, M = 5, 3, 48, 32, 5


def batch(seed: int = 0) -> Batch:
    return random_batch(OBS, ACT, B, seed)


def member_predictions(method: Disagreement, b: Batch) -> list[torch.Tensor]:
    """Each member's Linear → ReLU → Linear written out from its own weights, one at a time."""
    w, bias = method.ensemble.weights, method.ensemble.biases
    x = torch.cat([b.obs, b.action], 1)
    with torch.no_grad():
        return [(x @ w[0][m] + bias[0][m]).clamp_min(0) @ w[1][m] + bias[1][m] for m in range(M)]


def test_reward_is_unbiased_variance_across_members_averaged_over_dims():
    torch.manual_seed(0)
    dis = Disagreement(OBS, ACT, hidden_dim=H, num_models=M)
    b = batch()
    preds = member_predictions(dis, b)
    mean = sum(preds) / M
    var = sum((p - mean) ** 2 for p in preds) / (M - 1)
    expected = var.mean(1, keepdim=True)
    loss = sum(((p - b.next_obs) ** 2).sum(1).sqrt().mean() for p in preds) / M
    torch.testing.assert_close(dis.compute_reward(b), expected)
    reward, metrics = dis.update_and_reward(b, step=0)  # the reward is the pre-update variance
    assert_intrinsic_reward(reward, B)
    torch.testing.assert_close(reward, expected)
    assert metrics["intr/disagreement_loss"] == pytest.approx(loss.item(), rel=1e-5)


def test_members_start_different_with_default_linear_init():
    torch.manual_seed(0)
    dis = Disagreement(OBS, ACT, hidden_dim=H, num_models=M)
    w0 = dis.ensemble.weights[0]
    assert w0.shape == (M, OBS + ACT, H)
    assert w0.abs().max() <= 1 / math.sqrt(OBS + ACT)
    assert dis.ensemble.biases[1].abs().max() <= 1 / math.sqrt(H)
    assert not torch.allclose(w0[0], w0[1])
    assert (dis.compute_reward(batch()) > 0).all()


def test_each_member_is_trained_on_its_own_error():
    """Each member's gradient comes only from its own error: changing one member's weights leaves
    the others' gradients untouched."""
    torch.manual_seed(0)
    a = Disagreement(OBS, ACT, hidden_dim=H, num_models=M)
    b = copy.deepcopy(a)
    with torch.no_grad():
        b.ensemble.weights[1][0] += 0.5  # perturb member 0 only
    grads = []
    for method in (a, b):
        preds = method.predict(batch())
        (preds - batch().next_obs).norm(dim=-1).mean().backward()
        grads.append(method.ensemble.weights[1].grad)
    torch.testing.assert_close(grads[0][1:], grads[1][1:])
    assert not torch.allclose(grads[0][0], grads[1][0])


def test_updates_lower_the_loss_and_keep_critic_apart():
    torch.manual_seed(0)
    dis = Disagreement(OBS, ACT, hidden_dim=H, lr=1e-3)
    b = batch()
    losses = [dis.update(b, 0)["intr/disagreement_loss"] for _ in range(50)]
    assert losses[-1] < losses[0]
    ag = DDPG(OBS, ACT, torch.device("cpu"), method=dis, hidden_dim=H)
    assert_shares_no_parameters(ag.critic, dis)
    dis0 = flat(dis)
    metrics = ag.update(b, step=10, reward_free=True)
    assert "intr/disagreement_loss" in metrics
    assert not torch.equal(dis0, flat(dis))
    assert_critic_step_leaves_method_grads(ag, dis, b, step=10)


def test_full_state_dict_round_trip_includes_optimizer():
    torch.manual_seed(0)
    assert_round_trip(
        Disagreement(OBS, ACT, hidden_dim=H), lambda: Disagreement(OBS, ACT, hidden_dim=H), batch, 7
    )


def test_works_at_urlb_hidden_size_and_rejects_a_single_model():
    dis = Disagreement(24, 6, hidden_dim=1024)
    reward, _ = dis.update_and_reward(normal_batch(24, 6, 8), 0)
    assert_intrinsic_reward(reward, 8, detached=False)
    with pytest.raises(ValueError, match="num_models"):
        Disagreement(24, 6, num_models=1)
