"""CIC against independent truths: the CPC loss by hand (ours and CIC's code's form), the kNN
entropy reward as CIC's code computes it (brute force, written out here), purity of the
out-of-batch reward, the skill schedule, and the finetuning skill choice (fixed 0.5, grid search
by return)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import (
    assert_backbone_updates_lower_the_loss,
    assert_intrinsic_reward,
    composed_agent,
    random_batch,
    restore_into,
    skill_change_steps,
)

from selfref.agents.cic import CIC, cic_cpc_loss, cpc_loss
from selfref.agents.ddpg import DDPG
from selfref.errors import ConfigError
from selfref.replay import Batch
from selfref.schema import method_config

OBS, ACT, B, Z = 5, 3, 32, 8
SMALL = 20  # rows of the hand-checked batches (k = 16 needs at least 16)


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


def small(seed: int, rows: int = SMALL) -> Batch:
    return random_batch(OBS, ACT, rows, seed, skill=lambda g: torch.rand(rows, Z, generator=g))


def cic_code_reward(reps: list[np.ndarray], k: int = 16, clip: float = 5e-4, avg: bool = True):
    """CIC's `compute_apt_reward(source=target=φ(s′))` with its module-level `RMS`, over
    successive batches, in float64: pairwise distances, the k smallest per row (itself at 0),
    flattened; RMS: M += δ·b/(n+b), S = (S·n + var₁(x)·b + δ²·n·b/(n+b))/(n+b) (torch.var: Bessel),
    n += b, from M = 0, S = 1, n = 1e-4; x / S (its `moving_std` is S); max(x − clip, 0); the
    mean over the k (or the k-th only); log(x + 1)."""
    m, s, n, out = 0.0, 1.0, 1e-4, []
    for rep in reps:
        rep = rep.astype(np.float64)
        d = np.sort(np.linalg.norm(rep[:, None, :] - rep[None, :, :], axis=-1), axis=1)[:, :k]
        x = (d if avg else d[:, -1:]).reshape(-1)
        b, delta = x.size, x.mean() - m
        s = (s * n + x.var(ddof=1) * b + delta**2 * n * b / (n + b)) / (n + b)
        m, n = m + delta * b / (n + b), n + b
        x = np.maximum(x / s - clip, 0.0).reshape(len(rep), -1)
        out.append(np.log(x.mean(axis=1, keepdims=True) + 1.0))
    return out, (m, s, n)


@pytest.mark.parametrize("avg", [True, False])
def test_reward_is_cic_codes_apt_reward_on_post_update_features(avg):
    """Two successive updates: the reward of each is computed from φ(s′) after that update,
    and the running variance carries over from one batch to the next."""
    cic = make(lr=1e-2, knn_avg=avg)  # a large step: pre- and post-update φ differ clearly
    rewards, reps = [], []
    for seed in (0, 1):
        b = small(seed)
        reward, metrics = cic.update_and_reward(b, step=0)
        assert_intrinsic_reward(reward, SMALL)
        rewards.append(reward.numpy())
        with torch.no_grad():
            reps.append(cic.state_net(b.next_obs).numpy())  # after this update
    expected, (m, s, _) = cic_code_reward(reps, avg=avg)
    for got, want in zip(rewards, expected, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    assert cic.rms is not None
    np.testing.assert_allclose([cic.rms.mean.item(), cic.rms.var.item()], [m, s], rtol=1e-4)
    assert set(metrics) == {"intr/cic_loss", "intr/cic_accuracy"}


def test_reward_after_update_false_uses_the_losss_forward_pass():
    cic, b = make(lr=1e-2, reward_after_update=False), small(0)
    with torch.no_grad():
        rep = cic.state_net(b.next_obs).numpy()  # before the update
    reward, _ = cic.update_and_reward(b, step=0)
    np.testing.assert_allclose(reward.numpy(), cic_code_reward([rep])[0][0], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("stat", ["std", "mean"])
def test_other_normalisers_divide_by_their_statistic(stat):
    cic, b = make(knn_rms_stat=stat), small(0)
    reward, _ = cic.update_and_reward(b, step=0)
    with torch.no_grad():
        rep = cic.state_net(b.next_obs).double().numpy()
    d = np.sort(np.linalg.norm(rep[:, None] - rep[None], axis=-1), axis=1)[:, :16]
    x, eps = d.reshape(-1), 1e-4
    mean = x.sum() / (eps + x.size)
    var = (eps + x.var(ddof=1) * x.size + x.mean() ** 2 * eps * x.size / (eps + x.size)) / (
        eps + x.size
    )
    scale = np.sqrt(var) + 1e-8 if stat == "std" else mean
    want = np.log(np.maximum(d / scale - 5e-4, 0.0).mean(axis=1, keepdims=True) + 1.0)
    np.testing.assert_allclose(reward.numpy(), want, rtol=1e-4, atol=1e-6)


def test_compute_reward_is_pure_and_uses_the_current_statistics():
    cic = make()
    cic.update_and_reward(small(0), step=0)  # running statistics away from their prior
    before = {k: v.clone() for k, v in cic.state_dict().items()}
    b = small(5)
    reward = cic.compute_reward(b)
    reward_again = cic.compute_reward(b)
    after = cic.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before), "compute_reward changed state"
    torch.testing.assert_close(reward, reward_again)
    with torch.no_grad():
        rep = cic.state_net(b.next_obs).double().numpy()
    d = np.sort(np.linalg.norm(rep[:, None] - rep[None], axis=-1), axis=1)[:, :16]
    s = before["rms.var"].item()  # read, never updated
    want = np.log(np.maximum(d / s - 5e-4, 0.0).mean(axis=1, keepdims=True) + 1.0)
    assert_intrinsic_reward(reward, SMALL)
    np.testing.assert_allclose(reward.numpy(), want, rtol=1e-4, atol=1e-6)


def test_compute_reward_with_reference_takes_neighbours_from_the_reference():
    cic = make()
    cic.update_and_reward(small(0), step=0)
    before = {k: v.clone() for k, v in cic.state_dict().items()}
    query, ref = small(7, rows=6), small(8)  # fewer query rows than k: only a reference works
    reward = cic.compute_reward(query, reference=ref)
    assert all(torch.equal(before[k], v) for k, v in cic.state_dict().items())
    with torch.no_grad():
        q = cic.state_net(query.next_obs).double().numpy()
        r = cic.state_net(ref.next_obs).double().numpy()
    s = before["rms.var"].item()
    want = []
    for i in range(len(q)):  # the row itself at 0, then its 15 nearest reference rows
        d = [0.0, *sorted(np.linalg.norm(q[i] - r[j]) for j in range(len(r)))[:15]]
        want.append(math.log(np.maximum(np.array(d) / s - 5e-4, 0.0).mean() + 1.0))
    assert_intrinsic_reward(reward, 6)
    np.testing.assert_allclose(reward.numpy()[:, 0], want, rtol=1e-4, atol=1e-6)
    # A reference row placed on a query row's φ(s′) is found: that row's distances shrink.
    near = Batch(ref.obs, ref.action, ref.reward, ref.discount, ref.next_obs.clone(), ref.extras)
    near.next_obs[3] = query.next_obs[0]
    assert cic.compute_reward(query, reference=near)[0] < reward[0]


def test_cic_code_cpc_loss_by_hand():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(6, 4, generator=g), torch.randn(6, 4, generator=g)
    loss, logits = cic_cpc_loss(q, k, temperature=0.5)
    qn = q.numpy() / np.linalg.norm(q.numpy(), axis=1, keepdims=True)
    kn = k.numpy() / np.linalg.norm(k.numpy(), axis=1, keepdims=True)
    cov = qn @ kn.T
    neg = np.maximum(np.exp(cov / 0.5).sum(axis=1) - math.e ** (1 / 0.5), 1e-6)
    pos = np.exp((qn * kn).sum(axis=1) / 0.5)
    assert loss.item() == pytest.approx(float(np.mean(-np.log(pos / (neg + 1e-6)))), rel=1e-5)
    np.testing.assert_allclose(logits.numpy(), cov / 0.5, rtol=1e-5, atol=1e-6)
    cic = make(cpc_loss="cic")
    assert cic.contrastive_loss(q, k)[0].item() == pytest.approx(loss.item())


def test_defaults_are_the_configs_and_cic_codes():
    cfg = composed_agent("cic")
    assert CIC(OBS, ACT).cfg == method_config(cfg)  # the constructor's defaults are the config's
    # CIC's code: APTArgs (k 16, average, rms, clip 5e-4), cic.yaml, reward after the update,
    # the RMS's S (a variance) as the divisor, the fixed finetuning skill.
    assert {k: cfg[k] for k in ("knn_k", "knn_avg", "knn_rms", "knn_clip", "skill_dim")} == {
        "knn_k": 16,
        "knn_avg": True,
        "knn_rms": True,
        "knn_clip": 5e-4,
        "skill_dim": 64,
    }
    assert cfg["knn_rms_stat"] == "var" and cfg["reward_after_update"] is True
    assert cfg["skill_search"] == "none" and cfg["update_skill_every_step"] == 50
    assert CIC.needs_reference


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
    with pytest.raises(ConfigError, match="valid choices: var, std, mean"):
        make(knn_rms_stat="max")
    with pytest.raises(ConfigError, match="valid choices: infonce, cic"):
        make(cpc_loss="nce")


def test_works_at_hidden_1024():
    cic = CIC(OBS, ACT, hidden_dim=1024)
    b = batch()
    b = Batch(b.obs, b.action, b.reward, b.discount, b.next_obs, {"skill": torch.rand(B, 64)})
    reward, _ = cic.update_and_reward(b, 0)
    assert_intrinsic_reward(reward, B, detached=False)
