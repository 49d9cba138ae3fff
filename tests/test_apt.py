"""APT's reward against a brute-force kNN over the batch, for both representations."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import (
    assert_continue_alike,
    assert_critic_step_leaves_method_grads,
    assert_intrinsic_reward,
    assert_shares_no_parameters,
    flat,
    normal_batch,
    random_batch,
    restore_into,
)

from selfref.agents.apt import APT
from selfref.agents.ddpg import DDPG
from selfref.errors import ConfigError
from selfref.replay import Batch

OBS, ACT, B, H, REP, K = 5, 3, 40, 32, 16, 4
EPS = 1e-4  # RunningMeanStd's prior count


def batch(seed: int = 0) -> Batch:
    return random_batch(OBS, ACT, B, seed)


def phi(apt: APT, x: torch.Tensor) -> torch.Tensor:
    """tanh(LayerNorm(W x + b)) written out (LayerNorm: biased variance, ε 1e-5, affine)."""
    lin, ln = apt.trunk[0], apt.trunk[1]
    with torch.no_grad():
        h = x @ lin.weight.T + lin.bias
        h = (h - h.mean(1, keepdim=True)) / torch.sqrt(
            h.var(1, unbiased=False, keepdim=True) + 1e-5
        )
        return torch.tanh(h * ln.weight + ln.bias)


def brute_entropy(reps: list[torch.Tensor], k: int, rms: bool = False) -> list[torch.Tensor]:
    """URLB's PBE per batch: for each row its k nearest rows of the same batch (itself
    included), log(1 + their mean); with `rms` each distance is first divided by the running mean
    of every distance so far (sum / (ε + count))."""
    seen_sum, seen_n, out = 0.0, 0, []
    for rep in reps:
        rows = rep.double().tolist()
        knn = [sorted(math.dist(a, b) for b in rows)[:k] for a in rows]
        seen_sum += sum(sum(r) for r in knn)
        seen_n += len(rows) * k
        mean = seen_sum / (EPS + seen_n) if rms else 1.0
        out.append(
            torch.tensor(
                [[math.log(1 + sum(d / mean for d in r) / k)] for r in knn], dtype=torch.float64
            )
        )
    return out


def test_defaults_are_urlbs_icm_apt():
    apt = APT(OBS, ACT)
    assert (apt.knn_k, apt.knn_avg, apt.knn_clip, apt.knn_rms) == (12, True, 0.0, None)


def test_icm_reward_is_knn_entropy_of_the_updated_representation_of_s():
    """URLB's icm_apt: the ICM step first, then the reward on φ(s) by the updated trunk."""
    torch.manual_seed(0)
    apt = APT(OBS, ACT, hidden_dim=H, rep_dim=REP, knn_k=K, knn_rms=True)
    batches = [batch(s) for s in range(3)]
    got, reps = [], []
    for b in batches:
        reward, metrics = apt.update_and_reward(b, step=0)
        reps.append(phi(apt, b.obs))  # after the update, of s (not s′)
        assert_intrinsic_reward(reward, B)
        got.append(reward)
    for g, want in zip(got, brute_entropy(reps, K, rms=True), strict=True):
        torch.testing.assert_close(g.double(), want, atol=2e-4, rtol=1e-5)
    # The logged running mean: every k-NN distance so far, sum / (ε + count), by hand.
    total, count = 0.0, 0
    for rep in reps:
        rows = rep.double().tolist()
        total += sum(sum(sorted(math.dist(a, b) for b in rows)[:K]) for a in rows)
        count += len(rows) * K
    assert metrics["intr/apt_knn_mean"] == pytest.approx(total / (EPS + count), rel=1e-4)


def test_state_reward_is_knn_entropy_of_the_raw_state():
    apt = APT(OBS, ACT, hidden_dim=H, representation="state", knn_k=K)
    assert list(apt.parameters()) == [] and apt.optimizers() == {}
    batches = [batch(s) for s in range(3)]
    got = [apt.update_and_reward(b, 0)[0] for b in batches]
    for g, want in zip(got, brute_entropy([b.obs for b in batches], K), strict=True):
        torch.testing.assert_close(g.double(), want, atol=2e-4, rtol=1e-5)


def test_out_of_batch_reward_is_measured_against_the_reference_batch():
    """A rollout's rows against a replay batch: each row's k − 1 nearest replay states plus
    itself at 0; nothing is updated. A motionless rollout is not its own neighbourhood."""
    apt = APT(OBS, ACT, representation="state", knn_k=K, knn_rms=True)
    apt.update_and_reward(batch(5), 0)  # some running mean
    state = {k: v.clone() for k, v in apt.state_dict().items()}
    rollout, ref = batch(1), batch(2)
    got = apt.compute_reward(rollout, ref)
    mean = apt.knn_rms.mean.item()
    rows = ref.obs.double().tolist()
    want = [
        [
            math.log(
                1
                + sum(d / mean for d in [0.0, *sorted(math.dist(a, r) for r in rows)[: K - 1]]) / K
            )
        ]
        for a in rollout.obs.double().tolist()
    ]
    torch.testing.assert_close(got.double(), torch.tensor(want).double(), atol=2e-4, rtol=1e-5)
    for key, value in apt.state_dict().items():
        torch.testing.assert_close(value, state[key])
    still = Batch(*(x[:1].expand_as(x) for x in (rollout.obs, rollout.action, rollout.reward,
                  rollout.discount, rollout.next_obs)), {}, {})  # fmt: skip
    alone = apt.compute_reward(still)  # among its own rows: every neighbour at distance 0
    assert torch.allclose(alone, torch.zeros_like(alone))
    assert (apt.compute_reward(still, ref) > 0.1).all()


def test_icm_loss_trains_the_representation_and_both_models():
    torch.manual_seed(0)
    apt = APT(OBS, ACT, hidden_dim=H, rep_dim=REP, lr=1e-3)
    b = batch()
    rep, next_rep = phi(apt, b.obs), phi(apt, b.next_obs)
    with torch.no_grad():
        f = apt.forward_net(torch.cat([rep, b.action], 1))
        g = apt.inverse_net(torch.cat([rep, next_rep], 1))
    fwd = ((f - next_rep) ** 2).sum(1).sqrt().mean()
    inv = ((g - b.action) ** 2).sum(1).sqrt().mean()
    parts = {n: flat(getattr(apt, n)) for n in ("trunk", "forward_net", "inverse_net")}
    metrics = apt.update(b, 0)
    assert metrics["intr/apt_loss"] == pytest.approx((fwd + inv).item(), rel=1e-5)
    assert metrics["intr/apt_forward_error"] == pytest.approx(fwd.item(), rel=1e-5)
    assert all(not torch.equal(v, flat(getattr(apt, n))) for n, v in parts.items())
    losses = [apt.update(b, 0)["intr/apt_loss"] for _ in range(50)]
    assert losses[-1] < losses[0]


def test_backbone_update_keeps_apt_and_critic_apart():
    torch.manual_seed(0)
    apt = APT(OBS, ACT, hidden_dim=H, rep_dim=REP)
    ag = DDPG(OBS, ACT, torch.device("cpu"), method=apt, hidden_dim=H)
    assert_shares_no_parameters(ag.critic, apt)
    apt0 = flat(apt)
    metrics = ag.update(batch(), step=10, reward_free=True)
    assert "intr/apt_loss" in metrics and metrics["train/intr_reward"] > 0
    assert not torch.equal(apt0, flat(apt))
    assert_critic_step_leaves_method_grads(ag, apt, batch(1), step=10)


@pytest.mark.parametrize("representation", ["icm", "state"])
def test_full_state_dict_round_trip_includes_running_mean_and_optimizer(representation: str):
    torch.manual_seed(0)
    kw = dict(hidden_dim=H, rep_dim=REP, representation=representation, knn_rms=True)
    a = APT(OBS, ACT, **kw)
    for s in range(3):
        a.update(batch(s), 0)
    b = restore_into(a, APT(OBS, ACT, **kw))
    assert b.knn_rms is not None and b.knn_rms.count.item() == pytest.approx(EPS + 3 * B * 12)
    assert_continue_alike(a, b, lambda: batch(7), params=False)


def test_options_kth_neighbour_without_running_mean_and_bad_representation():
    apt = APT(OBS, ACT, representation="state", knn_k=K, knn_avg=False, knn_rms=False)
    b = batch()
    kth = torch.tensor(
        [[sorted(math.dist(x, y) for y in b.obs.tolist())[K - 1]] for x in b.obs.tolist()]
    )
    torch.testing.assert_close(
        apt.compute_reward(b).double(), torch.log1p(kth).double(), atol=2e-4, rtol=1e-5
    )
    assert "intr/apt_knn_mean" not in apt.update(b, 0)
    with pytest.raises(ConfigError, match="representation"):
        APT(OBS, ACT, representation="pixels")


def test_works_at_urlb_hidden_size():
    apt = APT(24, 6, hidden_dim=1024)
    reward, _ = apt.update_and_reward(normal_batch(24, 6, 16), 0)
    assert_intrinsic_reward(reward, 16, detached=False)
