"""ICM against its formulas, recomputed by hand on a fixed batch."""

from __future__ import annotations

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
from selfref.agents.icm import ICM
from selfref.replay import Batch

OBS, ACT, B, H = 5, 3, 48, 32


def batch(seed: int = 0) -> Batch:
    return random_batch(OBS, ACT, B, seed)


def mlp2(net: torch.nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """Linear → ReLU → Linear written out from the layer weights."""
    h = (x @ net[0].weight.T + net[0].bias).clamp_min(0)
    return h @ net[2].weight.T + net[2].bias


def test_reward_is_log_one_plus_scaled_forward_error_of_the_n_step_next_state():
    torch.manual_seed(0)
    icm = ICM(OBS, ACT, hidden_dim=H, icm_scale=2.0)
    b = batch()
    with torch.no_grad():
        pred = mlp2(icm.forward_net, torch.cat([b.obs, b.action], 1))
        err = ((pred - b.next_obs) ** 2).sum(1, keepdim=True).sqrt()
        act = torch.tanh(mlp2(icm.inverse_net, torch.cat([b.obs, b.next_obs], 1)))
        inv = ((act - b.action) ** 2).sum(1, keepdim=True).sqrt()
    expected = torch.log(1 + 2.0 * err)
    torch.testing.assert_close(icm.compute_reward(b), expected)
    reward, metrics = icm.update_and_reward(b, step=0)  # the reward is the pre-update error
    assert_intrinsic_reward(reward, B)
    torch.testing.assert_close(reward, expected)
    assert metrics["intr/icm_loss"] == pytest.approx((err.mean() + inv.mean()).item(), rel=1e-5)
    assert metrics["intr/icm_forward_error"] == pytest.approx(err.mean().item(), rel=1e-5)
    assert metrics["intr/icm_inverse_error"] == pytest.approx(inv.mean().item(), rel=1e-5)


def test_updates_train_both_models_and_lower_the_loss():
    torch.manual_seed(0)
    icm = ICM(OBS, ACT, hidden_dim=H, lr=1e-3)
    fwd0, inv0 = flat(icm.forward_net), flat(icm.inverse_net)
    b = batch()
    losses = [icm.update(b, 0)["intr/icm_loss"] for _ in range(50)]
    assert not torch.equal(fwd0, flat(icm.forward_net))
    assert not torch.equal(inv0, flat(icm.inverse_net))
    assert losses[-1] < losses[0]


def test_backbone_update_keeps_icm_and_critic_apart():
    torch.manual_seed(0)
    icm = ICM(OBS, ACT, hidden_dim=H)
    ag = DDPG(OBS, ACT, torch.device("cpu"), method=icm, hidden_dim=H)
    assert_shares_no_parameters(ag.critic, icm)
    assert_shares_no_parameters(ag.actor, icm)
    icm0, critic0 = flat(icm), flat(ag.critic)
    metrics = ag.update(batch(), step=10, reward_free=True)
    assert "intr/icm_loss" in metrics and metrics["train/intr_reward"] > 0
    assert not torch.equal(icm0, flat(icm)) and not torch.equal(critic0, flat(ag.critic))
    # The critic's step leaves no gradient in ICM's parameters beyond ICM's own step.
    assert_critic_step_leaves_method_grads(ag, icm, batch(1), step=10)


def test_full_state_dict_round_trip_includes_optimizer():
    torch.manual_seed(0)
    assert_round_trip(ICM(OBS, ACT, hidden_dim=H), lambda: ICM(OBS, ACT, hidden_dim=H), batch, 7)


def test_works_at_urlb_hidden_size():
    icm = ICM(24, 6, hidden_dim=1024)
    reward, _ = icm.update_and_reward(normal_batch(24, 6, 8), 0)
    assert_intrinsic_reward(reward, 8, detached=False)
