"""Disagreement against its formulas, recomputed member by member on a fixed batch."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from selfref.agents.ddpg import DDPG
from selfref.agents.disagreement import Disagreement
from selfref.replay import Batch

OBS, ACT, B, H, M = 5, 3, 48, 32, 5


def batch(seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(B, OBS, generator=g),
        action=torch.rand(B, ACT, generator=g) * 2 - 1,
        reward=torch.rand(B, 1, generator=g),
        discount=torch.full((B, 1), 0.99**3),
        next_obs=torch.randn(B, OBS, generator=g),
    )


def flat(module: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in module.parameters()])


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
    assert reward.shape == (B, 1) and torch.isfinite(reward).all() and not reward.requires_grad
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
    assert not set(map(id, ag.critic.parameters())) & set(map(id, dis.parameters()))
    dis0 = flat(dis)
    metrics = ag.update(b, step=10, reward_free=True)
    assert "intr/disagreement_loss" in metrics
    assert not torch.equal(dis0, flat(dis))
    grads = [p.grad.clone() for p in dis.parameters()]
    ag.update_critic(b, dis.compute_reward(b), None, 10)
    assert all(torch.equal(g, p.grad) for g, p in zip(grads, dis.parameters(), strict=True))


def test_full_state_dict_round_trip_includes_optimizer():
    torch.manual_seed(0)
    a = Disagreement(OBS, ACT, hidden_dim=H)
    for s in range(3):
        a.update(batch(s), 0)
    b = Disagreement(OBS, ACT, hidden_dim=H)
    b.load_full_state_dict(copy.deepcopy(a.full_state_dict()))
    ra, ma = a.update_and_reward(batch(7), 0)
    rb, mb = b.update_and_reward(batch(7), 0)
    assert ma == mb
    torch.testing.assert_close(ra, rb)
    torch.testing.assert_close(flat(a), flat(b))


def test_works_at_urlb_hidden_size_and_rejects_a_single_model():
    dis = Disagreement(24, 6, hidden_dim=1024)
    g = torch.Generator().manual_seed(0)
    b = Batch(*(torch.randn(8, d, generator=g) for d in (24, 6, 1, 1, 24)))
    reward, _ = dis.update_and_reward(b, 0)
    assert reward.shape == (8, 1) and torch.isfinite(reward).all()
    with pytest.raises(ValueError, match="num_models"):
        Disagreement(24, 6, num_models=1)
