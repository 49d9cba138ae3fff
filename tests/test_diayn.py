"""DIAYN against independent truths: the reward recomputed by hand, the skill schedule."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import (
    assert_intrinsic_reward,
    assert_round_trip,
    assert_shares_no_parameters,
    flat,
    one_hot_skills,
    random_batch,
)

from selfref.agents.ddpg import DDPG
from selfref.agents.diayn import DIAYN
from selfref.replay import Batch

OBS, ACT, B, K = 5, 3, 32, 16


def batch(seed: int = 0) -> Batch:
    return random_batch(OBS, ACT, B, seed, skill=one_hot_skills(K, B))


def method(**kw) -> DIAYN:
    torch.manual_seed(0)
    return DIAYN(OBS, ACT, hidden_dim=32, **kw)


def by_hand(diayn: DIAYN, b: Batch, scale: float) -> torch.Tensor:
    """scale · (log q(z|s') − log(1/K)), the log-softmax written out row by row."""
    with torch.no_grad():
        logits = diayn.discriminator(b.next_obs)
    out = torch.empty(B, 1)
    for i in range(B):
        z = int(b.extras["skill"][i].argmax())
        log_q = logits[i, z] - torch.log(torch.exp(logits[i]).sum())
        out[i, 0] = scale * (log_q - math.log(1.0 / K))
    return out


def test_reward_is_log_q_of_the_skill_minus_log_prior():
    diayn, b = method(diayn_scale=2.0), batch()
    expected = by_hand(diayn, b, 2.0)  # pre-step discriminator: the pass loss and reward share
    reward, metrics = diayn.update_and_reward(b, step=0)
    assert_intrinsic_reward(reward, B)
    torch.testing.assert_close(reward, expected, rtol=1e-5, atol=1e-5)
    nll = -(expected / 2.0 - math.log(K)).mean()
    assert metrics["intr/diayn_loss"] == pytest.approx(nll.item(), rel=1e-5)
    # compute_reward uses the current (post-step) discriminator.
    torch.testing.assert_close(diayn.compute_reward(b), by_hand(diayn, b, 2.0))


def test_discriminator_learns_to_identify_skills():
    diayn, b = method(lr=1e-3), batch()
    centres = torch.randn(K, OBS, generator=torch.Generator().manual_seed(1)) * 3
    b = dataclasses.replace(b, next_obs=b.extras["skill"] @ centres + 0.05 * b.next_obs)
    accs = [diayn.update(b, 0)["intr/diayn_acc"] for _ in range(200)]
    assert accs[-1] > 0.9 and accs[-1] > accs[0]
    assert diayn.compute_reward(b).mean() > 0  # better than chance: log q(z|s') > log(1/16)


def test_update_through_backbone_changes_method_not_shared_with_critic():
    diayn = method()
    agent = DDPG(OBS, ACT, torch.device("cpu"), method=diayn, hidden_dim=32)
    assert agent.actor.trunk[0].in_features == OBS + K
    disc0 = flat(diayn.discriminator)
    metrics = agent.update(batch(), step=10, reward_free=True)
    assert all(np.isfinite(v) for v in metrics.values())
    assert {"intr/diayn_loss", "intr/diayn_acc", "train/intr_reward"} <= metrics.keys()
    assert not torch.equal(disc0, flat(diayn.discriminator))
    assert_shares_no_parameters(agent.critic, diayn)
    assert_shares_no_parameters(agent.actor, diayn)


def test_skills_are_one_hot_and_resampled_exactly_every_50_steps():
    diayn = method()
    np.random.seed(0)
    meta = diayn.init_meta()
    assert meta["skill"].shape == (K,) and meta["skill"].dtype == np.float32
    seen = set()
    for finetuning in (False, True):  # URLB resamples in finetuning too
        if finetuning:
            diayn.start_finetune(num_seed_steps=100)
        for step in range(1, 1001):
            new = diayn.update_meta(meta, step, None)  # type: ignore[arg-type]
            assert (new is not meta) == (step % 50 == 0)
            assert new["skill"].sum() == 1.0 and set(np.unique(new["skill"])) == {0.0, 1.0}
            seen.add(int(new["skill"].argmax()))
            meta = new
    assert seen == set(range(K))
    # The draws are numpy's global RNG (seeded and checkpointed by the loop).
    np.random.seed(3)
    a = diayn.init_meta()["skill"]
    np.random.seed(3)
    np.testing.assert_array_equal(a, diayn.init_meta()["skill"])


def test_full_state_round_trip_includes_optimizer():
    assert_round_trip(method(lr=1e-3), lambda: method(lr=1e-3, diayn_scale=1.0), batch, 5)
