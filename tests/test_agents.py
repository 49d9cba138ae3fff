"""DDPG backbone and RND against independent truths (hand-written formulas, fixed batches)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from helpers import assert_critic_step_leaves_method_grads

from selfref.agents import RND, make_agent
from selfref.agents.base import RunningMeanStd, URLMethod
from selfref.agents.ddpg import DDPG, noisy_action
from selfref.replay import Batch

OBS, ACT, B = 5, 3, 64
DDPG_CFG = dict(
    hidden_dim=32, lr=1e-3, critic_target_tau=0.01, stddev_schedule=0.2, stddev_clip=0.3
)


def batch(seed: int = 0, extras: dict | None = None) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(B, OBS, generator=g),
        action=torch.rand(B, ACT, generator=g) * 2 - 1,
        reward=torch.rand(B, 1, generator=g),
        discount=torch.full((B, 1), 0.99**3),
        next_obs=torch.randn(B, OBS, generator=g),
        extras=extras or {},
        next_extras=extras or {},
    )


def agent(name: str = "ddpg", **kw) -> DDPG:
    torch.manual_seed(0)
    return make_agent(name, OBS, ACT, torch.device("cpu"), DDPG_CFG, kw, num_expl_steps=0)


def flat(module: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in module.parameters()])


def test_noisy_action_is_clipped_and_bounded():
    mu = torch.zeros(10000, 2)
    a = noisy_action(mu, std=1.0, clip=0.3)
    assert a.abs().max() <= 0.3 + 1e-6
    b = noisy_action(torch.full((1000, 2), 0.95), std=1.0, clip=None)
    assert b.max() <= 1.0 and b.min() >= -1.0


def test_update_changes_parameters_and_target_is_polyak_average():
    ag = agent()
    actor0, critic0, target0 = flat(ag.actor), flat(ag.critic), flat(ag.critic_target)
    metrics = ag.update(batch(), step=10, reward_free=False)
    assert all(np.isfinite(v) for v in metrics.values())
    assert not torch.equal(actor0, flat(ag.actor))
    assert not torch.equal(critic0, flat(ag.critic))
    expected = (1 - 0.01) * target0 + 0.01 * flat(ag.critic)
    torch.testing.assert_close(flat(ag.critic_target), expected)


def td_error(ag: DDPG, b: Batch) -> float:
    with torch.no_grad():
        torch.manual_seed(123)
        next_a = noisy_action(ag.actor(b.next_obs), 0.2, 0.3)
        target = b.reward + b.discount * ag.critic_target(b.next_obs, next_a).min(0).values
        q = ag.critic(b.obs, b.action)
        return float(((q - target) ** 2).mean())


def test_repeated_updates_lower_td_error_on_a_fixed_batch():
    ag = agent()
    b = batch()
    before = td_error(ag, b)
    for _ in range(200):
        ag.update_critic(b, b.reward, None, step=10)
    assert td_error(ag, b) < 0.2 * before


def test_actor_update_increases_q_and_leaves_critic_untouched():
    ag = agent()
    b = batch()
    critic0 = flat(ag.critic)
    with torch.no_grad():
        q0 = ag.critic(b.obs, ag.actor(b.obs)).min(0).values.mean()
    for _ in range(50):
        ag.update_actor(b.obs, None, step=10)
    with torch.no_grad():
        q1 = ag.critic(b.obs, ag.actor(b.obs)).min(0).values.mean()
    assert q1 > q0
    assert torch.equal(critic0, flat(ag.critic))
    assert all(p.grad is None for p in ag.critic.parameters())


def test_act_respects_seed_phase_bounds_and_eval_determinism():
    ag = make_agent("ddpg", OBS, ACT, torch.device("cpu"), DDPG_CFG, {}, num_expl_steps=100)
    obs = np.random.randn(OBS).astype(np.float32)
    # Seed phase: uniform on [-1, 1] whatever the policy (mean 0, variance 1/3), for one state.
    np.random.seed(0)
    seeded = np.stack([ag.act(obs, {}, step=0, eval_mode=False) for _ in range(4000)])
    assert seeded.shape == (4000, ACT) and np.all(np.abs(seeded) <= 1)
    assert np.abs(seeded.mean(0)).max() < 0.05 and np.abs(seeded.var(0) - 1 / 3).max() < 0.03
    # Evaluation: the actor's mean, tanh of its last layer, with no noise.
    e1, e2 = ag.act(obs, {}, 500, True), ag.act(obs, {}, 500, True)
    np.testing.assert_array_equal(e1, e2)
    with torch.no_grad():
        x = torch.as_tensor(obs)[None]
        mean = torch.tanh(ag.actor.policy(ag.actor.trunk(x)))[0].numpy()
    np.testing.assert_allclose(e1, mean, rtol=1e-6, atol=1e-7)
    # After the seed phase a training action is the mean plus N(0, 0.2²) noise (DDPG_CFG). At
    # the zero state a fresh actor's mean is 0 (zero biases, LayerNorm of zeros is zeros), so
    # the clamp to [-1, 1] lies 5σ away and does not bend the spread.
    zero = np.zeros(OBS, np.float32)
    np.testing.assert_array_equal(ag.act(zero, {}, 500, True), np.zeros(ACT, np.float32))
    torch.manual_seed(0)
    noisy = np.stack([ag.act(zero, {}, 500, False) for _ in range(4000)])
    assert np.abs(noisy.mean(0)).max() < 0.02 and np.abs(noisy.std(0) - 0.2).max() < 0.01


def test_init_from_pretrained_copies_actor_and_critic_trunk_only():
    """URLB's `init_from`: actor and critic trunk copied; Q heads fresh; the target critic, built
    before the copy, keeps its fresh weights (`critic_target=True` syncs it instead)."""
    pre = agent("rnd")
    for p in pre.critic.parameters():
        p.data.add_(1.0)
    for sync in (False, True):
        fine = agent("rnd")
        target0 = flat(fine.critic_target).clone()
        fine.init_from_pretrained(pre.snapshot_state_dict(), critic_target=sync)
        torch.testing.assert_close(flat(fine.actor), flat(pre.actor))
        torch.testing.assert_close(flat(fine.critic.trunk), flat(pre.critic.trunk))
        assert not torch.allclose(flat(fine.critic.heads), flat(pre.critic.heads))
        if sync:
            torch.testing.assert_close(flat(fine.critic_target), flat(fine.critic))
        else:
            torch.testing.assert_close(flat(fine.critic_target), target0)
    fine = agent("rnd")
    trunk0 = flat(fine.critic.trunk).clone()
    fine.init_from_pretrained(pre.snapshot_state_dict(), critic=False)
    torch.testing.assert_close(flat(fine.critic.trunk), trunk0)
    whole = agent("rnd")  # init.critic_heads: Algorithm 1's φ ← φ_PT, the heads included
    target0 = flat(whole.critic_target).clone()
    whole.init_from_pretrained(pre.snapshot_state_dict(), critic_heads=True)
    torch.testing.assert_close(flat(whole.critic), flat(pre.critic))
    torch.testing.assert_close(flat(whole.critic_target), target0)


def test_init_from_pretrained_copies_protorl_whole_critic_and_method_on_request():
    pre = agent("proto")
    for p in [*pre.critic.parameters(), *pre.method.parameters()]:
        p.data.add_(1.0)
    fine = agent("proto")
    fine.init_from_pretrained(pre.snapshot_state_dict())
    torch.testing.assert_close(flat(fine.critic), flat(pre.critic))  # heads too (URLB's Proto)
    torch.testing.assert_close(flat(fine.method), flat(pre.method))
    fresh = agent("proto")
    method0 = flat(fresh.method).clone()
    fresh.init_from_pretrained(pre.snapshot_state_dict(), method=False)
    torch.testing.assert_close(flat(fresh.method), method0)


def urlb_parameter_count(obs: int, act: int, h: int) -> tuple[int, int]:
    """URLB's states networks (agent/ddpg.py, obs_type=states), counted by hand: actor = trunk
    Linear(obs, h) + LayerNorm(h), Linear(h, h), Linear(h, act); critic = trunk
    Linear(obs + act, h) + LayerNorm(h), and two heads Linear(h, h), Linear(h, 1)."""
    actor = (obs * h + h) + 2 * h + (h * h + h) + (h * act + act)
    critic = ((obs + act) * h + h) + 2 * h + 2 * ((h * h + h) + (h + 1))
    return actor, critic


def test_urlb_formula_reproduces_the_published_walker_count():
    assert urlb_parameter_count(24, 6, 256) == (74_246, 140_546)  # URL_FACTS


@pytest.mark.parametrize("hidden", [256, 1024])
@pytest.mark.parametrize(
    "obs,act", [(24, 6), (78, 12), (55, 9), (4, 2)], ids=["walker", "quadruped", "jaco", "maze"]
)
def test_actor_and_critic_have_urlbs_parameter_count(obs: int, act: int, hidden: int):
    ag = DDPG(obs, act, torch.device("cpu"), hidden_dim=hidden)
    actor, critic = urlb_parameter_count(obs, act, hidden)
    assert sum(p.numel() for p in ag.actor.parameters()) == actor
    assert sum(p.numel() for p in ag.critic.parameters()) == critic
    assert sum(p.numel() for p in ag.critic_target.parameters()) == critic


class Skilled(URLMethod):
    """A minimal method with skills, to check the conditioning path without a real method."""

    name = "skilled"
    skill_dim = 4

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def compute_reward(self, b: Batch, reference: Batch | None = None) -> torch.Tensor:
        return b.extras["skill"][:, :1] * 0 + 1.0

    def update_and_reward(self, b: Batch, step: int) -> tuple[torch.Tensor, dict[str, float]]:
        return self.compute_reward(b), {}


def test_skill_is_an_extra_input_to_actor_and_critic():
    ag = DDPG(OBS, ACT, torch.device("cpu"), method=Skilled(), hidden_dim=32)
    assert ag.actor.trunk[0].in_features == OBS + 4
    assert ag.critic.trunk[0].in_features == OBS + 4 + ACT
    skill = torch.eye(4)[torch.randint(0, 4, (B,))]
    metrics = ag.update(batch(extras={"skill": skill}), step=10, reward_free=True)
    assert metrics["train/intr_reward"] == pytest.approx(1.0)
    a = ag.act(np.zeros(OBS, np.float32), {"skill": np.eye(4, dtype=np.float32)[0]}, 10, True)
    assert a.shape == (ACT,)


# ------------------------------------------------------------------------------------------- RND
def test_running_mean_std_follows_urlbs_rms_recursion():
    """URLB's utils.RMS, written out: M ← M + δ·b/(n+b); S ← (S·n + var_unbiased·b + δ²·n·b/(n+b))
    /(n+b); n ← n + b, from M = 0, S = 1, n = 1e-4."""
    rms = RunningMeanStd((1,))
    m, var, n = 0.0, 1.0, 1e-4
    for size, scale, shift in ((50, 1.0, 0.0), (20, 3.0, 2.0), (80, 0.5, -1)):
        x = torch.randn(size, 1) * scale + shift
        rms.update(x)
        xs = x.double().flatten().tolist()
        mean = sum(xs) / size
        unbiased = sum((v - mean) ** 2 for v in xs) / (size - 1)
        delta = mean - m
        m, var = (
            m + delta * size / (n + size),
            (var * n + unbiased * size + delta**2 * n * size / (n + size)) / (n + size),
        )
        n += size
        assert rms.mean.item() == pytest.approx(m, rel=1e-5)
        assert rms.var.item() == pytest.approx(var, rel=1e-5)
        assert rms.count.item() == pytest.approx(n)


def _urlb_rnd_reward(rnd: RND, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """URLB's RND reward of states x on a fresh module, written out: BatchNorm with the batch's
    statistics (biased variance, ε 1e-5), clamp ±5, squared error averaged over the
    representation, over √S of the ε-prior RMS after this batch (unbiased batch variance)."""
    xhat = ((x - x.mean(0)) / torch.sqrt(x.var(0, unbiased=False) + 1e-5)).clamp(-5, 5)
    with torch.no_grad():
        err = ((rnd.predictor(xhat) - rnd.target(xhat)) ** 2).mean(-1, keepdim=True)
    eps, n = 1e-4, x.shape[0]
    var = (1.0 * eps + err.var(unbiased=True) * n + (err.mean() ** 2) * eps * n / (eps + n)) / (
        eps + n
    )
    return err / (var.sqrt() + 1e-8), err


def test_rnd_reward_is_normalised_prediction_error_of_the_state_s():
    torch.manual_seed(0)
    rnd = RND(OBS, ACT, hidden_dim=32, rep_dim=16)
    b = batch()
    expected, err = _urlb_rnd_reward(rnd, b.obs)  # s, not s′ (URLB trains and scores obs)
    reward, metrics = rnd.update_and_reward(b, step=0)
    assert reward.shape == (B, 1) and torch.isfinite(reward).all()
    torch.testing.assert_close(reward, expected, rtol=1e-4, atol=1e-6)
    assert metrics["intr/rnd_loss"] == pytest.approx(err.mean().item(), rel=1e-5)
    wrong, _ = _urlb_rnd_reward(RND(OBS, ACT, hidden_dim=32, rep_dim=16), b.next_obs)
    assert not torch.allclose(reward, wrong, rtol=1e-2)


def test_rnd_reward_after_update_is_urlbs_second_pass():
    torch.manual_seed(0)
    one, two = RND(OBS, ACT, hidden_dim=32, rep_dim=16), None
    two = copy.deepcopy(one)
    two.reward_after_update = True
    b = batch()
    r1, _ = one.update_and_reward(b, 0)
    r2, _ = two.update_and_reward(b, 0)
    expected, _ = _urlb_rnd_reward(two, b.obs)  # the updated predictor on the same states
    torch.testing.assert_close(r2, expected, rtol=1e-4, atol=1e-6)
    assert not torch.allclose(r1, r2)


def test_rnd_out_of_batch_reward_uses_running_statistics_and_changes_nothing():
    """A motionless rollout (one state repeated) must score clearly below a spread one: the
    batch's own BatchNorm statistics would standardise both alike."""
    torch.manual_seed(0)
    rnd = RND(OBS, ACT, hidden_dim=32, rep_dim=16)
    for seed in range(50):  # running statistics of the replay's distribution, N(0, 1)
        rnd.update_and_reward(batch(seed), 0)
    state = copy.deepcopy(rnd.state_dict())
    n = 256
    spread = torch.randn(n, OBS, generator=torch.Generator().manual_seed(99)) * 3.0
    still = torch.zeros(n, OBS)  # the replay's most familiar state, held for a whole rollout

    def rollout(obs: torch.Tensor) -> Batch:
        return Batch(obs, torch.zeros(n, ACT), torch.zeros(n, 1), torch.ones(n, 1), obs, {}, {})

    r_spread, r_still = rnd.compute_reward(rollout(spread)), rnd.compute_reward(rollout(still))
    assert r_still.mean() < 0.5 * r_spread.mean()
    # By hand: the running BatchNorm statistics and the running error std.
    bn = rnd.normalize
    xhat = ((spread - bn.running_mean) / torch.sqrt(bn.running_var + 1e-5)).clamp(-5, 5)
    with torch.no_grad():
        err = ((rnd.predictor(xhat) - rnd.target(xhat)) ** 2).mean(-1, keepdim=True)
    torch.testing.assert_close(r_spread, err / (rnd.error_rms.var.sqrt() + 1e-8))
    for key, value in rnd.state_dict().items():
        torch.testing.assert_close(value, state[key])


def test_rnd_update_trains_predictor_not_target_and_reward_has_no_grad():
    ag = agent("rnd", rep_dim=16)
    rnd = ag.method
    assert isinstance(rnd, RND)
    pred0, targ0 = flat(rnd.predictor), flat(rnd.target)
    b = batch()
    errors = []
    for _ in range(30):
        reward, _ = rnd.update_and_reward(b, 0)
        assert not reward.requires_grad
        errors.append(rnd.prediction_error(b.obs).mean().item())
    assert not torch.equal(pred0, flat(rnd.predictor))
    assert torch.equal(targ0, flat(rnd.target))
    assert errors[-1] < errors[0]
    # Through the backbone: the critic's update gets no gradient path into RND's networks.
    critic_params = set(map(id, ag.critic.parameters()))
    assert not critic_params & set(map(id, rnd.parameters()))
    # (copies of the grads: autograd accumulates into p.grad in place)
    assert_critic_step_leaves_method_grads(ag, rnd, b)


def test_full_state_dict_round_trip_includes_optimizer():
    a = agent("rnd", rep_dim=16)
    for _ in range(3):
        a.update(batch(), 10, reward_free=True)
    b = agent("rnd", rep_dim=16)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    torch.manual_seed(5)
    ma = a.update(batch(1), 10, reward_free=True)
    torch.manual_seed(5)
    mb = b.update(batch(1), 10, reward_free=True)
    assert ma == mb
    torch.testing.assert_close(flat(a.actor), flat(b.actor))
    torch.testing.assert_close(flat(a.method), flat(b.method))


def test_the_backbone_does_not_import_the_add_on():
    import subprocess
    import sys

    code = (
        "import sys, selfref.agents; "
        "print(sorted(m for m in sys.modules if m.startswith('selfref.sr')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


class GivenU:
    """The smallest add-on: u itself is the input (no per-network module), one row per state."""

    state_key, display_name = "given_u", "a given u"
    dim, reuse_critic_term, freeze_pretrained_critic = 4, False, False

    def __init__(self) -> None:
        self.u = torch.tensor([[1.0, -2.0, 0.5, 3.0]])

    def module(self, in_dim: int) -> None:
        return None

    def act_inputs(self, keys, evaluating):
        return self.u

    def batch_inputs(self, b: Batch):
        n = b.obs.shape[0]
        return self.u.expand(n, -1), self.u.expand(n, -1)

    def project_many(self, x, inputs, consumers):
        raise AssertionError("not called without modules")

    def state_dict(self):
        return {"u": self.u}

    def load_state_dict(self, state):
        self.u = state["u"]

    snapshot_state_dict, load_snapshot = state_dict, load_state_dict


def test_an_add_on_enters_actor_and_critics_through_the_extra_input_interface():
    torch.manual_seed(0)
    extra = GivenU()
    ag = make_agent("ddpg", OBS, ACT, torch.device("cpu"), DDPG_CFG, {}, 0, lambda skill: extra)
    h = DDPG_CFG["hidden_dim"]
    # u's columns of the first layer after each trunk: (4, H) for the actor, (4, 2H) the critic.
    assert ag.actor.ref_weight.shape == (4, h) and ag.critic.heads.ref_weight.shape == (4, 2 * h)
    obs = np.ones(OBS, np.float32)
    a = ag.act(obs, {}, 10**6, eval_mode=True)
    with torch.no_grad():  # the same layer by hand: [feature, u] @ [W_f; W_u] + b
        feature = ag.actor.trunk(torch.as_tensor(obs)[None])
        pre = ag.actor.policy[0](feature) + extra.u @ ag.actor.ref_weight
        want = torch.tanh(ag.actor.policy[2](torch.relu(pre)))[0].numpy()
    np.testing.assert_allclose(a, want, rtol=1e-6, atol=1e-7)
    extra.u = -extra.u  # another u, another action
    assert not np.allclose(ag.act(obs, {}, 10**6, eval_mode=True), a)
    ag.update(batch(), 10**6, reward_free=False)
    assert ag.state_dict()["given_u"]["u"] is extra.u
