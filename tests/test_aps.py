"""APS against independent truths: the reward formula recomputed by brute force, the task
schedule, and the finetuning regression (a known w recovered, fitted once, at the right step)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import (
    assert_backbone_updates_lower_the_loss,
    assert_intrinsic_reward,
    brute_entropy,
    flat,
    random_batch,
    restore_into,
    skill_change_steps,
)

from selfref.agents.aps import APS
from selfref.agents.ddpg import DDPG
from selfref.replay import Batch, ReplayBuffer

OBS, ACT, B, SF = 5, 3, 32, 10


def unit_rows(n: int, g: torch.Generator) -> torch.Tensor:
    w = torch.randn(n, SF, generator=g)
    return w / w.norm(dim=1, keepdim=True)


def batch(seed: int = 0) -> Batch:
    return random_batch(OBS, ACT, B, seed, skill=lambda g: unit_rows(B, g))


def make(**kw) -> APS:
    torch.manual_seed(0)
    return APS(OBS, ACT, hidden_dim=32, **kw)


def test_reward_is_entropy_of_raw_features_plus_task_dot_normalised_features():
    aps, b = make(), batch()
    with torch.no_grad():
        rep = aps.phi(b.next_obs).numpy()
    w = b.extras["skill"].numpy()
    sf = (w * rep / np.linalg.norm(rep, axis=1, keepdims=True)).sum(axis=1, keepdims=True)
    expected = brute_entropy(rep, k=12, clip=1e-4) + sf
    reward, metrics = aps.update_and_reward(b, step=0)
    assert_intrinsic_reward(reward, B)
    np.testing.assert_allclose(reward.numpy(), expected, rtol=1e-4, atol=1e-5)
    # The loss: −mean w·φ(s′)/‖φ(s′)‖, before the step.
    assert metrics["intr/aps_loss"] == pytest.approx(-sf.mean(), rel=1e-4)
    assert metrics["intr/aps_sf_reward"] == pytest.approx(sf.mean(), rel=1e-4)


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
