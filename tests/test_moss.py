"""MOSS against independent truths: the explore/control schedule and its encoding in the skill
(sign and half), the reward as MOSS's code computes it (brute force, written out here), purity
of the out-of-batch reward, and the finetuning skill options (constant by default)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from helpers import (
    assert_intrinsic_reward,
    assert_shares_no_parameters,
    composed_agent,
    random_batch,
    restore_into,
)

from selfref.agents.ddpg import DDPG
from selfref.agents.moss import MOSS
from selfref.errors import ConfigError
from selfref.replay import Batch
from selfref.schema import method_config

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


def moss_code_reward(
    pairs: list[tuple[np.ndarray, np.ndarray]], k: int = 16, clip: float = 5e-4, avg: bool = True
):
    """MOSS's `particle_based_entropy(source=φ(s), target=φ(s′))` with `knn_rm`, `minus_mean`,
    over successive batches, in float64: distances ‖φ(s_i) − φ(s′_j)‖ for every j of the batch,
    the k smallest per row, flattened; `running_stats`: mean += δ·b/(n+b), var = (var·n +
    var₀(x)·b + δ²·n·b/(n+b))/(n+b) (jnp.var: population), n += b, from 0, 1, 1e-4; then
    (x − mean)/var (its `std` is var); max(x − clip, 0); mean over the k; log(x + 1)."""
    m, v, n, out = 0.0, 1.0, 1e-4, []
    for src, tgt in pairs:
        src, tgt = src.astype(np.float64), tgt.astype(np.float64)
        d = np.sort(np.linalg.norm(src[:, None, :] - tgt[None, :, :], axis=-1), axis=1)[:, :k]
        x = (d if avg else d[:, -1:]).reshape(-1)
        b, delta = x.size, x.mean() - m
        m, v, n = (
            m + delta * b / (n + b),
            (v * n + x.var() * b + delta**2 * n * b / (n + b)) / (n + b),
            n + b,
        )
        x = np.maximum((x - m) / v - clip, 0.0).reshape(len(src), -1)
        out.append(np.log(x.mean(axis=1, keepdims=True) + 1.0))
    return out, (m, v)


def phis(moss: MOSS, b: Batch) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        return moss.state_net(b.obs).numpy(), moss.state_net(b.next_obs).numpy()


@pytest.mark.parametrize("mode", ["sign", "half"])
def test_reward_is_moss_codes_entropy_on_pre_update_features_negated_in_control_mode(mode):
    """Two successive updates: each reward compares φ(s) with the batch's φ(s′), both from the
    state net before that update; running mean and variance carry over between batches."""
    moss = make(skill_mode=mode, lr=1e-2)  # a large step: pre- and post-update φ differ clearly
    skill, control = mixed_skills(mode)
    sign = np.where(control, -1.0, 1.0)[:, None]
    rewards, pairs = [], []
    for seed in (0, 1):
        b = batch(skill, seed)
        pairs.append(phis(moss, b))  # before this update
        reward, metrics = moss.update_and_reward(b, step=0)
        assert_intrinsic_reward(reward, B)
        rewards.append(reward.numpy())
    expected, (m, v) = moss_code_reward(pairs)
    for got, want in zip(rewards, expected, strict=True):
        np.testing.assert_allclose(got, want * sign, rtol=1e-4, atol=1e-6)
    assert moss.rms is not None
    np.testing.assert_allclose([moss.rms.mean.item(), moss.rms.var.item()], [m, v], rtol=1e-4)
    reward = torch.as_tensor(rewards[1])
    assert (reward[torch.as_tensor(control)] <= 0).all() and (reward[~control] >= 0).all()
    assert metrics["intr/moss_control_frac"] == pytest.approx(0.5)
    assert "intr/moss_loss" in metrics


def test_kth_neighbour_variant_and_cic_style_switches():
    skill, control = mixed_skills("sign")
    sign = np.where(control, -1.0, 1.0)[:, None]
    moss, b = make(knn_avg=False), batch(skill)
    pair = phis(moss, b)
    reward, _ = moss.update_and_reward(b, step=0)
    want = moss_code_reward([pair], avg=False)[0][0] * sign
    np.testing.assert_allclose(reward.numpy(), want, rtol=1e-4, atol=1e-6)
    # knn_source=next_obs: φ(s′) against φ(s′) (CIC's pairing), the row itself at 0.
    moss = make(knn_source="next_obs")
    _, nxt = phis(moss, b)
    reward, _ = moss.update_and_reward(b, step=0)
    want = moss_code_reward([(nxt, nxt)])[0][0] * sign
    np.testing.assert_allclose(reward.numpy(), want, rtol=1e-4, atol=1e-6)


def test_compute_reward_is_pure_and_uses_the_current_statistics():
    skill, control = mixed_skills("sign")
    moss = make()
    moss.update_and_reward(batch(skill, 0), step=0)
    before = {k: v.clone() for k, v in moss.state_dict().items()}
    b = batch(skill, 4)
    reward = moss.compute_reward(b)
    torch.testing.assert_close(reward, moss.compute_reward(b))
    assert all(torch.equal(before[k], v) for k, v in moss.state_dict().items())
    src, tgt = (x.astype(np.float64) for x in phis(moss, b))
    d = np.sort(np.linalg.norm(src[:, None] - tgt[None], axis=-1), axis=1)[:, :16]
    m, v = before["rms.mean"].item(), before["rms.var"].item()
    want = np.log(np.maximum((d - m) / v - 5e-4, 0.0).mean(axis=1, keepdims=True) + 1.0)
    want *= np.where(control, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(reward.numpy(), want, rtol=1e-4, atol=1e-6)


def test_compute_reward_with_reference_measures_against_the_reference_next_states():
    skill, control = mixed_skills("sign")
    moss = make()
    moss.update_and_reward(batch(skill, 0), step=0)
    before = {k: v.clone() for k, v in moss.state_dict().items()}
    query = random_batch(OBS, ACT, 5, 9, skill=skill[:5])
    ref = batch(skill, 10)
    reward = moss.compute_reward(query, reference=ref)
    assert all(torch.equal(before[k], v) for k, v in moss.state_dict().items())
    src, tgt = (x.astype(np.float64) for x in phis(moss, query))
    ref_tgt = phis(moss, ref)[1].astype(np.float64)
    m, v = before["rms.mean"].item(), before["rms.var"].item()
    want = []
    for i in range(5):  # its own φ(s′), then the 15 nearest φ(s′) of the reference
        own = np.linalg.norm(src[i] - tgt[i])
        d = sorted([own, *sorted(np.linalg.norm(src[i] - t) for t in ref_tgt)[:15]])
        z = np.maximum((np.array(d) - m) / v - 5e-4, 0.0)
        want.append(np.log(z.mean() + 1.0) * (-1.0 if control[i] else 1.0))
    assert_intrinsic_reward(reward, 5)
    np.testing.assert_allclose(reward.numpy()[:, 0], want, rtol=1e-4, atol=1e-6)


def test_update_through_the_backbone_is_disjoint_from_the_critic():
    moss = make()
    ag = DDPG(OBS, ACT, torch.device("cpu"), method=moss, hidden_dim=32)
    before = copy.deepcopy(list(moss.parameters()))
    ag.update(batch(mixed_skills("sign")[0]), step=10, reward_free=True)
    assert any(not torch.equal(a, p) for a, p in zip(before, moss.parameters(), strict=True))
    assert_shares_no_parameters(ag.critic, moss)


def test_finetuning_default_is_moss_readme_constant_skill():
    """MOSS's README finetunes with `agent.search_mode=constant`: `constant_fixed_skill`, 0.5 in
    every dimension whatever the skill mode, kept for the whole run; no search."""
    assert MOSS(OBS, ACT).cfg.skill_search == "constant"
    for mode in ("sign", "half"):
        moss = make(skill_mode=mode)
        moss.start_finetune(100)
        assert not moss.searching
        meta = moss.init_meta()
        np.testing.assert_array_equal(meta["skill"], np.full(Z, 0.5, np.float32))
        assert moss.update_meta(meta, 50, None) is meta  # type: ignore[arg-type]
        moss.observe_episode(meta, 3.0)
        np.testing.assert_array_equal(moss.init_meta()["skill"], np.full(Z, 0.5, np.float32))


def test_defaults_are_the_configs_and_moss_codes():
    cfg = composed_agent("moss")
    assert MOSS(OBS, ACT).cfg == method_config(cfg)  # the constructor's defaults are the config's
    # MOSS's conf/intrinsic/multimodal_cic.yaml and particle_based_entropy / update_batch.
    assert (cfg["knn_k"], cfg["knn_avg"], cfg["knn_rms"], cfg["knn_clip"]) == (16, True, True, 5e-4)
    assert (cfg["minus_mean"], cfg["knn_rms_stat"], cfg["knn_source"]) == (True, "var", "obs")
    assert cfg["reward_after_update"] is False and cfg["temperature"] == 0.5
    assert cfg["skill_search"] == "constant" and cfg["update_skill_every_step"] == 50
    assert MOSS.needs_reference


def test_grid_search_alternates_modes_and_keeps_the_best_episode():
    moss = make(skill_search="grid", search_size=4)
    assert moss.searching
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
    with pytest.raises(ConfigError, match="valid choices: obs, next_obs"):
        make(knn_source="action")
