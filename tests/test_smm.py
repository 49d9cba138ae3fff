"""SMM against independent truths: the reward recomputed by hand, the skill schedule and the
finetuning choice (try each skill once after the seed steps, keep the best) on synthetic returns."""

from __future__ import annotations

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
    restore_into,
)

from selfref.agents.ddpg import DDPG
from selfref.agents.smm import SMM
from selfref.replay import Batch

OBS, ACT, B, K, CODE = 5, 3, 32, 4, 8


def batch(seed: int = 0) -> Batch:
    return random_batch(OBS, ACT, B, seed, skill=one_hot_skills(K, B))


def method(**kw) -> SMM:
    torch.manual_seed(0)
    return SMM(OBS, ACT, hidden_dim=32, vae_hidden_dim=16, code_dim=CODE, **kw)


def test_reward_is_weighted_sum_of_reconstruction_log_prior_and_cross_entropy():
    coefs = dict(state_ent_coef=0.5, latent_ent_coef=2.0, latent_cond_ent_coef=-1.5)
    smm, b = method(vae_beta=0.5, **coefs), batch()
    x = torch.cat([b.obs, b.extras["skill"]], dim=1)
    torch.manual_seed(7)
    eps = torch.randn(B, CODE)  # the method's only random draw: the VAE's noise
    with torch.no_grad():
        h = smm.vae["enc"](x)
        mu, logvar = h[:, :CODE], h[:, CODE:]
        recon = smm.vae["dec"](mu + eps * torch.exp(logvar / 2))
        logits = smm.discriminator(b.obs)
    expected = torch.empty(B, 1)
    for i in range(B):
        z = int(b.extras["skill"][i].argmax())
        h_s_z = ((x[i] - recon[i]) ** 2).sum()
        h_z_s = -(logits[i, z] - torch.log(torch.exp(logits[i]).sum()))
        expected[i, 0] = 0.5 * h_s_z + 2.0 * math.log(K) - 1.5 * h_z_s
    kl = (-0.5 * (1 + logvar - mu**2 - logvar.exp()).sum(1)).mean()
    torch.manual_seed(7)
    reward, metrics = smm.update_and_reward(b, step=0)
    assert_intrinsic_reward(reward, B)
    torch.testing.assert_close(reward, expected, rtol=1e-5, atol=1e-4)
    mse = ((x - recon) ** 2).mean()
    assert metrics["intr/smm_vae_loss"] == pytest.approx((0.5 * kl + mse).item(), rel=1e-5)
    ce = torch.nn.functional.cross_entropy(logits, b.extras["skill"].argmax(1))
    assert metrics["intr/smm_disc_loss"] == pytest.approx(ce.item(), rel=1e-5)


def test_update_through_backbone_steps_vae_and_discriminator_only():
    smm = method()
    agent = DDPG(OBS, ACT, torch.device("cpu"), method=smm, hidden_dim=32)
    assert agent.critic.trunk[0].in_features == OBS + K + ACT
    vae0, disc0 = flat(smm.vae), flat(smm.discriminator)
    metrics = agent.update(batch(), step=10, reward_free=True)
    assert all(np.isfinite(v) for v in metrics.values())
    assert {"intr/smm_vae_loss", "intr/smm_disc_loss", "intr/smm_state_ent"} <= metrics.keys()
    assert not torch.equal(vae0, flat(smm.vae))
    assert not torch.equal(disc0, flat(smm.discriminator))
    assert_shares_no_parameters(agent.critic, smm)
    assert_intrinsic_reward(smm.compute_reward(batch(1)), B)


def test_pretraining_skill_is_one_hot_and_kept_for_the_whole_episode():
    smm = method()
    np.random.seed(0)
    seen = set()
    for _ in range(40):  # one init_meta per episode
        meta = smm.init_meta()
        assert meta["skill"].shape == (K,) and meta["skill"].dtype == np.float32
        assert meta["skill"].sum() == 1.0 and set(np.unique(meta["skill"])) == {0.0, 1.0}
        for step in range(0, 300, 7):
            assert smm.update_meta(meta, step, None) is meta  # type: ignore[arg-type]
        seen.add(int(meta["skill"].argmax()))
    assert seen == set(range(K))


def run_episodes(smm: SMM, returns: dict[int, float], n: int, length: int, start: int) -> int:
    """Training episodes as the loop drives them; the return depends only on the skill."""
    step = start
    for _ in range(n):
        meta = smm.init_meta()
        if step >= smm.num_seed_steps:  # no side effects: evaluation calls it too
            np.testing.assert_array_equal(smm.init_meta()["skill"], meta["skill"])
        for _ in range(length):
            step += 1
            smm.finetune_step(None, step)  # type: ignore[arg-type]
        smm.observe_episode(meta, returns[int(meta["skill"].argmax())])
    return step


def test_finetuning_tries_each_skill_after_the_seed_steps_and_keeps_the_best():
    smm = method()
    smm.start_finetune(num_seed_steps=2500)  # seed episodes start at 0, 1000, 2000
    np.random.seed(0)
    step = run_episodes(smm, {0: 1e9, 1: 1e9, 2: 1e9, 3: 1e9}, 3, 1000, 0)
    assert smm.ft_returns.isnan().all()  # episodes begun in the seed phase (random actions) ignored
    tried = []
    for _ in range(K):
        tried.append(int(smm.init_meta()["skill"].argmax()))
        step = run_episodes(smm, {0: 10.0, 1: 40.0, 2: 25.0, 3: 5.0}, 1, 1000, step)
    assert tried == [0, 1, 2, 3]  # each skill once, in turn
    assert smm.skill_choice() == 1
    torch.testing.assert_close(smm.ft_returns, torch.tensor([10.0, 40.0, 25.0, 5.0]))
    run_episodes(smm, {0: 99.0, 1: 0.0, 2: 0.0, 3: 0.0}, 5, 1000, step)
    assert int(smm.init_meta()["skill"].argmax()) == 1  # fixed for the rest of finetuning


def test_search_without_seed_steps_ties_and_resume():
    smm = method()
    smm.start_finetune(num_seed_steps=0)
    step = run_episodes(smm, {0: 3.0, 1: 7.0, 2: 7.0, 3: 1.0}, 2, 250, 0)
    assert (~smm.ft_returns.isnan()).tolist() == [True, True, False, False]
    # A checkpoint mid-search: the restored method continues where it stopped.
    resumed = restore_into(smm, method())
    resumed.start_finetune(num_seed_steps=0)
    assert int(resumed.init_meta()["skill"].argmax()) == 2
    run_episodes(resumed, {0: 3.0, 1: 7.0, 2: 7.0, 3: 1.0}, 2, 250, step)
    assert resumed.skill_choice() == 1  # ties: the first skill with the best return


def test_full_state_round_trip_includes_optimizers():
    assert_round_trip(method(), method, batch, 5, torch_seed=5)


def test_the_encoders_mu_and_log_var_layers_are_initialised_as_urlbs_two_layers():
    """URLB's VAE has enc_mu and enc_logvar, Linear(150, code_dim) each with weight_init
    (orthogonal rows, zero bias); the fused layer's two blocks must be orthogonal each, and
    independent of each other (one orthogonal (2·code, 150) matrix would make them
    orthogonal to each other too)."""
    smm = SMM(24, 6)
    w, b = smm.vae["enc"][-1].weight, smm.vae["enc"][-1].bias
    c = smm.code_dim
    assert w.shape == (2 * c, 150)
    eye = torch.eye(c)
    torch.testing.assert_close(w[:c] @ w[:c].T, eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(w[c:] @ w[c:].T, eye, atol=1e-5, rtol=0)
    assert (w[:c] @ w[c:].T).abs().max() > 0.05  # not one orthogonal matrix
    assert torch.count_nonzero(b) == 0
