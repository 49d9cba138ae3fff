"""APS against independent truths: the reward as URLB computes it (brute force, written out
here), purity of the out-of-batch reward, the task schedule, and the finetuning regression (a
known w recovered, fitted once, at the right step)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import (
    assert_backbone_updates_lower_the_loss,
    assert_intrinsic_reward,
    composed_agent,
    flat,
    random_batch,
    restore_into,
    skill_change_steps,
)

from selfref.agents.aps import APS
from selfref.agents.ddpg import DDPG
from selfref.errors import ConfigError
from selfref.replay import Batch, ReplayBuffer
from selfref.schema import method_config

OBS, ACT, B, SF = 5, 3, 32, 10


def unit_rows(n: int, g: torch.Generator) -> torch.Tensor:
    w = torch.randn(n, SF, generator=g)
    return w / w.norm(dim=1, keepdim=True)


def batch(seed: int = 0) -> Batch:
    return random_batch(OBS, ACT, B, seed, skill=lambda g: unit_rows(B, g))


def make(**kw) -> APS:
    torch.manual_seed(0)
    return APS(OBS, ACT, hidden_dim=32, **kw)


def urlb_entropy(reps: list[np.ndarray], k: int = 12, clip: float = 1e-4, avg: bool = True):
    """URLB's `PBE` with its `RMS` over successive batches, float64: pairwise distances of the raw
    features within the batch, the k smallest per row (itself at 0), flattened; RMS: M += δ·b/(n+b),
    n += b from M = 0, n = 1e-4; x / M (`rms(reward)[0]`, the mean); max(x − clip, 0); mean over
    the k (or the k-th only); log(x + 1)."""
    m, n, out = 0.0, 1e-4, []
    for rep in reps:
        rep = rep.astype(np.float64)
        d = np.sort(np.linalg.norm(rep[:, None, :] - rep[None, :, :], axis=-1), axis=1)[:, :k]
        x = (d if avg else d[:, -1:]).reshape(-1)
        m, n = m + (x.mean() - m) * x.size / (n + x.size), n + x.size
        x = np.maximum(x / m - clip, 0.0).reshape(len(rep), -1)
        out.append(np.log(x.mean(axis=1, keepdims=True) + 1.0))
    return out, m


def sf_term(rep: np.ndarray, w: np.ndarray) -> np.ndarray:
    return (w * rep / np.linalg.norm(rep, axis=1, keepdims=True)).sum(axis=1, keepdims=True)


def small(seed: int, rows: int = 16) -> Batch:
    return random_batch(OBS, ACT, rows, seed, skill=lambda g: unit_rows(rows, g))


@pytest.mark.parametrize("avg", [True, False])
def test_reward_is_urlbs_on_post_update_raw_features(avg):
    """Two successive updates: each reward is computed from φ(s′) after that update (URLB's
    `update_aps` then `compute_intr_reward`), the running mean carrying over."""
    aps = make(lr=1e-2, knn_avg=avg)  # a large step: pre- and post-update φ differ clearly
    rewards, reps, sfs = [], [], []
    for seed in (0, 1):
        b = small(seed)
        with torch.no_grad():
            pre = aps.phi(b.next_obs).numpy()
        reward, metrics = aps.update_and_reward(b, step=0)
        assert_intrinsic_reward(reward, 16)
        with torch.no_grad():
            reps.append(aps.phi(b.next_obs).numpy())
        rewards.append(reward.numpy())
        sfs.append(sf_term(reps[-1], b.extras["skill"].numpy()))
        # The loss: −mean w·φ̂(s′) of the features before the step.
        assert metrics["intr/aps_loss"] == pytest.approx(
            -sf_term(pre, b.extras["skill"].numpy()).mean(), rel=1e-4
        )
    ent, m = urlb_entropy(reps, avg=avg)
    for got, e, sf in zip(rewards, ent, sfs, strict=True):
        np.testing.assert_allclose(got, e + sf, rtol=1e-4, atol=1e-6)
    assert aps.rms is not None and aps.rms.mean.item() == pytest.approx(m, rel=1e-5)
    assert metrics["intr/aps_sf_reward"] == pytest.approx(sfs[-1].mean(), rel=1e-4)


def test_reward_after_update_false_uses_the_losss_forward_pass():
    aps, b = make(lr=1e-2, reward_after_update=False), small(0)
    with torch.no_grad():
        pre = aps.phi(b.next_obs).numpy()
    reward, _ = aps.update_and_reward(b, step=0)
    want = urlb_entropy([pre])[0][0] + sf_term(pre, b.extras["skill"].numpy())
    np.testing.assert_allclose(reward.numpy(), want, rtol=1e-4, atol=1e-6)


def test_negative_clip_is_no_clip_as_urlb():
    aps, b = make(knn_clip=-1.0), small(0)
    reward, _ = aps.update_and_reward(b, step=0)
    with torch.no_grad():
        rep = aps.phi(b.next_obs).numpy()
    want = urlb_entropy([rep], clip=0.0)[0][0] + sf_term(rep, b.extras["skill"].numpy())
    np.testing.assert_allclose(reward.numpy(), want, rtol=1e-4, atol=1e-6)


def test_compute_reward_is_pure_and_uses_the_current_running_mean():
    aps = make()
    aps.update_and_reward(small(0), step=0)
    before = {k: v.clone() for k, v in aps.state_dict().items()}
    b = small(3)
    reward = aps.compute_reward(b)
    torch.testing.assert_close(reward, aps.compute_reward(b))
    assert all(torch.equal(before[k], v) for k, v in aps.state_dict().items())
    with torch.no_grad():
        rep = aps.phi(b.next_obs).double().numpy()
    d = np.sort(np.linalg.norm(rep[:, None] - rep[None], axis=-1), axis=1)[:, :12]
    m = before["rms.mean"].item()
    want = np.log(np.maximum(d / m - 1e-4, 0.0).mean(axis=1, keepdims=True) + 1.0)
    want += sf_term(rep, b.extras["skill"].numpy())
    np.testing.assert_allclose(reward.numpy(), want, rtol=1e-4, atol=1e-6)


def test_compute_reward_with_reference_takes_neighbours_from_the_reference():
    aps = make()
    aps.update_and_reward(small(0), step=0)
    before = {k: v.clone() for k, v in aps.state_dict().items()}
    query, ref = small(5, rows=4), small(6)
    reward = aps.compute_reward(query, reference=ref)
    assert all(torch.equal(before[k], v) for k, v in aps.state_dict().items())
    with torch.no_grad():
        q = aps.phi(query.next_obs).double().numpy()
        r = aps.phi(ref.next_obs).double().numpy()
    m = before["rms.mean"].item()
    want = []
    for i in range(len(q)):  # the row itself at 0, then its 11 nearest reference rows
        d = np.array([0.0, *sorted(np.linalg.norm(q[i] - r[j]) for j in range(len(r)))[:11]])
        want.append(np.log(np.maximum(d / m - 1e-4, 0.0).mean() + 1.0))
    want = np.array(want)[:, None] + sf_term(q, query.extras["skill"].numpy())
    assert_intrinsic_reward(reward, 4)
    np.testing.assert_allclose(reward.numpy(), want, rtol=1e-4, atol=1e-6)


def test_defaults_are_the_configs_and_urlbs():
    cfg = composed_agent("aps")
    assert APS(OBS, ACT).cfg == method_config(cfg)  # the constructor's defaults are the config's
    assert (cfg["knn_k"], cfg["knn_avg"], cfg["knn_rms"], cfg["knn_clip"]) == (12, True, True, 1e-4)
    assert cfg["sf_dim"] == 10 and cfg["update_task_every_step"] == 5
    assert cfg["reward_after_update"] is True and cfg["num_init_steps"] == 4096
    assert APS.needs_reference


def test_update_aligns_features_with_task_and_leaves_critic_disjoint():
    aps = make()
    ag = DDPG(OBS, ACT, torch.device("cpu"), method=aps, hidden_dim=32)
    assert ag.skill_dim == SF and ag.actor.trunk[0].in_features == OBS + SF
    assert_backbone_updates_lower_the_loss(ag, aps, batch(), "intr/aps_loss", updates=20)


def test_task_is_a_unit_vector_resampled_exactly_every_5_steps():
    np.random.seed(0)
    aps = make()
    meta = aps.init_meta()
    assert meta["skill"].shape == (SF,) and meta["skill"].dtype == np.float32

    def unit(skill: np.ndarray) -> None:
        assert np.linalg.norm(skill) == pytest.approx(1.0, rel=1e-5)

    assert skill_change_steps(aps, meta, 30, unit) == [5, 10, 15, 20, 25, 30]


def test_fit_task_recovers_a_known_w_from_noisy_linear_rewards():
    aps = make()
    g = torch.Generator().manual_seed(1)
    next_obs = torch.randn(500, OBS, generator=g)
    w_true = torch.randn(SF, generator=g)
    with torch.no_grad():
        phi = aps.features(next_obs)
    reward = phi @ w_true[:, None] + 1e-3 * torch.randn(500, 1, generator=g)
    aps.fit_task(next_obs, reward)
    torch.testing.assert_close(aps.task, w_true / w_true.norm(), atol=2e-3, rtol=0)
    assert bool(aps.fitted)


def test_the_normal_equations_solve_the_same_least_squares_and_round_the_same_every_time():
    """The default solver's w equals lstsq's (float64 NumPy) to float32 precision, and is the
    same to the bit for copies of the data at 16 memory offsets (MKL's lstsq, URLB's call,
    gives up to 12 different roundings there, and others from one process to the next)."""
    g = torch.Generator().manual_seed(2)
    next_obs = torch.randn(400, OBS, generator=g)
    reward = torch.rand(400, 1, generator=g)
    results = set()
    for offset in range(16):
        aps = make()
        buf = torch.empty(400 * OBS + offset)
        moved = buf[offset:].view(400, OBS)
        moved.copy_(next_obs)
        aps.fit_task(moved, reward)
        results.add(aps.task.numpy().tobytes())
    assert len(results) == 1
    with torch.no_grad():
        phi = aps.features(next_obs).double().numpy()
    w = np.linalg.lstsq(phi, reward.double().numpy(), rcond=None)[0][:, 0]
    np.testing.assert_allclose(aps.task.numpy(), w / np.linalg.norm(w), rtol=0, atol=1e-5)
    urlb = make(task_solver="lstsq")
    urlb.fit_task(next_obs, reward)
    np.testing.assert_allclose(urlb.task.numpy(), aps.task.numpy(), rtol=0, atol=1e-5)
    with pytest.raises(ConfigError, match=r"unknown agent.task_solver 'qr'; valid choices: normal"):
        make(task_solver="qr")


def run_finetune(aps: APS, seed_steps: int, total: int, ep_len: int = 10):
    """The loop's order: add, finetune_step, end_episode. Returns the (next_obs, reward) of each
    transition acted at step s, recorded independently of the replay."""
    replay = ReplayBuffer(OBS, ACT, capacity=1000, extra_specs={"skill": ((SF,), np.float32)})
    rng = np.random.default_rng(0)
    obs, t, log, fit_steps = rng.normal(size=OBS).astype(np.float32), 0, [], []
    original = aps.fit_task

    def spy(*args):
        fit_steps.append(step)
        original(*args)

    aps.fit_task = spy  # type: ignore[method-assign]
    aps.start_finetune(seed_steps)
    for step in range(1, total + 1):
        reward = float(rng.normal())
        replay.add(obs, np.zeros(ACT, np.float32), reward, 1.0, **aps.init_meta())
        aps.finetune_step(replay, step)
        obs = rng.normal(size=OBS).astype(np.float32)
        log.append((obs, reward))
        t += 1
        if t == ep_len:
            replay.end_episode(obs)
            obs, t = rng.normal(size=OBS).astype(np.float32), 0
    return log, fit_steps


def test_finetune_fits_once_after_num_init_steps_post_seed_transitions():
    seed, n = 7, 25
    aps = make(num_init_steps=n)
    log, fit_steps = run_finetune(aps, seed, total=60)
    assert fit_steps == [seed + n + 1]
    # Independent regression on the transitions acted at steps seed .. seed + n − 1.
    next_obs = torch.as_tensor(np.stack([o for o, _ in log[seed : seed + n]]))
    reward = np.array([r for _, r in log[seed : seed + n]])[:, None]
    with torch.no_grad():
        phi = aps.features(next_obs).double().numpy()
    w = np.linalg.lstsq(phi, reward, rcond=None)[0][:, 0]
    np.testing.assert_allclose(aps.task.numpy(), w / np.linalg.norm(w), atol=1e-4)
    # From then on the agent acts with that w, in training and evaluation.
    np.testing.assert_array_equal(aps.init_meta()["skill"], aps.task.numpy())
    meta = aps.update_meta({"skill": np.zeros(SF, np.float32)}, 100, None)  # type: ignore[arg-type]
    np.testing.assert_array_equal(meta["skill"], aps.task.numpy())


def test_state_round_trip_keeps_the_fit_and_resume_does_not_refit():
    aps = make(num_init_steps=5)
    run_finetune(aps, 3, total=20)
    for _ in range(2):
        aps.update(batch(), 0)
    other = restore_into(aps, make(num_init_steps=5))
    assert bool(other.fitted) and int(other.start_row) == int(aps.start_row)
    torch.testing.assert_close(other.task, aps.task)
    other.start_finetune(3)  # a resume
    assert bool(other.fitted)
    torch.testing.assert_close(other.task, aps.task)
    torch.testing.assert_close(
        aps.update_and_reward(batch(1), 0)[0], other.update_and_reward(batch(1), 0)[0]
    )
    torch.testing.assert_close(flat(aps), flat(other))


def test_works_at_hidden_1024():
    aps = APS(OBS, ACT, hidden_dim=1024)
    reward, _ = aps.update_and_reward(batch(), 0)
    assert_intrinsic_reward(reward, B, detached=False)


def urlb_critic_sf_count(obs: int, act: int, h: int, sf: int) -> int:
    """URLB's CriticSF for states (agent/aps.py), counted by hand: trunk Linear(obs + sf + act,
    h) + LayerNorm(h) (the task is part of its obs), two heads Linear(h, h), Linear(h, sf)."""
    return ((obs + sf + act) * h + h) + 2 * h + 2 * ((h * h + h) + (h * sf + sf))


@pytest.mark.parametrize("hidden", [256, 1024])
@pytest.mark.parametrize("obs,act", [(24, 6), (78, 12)], ids=["walker", "quadruped"])
def test_the_critic_is_urlbs_critic_sf(obs: int, act: int, hidden: int):
    aps = APS(obs, act, hidden_dim=hidden)
    agent = DDPG(obs, act, torch.device("cpu"), method=aps, hidden_dim=hidden)
    want = urlb_critic_sf_count(obs, act, hidden, 10)
    assert sum(p.numel() for p in agent.critic.parameters()) == want
    assert sum(p.numel() for p in agent.critic_target.parameters()) == want
    # Q = w·ψ per head, ψ = Linear(h, sf)(ReLU(Linear(h, h)(trunk([s, w, a])))), by hand.
    g = torch.Generator().manual_seed(0)
    s, a = torch.randn(7, obs, generator=g), torch.rand(7, act, generator=g) * 2 - 1
    w = unit_rows(7, g)
    heads = agent.critic.heads
    with torch.no_grad():
        for p in heads.parameters():  # nonzero biases, so that they matter
            p.add_(torch.randn(p.shape, generator=g) * 0.1)
        f = agent.critic.trunk(torch.cat([s, w, a], dim=1))
        z = torch.relu(f @ heads.first.weight.T + heads.first.bias)
        for i in range(2):
            zi = z[:, i * hidden : (i + 1) * hidden]
            psi = zi @ heads.out_weight[i].T + heads.out_bias[i]
            torch.testing.assert_close(
                agent.critic(s, a, w)[i], (psi * w).sum(1, keepdim=True), atol=1e-5, rtol=1e-5
            )
    scalar = DDPG(obs, act, torch.device("cpu"), method=APS(obs, act, hidden, critic="task_input"),
                  hidden_dim=hidden)  # fmt: skip
    assert sum(p.numel() for p in scalar.critic.parameters()) == want - 2 * 9 * (hidden + 1)


def test_urlb_task_fit_refits_every_5_steps_past_num_init_steps_with_urlbs_lstsq():
    """`task_fit=urlb`: URLB's finetune.py calls `regress_meta` when global_step >
    num_init_steps and global_step % update_task_every_step == 0; its task is
    `torch.linalg.lstsq(reward, φ̂(obs))` on n-step replay rows, normalised."""
    aps = make(task_fit="urlb", num_init_steps=23, lstsq_batch_size=64)
    replay = ReplayBuffer(OBS, ACT, capacity=1000, extra_specs={"skill": ((SF,), np.float32)})
    rng = np.random.default_rng(0)
    sampled: list[Batch] = []
    original = replay.sample

    def spy(n, rng_=None):
        sampled.append(original(n, rng_))
        return sampled[-1]

    replay.sample = spy  # type: ignore[method-assign]
    aps.start_finetune(4)
    fits, obs = [], rng.normal(size=OBS).astype(np.float32)
    for step in range(1, 41):
        replay.add(obs, np.zeros(ACT, np.float32), float(rng.normal()), 1.0, **aps.init_meta())
        before = len(sampled)
        aps.finetune_step(replay, step)
        if len(sampled) > before:
            fits.append(step)
            b = sampled[-1]
            with torch.no_grad():
                rep = aps.features(b.obs)
            x = torch.linalg.lstsq(b.reward, rep).solution[: rep.size(1), :][0]  # URLB's call
            torch.testing.assert_close(aps.task, x / torch.norm(x), atol=1e-5, rtol=0)
            assert bool(aps.fitted)
            np.testing.assert_array_equal(aps.init_meta()["skill"], aps.task.numpy())
        obs = rng.normal(size=OBS).astype(np.float32)
        if step % 10 == 0:
            replay.end_episode(obs)
            obs = rng.normal(size=OBS).astype(np.float32)
    assert fits == [25, 30, 35, 40]
    with pytest.raises(ConfigError, match=r"unknown agent.task_fit 'often'; valid choices: once"):
        make(task_fit="often")
