"""Helpers shared by the per-method tests (tests/test_<method>.py): batch builders, parameter
snapshots, the backbone plumbing checks, checkpoint round trips and a brute-force kNN."""

from __future__ import annotations

import copy
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from selfref.replay import Batch

#: A skill for the batch: a tensor, or a function drawing it from the batch's generator first.
Skill = torch.Tensor | Callable[[torch.Generator], torch.Tensor] | None


def random_batch(obs_dim: int, act_dim: int, n: int, seed: int = 0, skill: Skill = None) -> Batch:
    """n random transitions from a generator seeded with `seed`: obs, actions in [-1, 1), rewards
    in [0, 1), the 3-step discount 0.99³ and next obs; `skill`, if any, in both extras (a callable
    skill is drawn from the same generator before the transitions)."""
    g = torch.Generator().manual_seed(seed)
    if callable(skill):
        skill = skill(g)
    extras = {} if skill is None else {"extras": {"skill": skill}, "next_extras": {"skill": skill}}
    return Batch(
        obs=torch.randn(n, obs_dim, generator=g),
        action=torch.rand(n, act_dim, generator=g) * 2 - 1,
        reward=torch.rand(n, 1, generator=g),
        discount=torch.full((n, 1), 0.99**3),
        next_obs=torch.randn(n, obs_dim, generator=g),
        **extras,
    )


def one_hot_skills(k: int, n: int) -> Callable[[torch.Generator], torch.Tensor]:
    """A skill for `random_batch`: n one-hot rows of size k, each hot index uniform."""
    return lambda g: torch.eye(k)[torch.randint(0, k, (n,), generator=g)]


def normal_batch(obs_dim: int, act_dim: int, n: int, seed: int = 0) -> Batch:
    """n transitions whose every field is standard normal (the URLB-size smoke tests)."""
    g = torch.Generator().manual_seed(seed)
    return Batch(*(torch.randn(n, d, generator=g) for d in (obs_dim, act_dim, 1, 1, obs_dim)))


def flat(module: torch.nn.Module) -> torch.Tensor:
    """All of a module's parameters, detached, as one vector."""
    return torch.cat([p.detach().flatten() for p in module.parameters()])


def assert_intrinsic_reward(reward: torch.Tensor, n: int, *, detached: bool = True) -> None:
    """One finite reward per transition, shaped (n, 1); by default carrying no gradient."""
    assert reward.shape == (n, 1) and torch.isfinite(reward).all()
    if detached:
        assert not reward.requires_grad


def assert_shares_no_parameters(a: torch.nn.Module, b: torch.nn.Module) -> None:
    assert not set(map(id, a.parameters())) & set(map(id, b.parameters()))


def assert_critic_step_leaves_method_grads(agent, method, batch: Batch, step: int = 10) -> None:
    """The critic's step (on the method's reward for `batch`) leaves no gradient in the method's
    parameters beyond what the method's own step left there."""
    grads = [None if p.grad is None else p.grad.clone() for p in method.parameters()]
    agent.update_critic(batch, method.compute_reward(batch), None, step)
    assert all(
        p.grad is None if g is None else torch.equal(g, p.grad)
        for g, p in zip(grads, method.parameters(), strict=True)
    )


def assert_backbone_updates_lower_the_loss(
    agent, method, batch: Batch, loss_key: str, updates: int, step: int = 10
) -> None:
    """`updates` reward-free backbone updates on `batch` change the method's parameters and lower
    its loss (`loss_key`); the method shares no parameter with the critic, and its reward carries
    no gradient."""
    before = flat(method)
    losses = [agent.update(batch, step=step, reward_free=True)[loss_key] for _ in range(updates)]
    assert not torch.equal(before, flat(method))
    assert losses[-1] < losses[0]
    assert_shares_no_parameters(agent.critic, method)
    assert not method.compute_reward(batch).requires_grad


def skill_change_steps(
    method, meta: dict[str, np.ndarray], steps: int, check: Callable[[np.ndarray], None]
) -> list[int]:
    """Drives update_meta from `meta` over steps 1..`steps` (calling `check` on each step's skill)
    and returns the steps at which the skill changed."""
    changes = []
    for step in range(1, steps + 1):
        new = method.update_meta(meta, step, None)
        if not np.array_equal(new["skill"], meta["skill"]):
            changes.append(step)
        check(new["skill"])
        meta = new
    return changes


def restore_into(src, dst):
    """Load a deep copy of `src`'s full state (optimizers included) into `dst`; returns `dst`."""
    dst.load_full_state_dict(copy.deepcopy(src.full_state_dict()))
    return dst


def assert_continue_alike(
    a,
    b,
    make_batch: Callable[[], Batch],
    step: int = 0,
    *,
    torch_seed: int | None = None,
    params: bool = True,
) -> None:
    """`a` and `b` take one more update_and_reward on a fresh `make_batch()` each (after reseeding
    torch's global RNG with `torch_seed`, if given): the same metrics, the same rewards and, with
    `params`, the same parameters afterwards."""
    outs = []
    for m in (a, b):
        if torch_seed is not None:
            torch.manual_seed(torch_seed)
        outs.append(m.update_and_reward(make_batch(), step))
    (ra, ma), (rb, mb) = outs
    assert ma == mb
    torch.testing.assert_close(ra, rb)
    if params:
        torch.testing.assert_close(flat(a), flat(b))


def assert_round_trip(
    a, make_fresh: Callable[[], object], batch: Callable[[int], Batch], next_seed: int, **kw
) -> None:
    """`a`, after updates on batch(0), batch(1), batch(2), restored into `make_fresh()`: both
    continue alike on batch(next_seed) (see `assert_continue_alike` for `kw`)."""
    for s in range(3):
        a.update(batch(s), 0)
    b = restore_into(a, make_fresh())
    assert_continue_alike(a, b, lambda: batch(next_seed), **kw)


def brute_knn_dists(rep: np.ndarray, k: int) -> np.ndarray:
    """For each row, by loops, its k smallest distances to the rows of `rep` (itself included)."""
    n = len(rep)
    return np.array(
        [sorted(np.linalg.norm(rep[i] - rep[j]) for j in range(n))[:k] for i in range(n)]
    )


def brute_entropy(rep: np.ndarray, k: int, clip: float, eps: float = 1e-4) -> np.ndarray:
    """APT's kNN entropy by loops: the k smallest distances (self included) over their running mean
    after one batch (prior mean 0 with weight eps), minus clip, floored at 0, averaged, log(1 + ·).
    """
    dists = brute_knn_dists(rep, k)
    mean = dists.sum() / (eps + dists.size)
    return np.log(1.0 + np.maximum(dists / mean - clip, 0.0).mean(axis=1, keepdims=True))


def kill_after_checkpoint_and_resume(cmd: list[str], run: Path) -> str:
    """Start `cmd`, SIGKILL it shortly after `run`'s first checkpoint appears, run it again to
    completion and return the resumed run's stdout (asserting it resumed)."""
    import os
    import signal
    import subprocess
    import time

    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "checkpoint.pt").exists():
        time.sleep(0.05)
    time.sleep(0.3)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (run / "checkpoint.pt").exists() and not (run / "summary.json").exists()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "resuming from" in out.stdout
    return out.stdout


def composed_agent(name: str) -> dict:
    """The agent group as `selfref pretrain agent=<name>` composes it (name included)."""
    from omegaconf import OmegaConf

    from selfref import config

    cfg = config.compose("pretrain", [f"agent={name}"])
    return OmegaConf.to_container(cfg.agent)  # type: ignore[return-value]


def load_script(name: str):
    """scripts/<name>.py as a module (the repository's scripts are not a package)."""
    path = Path(__file__).parent.parent / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module
