"""What-if: the whole DDPG + RND update as one compiled graph, against selfref's update.

    python benchmarks/compiled_update.py                     # walker, 2 threads, ~4 min
    python benchmarks/compiled_update.py --cpp-wrapper --rounds 7

Not the training path: a prototype that bounds what compiling could buy before anyone builds it
into the agents. RND's step, the critic's, the actor's, Adam and the soft update are written as
one function of the parameters (gradients by `torch.func.grad_and_value`, Adam's arithmetic by
hand) and compiled with `torch.compile(fullgraph=True)`, so there is no autograd engine, no
optimiser wrapper and no Python between kernels (`--cpp-wrapper`: not even between the extern
matmuls). The exploration noise is drawn outside the graph, in the order the eager update draws
it, so one step from the same initial agent must give the same parameters up to float rounding:
the script checks that first, then times alternating blocks of updates on a fixed batch (the
median of the rounds' ratios; compile time excluded). Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch
import torch._inductor.config as inductor_config
import torch.nn.functional as F
from sr_overhead import OBS_DIM, rnd_update_setup
from torch import Tensor
from torch.func import functional_call, grad_and_value

from selfref.agents.ddpg import DDPG as Agent
from selfref.replay import Batch
from selfref.utils import flush_denormals, keep_freed_memory

STEP = 10_000  # past the seed frames: the schedule's stddev is DDPG["stddev_schedule"]


def build(domain: str) -> tuple[Agent, Batch]:
    return rnd_update_setup(domain)


class CompiledUpdate:
    """The agent's update as one compiled function of its parameters and Adam moments."""

    def __init__(self, agent: Agent) -> None:
        self.agent, self.rnd = agent, agent.method
        assert self.rnd is not None
        for module in (agent.actor, agent.critic, agent.critic_target, self.rnd):
            module.requires_grad_(False)  # gradients come from torch.func, not from autograd

        def params(m: torch.nn.Module) -> dict[str, Tensor]:
            return dict(m.named_parameters())

        self.actor, self.critic = params(agent.actor), params(agent.critic)
        self.predictor, self.target = params(self.rnd.predictor), params(agent.critic_target)

        def zeros(p: dict[str, Tensor]) -> dict[str, Tensor]:
            return {k: torch.zeros_like(v) for k, v in p.items()}

        self.moments = {  # Adam's first and second moments
            name: (zeros(p), zeros(p))
            for name, p in (("actor", self.actor), ("critic", self.critic),
                            ("predictor", self.predictor))
        }  # fmt: skip
        self.count = 0
        self.std, self.clip = agent.stddev(STEP), agent.stddev_clip
        self.step = torch.compile(self._step, fullgraph=True)

    @staticmethod
    @torch.no_grad()
    def _adam(
        p: dict[str, Tensor], g: dict[str, Tensor], mv: tuple[Any, ...], t: Tensor, lr: float
    ) -> None:
        """torch.optim.Adam's step (default betas and eps, no weight decay), in place."""
        m, v = mv
        b1, b2, eps = 0.9, 0.999, 1e-8
        for k in p:
            m[k].lerp_(g[k], 1 - b1)
            v[k].mul_(b2).addcmul_(g[k], g[k], value=1 - b2)
            denom = (v[k] / (1 - b2**t)).sqrt_().add_(eps)
            p[k].addcdiv_(m[k], denom, value=-lr / (1 - b1**t))

    def _step(self, b: Batch, target_noise: Tensor, actor_noise: Tensor, t: Tensor) -> Tensor:
        agent, rnd = self.agent, self.rnd
        assert rnd is not None
        bn = rnd.normalize
        x = F.batch_norm(
            b.obs, bn.running_mean, bn.running_var, training=True, momentum=bn.momentum, eps=bn.eps
        ).clamp(-rnd.clip_val, rnd.clip_val)
        with torch.no_grad():
            goal = rnd.target(x)

        def rnd_loss(p: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
            prediction = functional_call(rnd.predictor, p, (x,))
            return F.mse_loss(prediction, goal), prediction

        g_pred, (loss_rnd, prediction) = grad_and_value(rnd_loss, has_aux=True)(self.predictor)
        with torch.no_grad():
            error = (prediction - goal).square().mean(dim=-1, keepdim=True)
            rnd.error_rms.update(error)
            reward = rnd.scale * error / (rnd.error_rms.var.sqrt() + 1e-8)
            mu = functional_call(agent.actor, self.actor, (b.next_obs,))
            next_action = (mu + target_noise).clamp(-1.0, 1.0)
            next_q = functional_call(agent.critic_target, self.target, (b.next_obs, next_action))
            goal_q = reward + b.discount * next_q.min(dim=0).values

        def critic_loss(p: dict[str, Tensor]) -> Tensor:
            q = functional_call(agent.critic, p, (b.obs, b.action))
            return F.mse_loss(q, goal_q.unsqueeze(0).expand_as(q)) * q.shape[0]

        g_critic, loss_critic = grad_and_value(critic_loss)(self.critic)
        self._adam(self.predictor, g_pred, self.moments["predictor"], t, rnd.cfg.lr)
        self._adam(self.critic, g_critic, self.moments["critic"], t, agent.lr)
        critic_now = {k: v.detach() for k, v in self.critic.items()}

        def actor_loss(p: dict[str, Tensor]) -> Tensor:
            a = functional_call(agent.actor, p, (b.obs,)) + actor_noise
            a = a - a.detach() + a.detach().clamp(-1.0, 1.0)
            return -functional_call(agent.critic, critic_now, (b.obs, a)).min(dim=0).values.mean()

        g_actor, loss_actor = grad_and_value(actor_loss)(self.actor)
        self._adam(self.actor, g_actor, self.moments["actor"], t, agent.lr)
        with torch.no_grad():
            tau = agent.critic_target_tau
            torch._foreach_lerp_(list(self.target.values()), list(self.critic.values()), tau)
        return torch.stack([loss_rnd, loss_critic, loss_actor])

    def __call__(self, batch: Batch) -> list[float]:
        """One update; the noise is drawn as the eager update draws it (target's, then actor's)."""
        self.count += 1
        shape = batch.action.shape
        target_noise = (torch.randn(shape) * self.std).clamp(-self.clip, self.clip)
        actor_noise = (torch.randn(shape) * self.std).clamp(-self.clip, self.clip)
        t = torch.tensor(float(self.count))
        return self.step(batch, target_noise, actor_noise, t).tolist()


def check(domain: str) -> tuple[float, Agent, CompiledUpdate, Batch]:
    """The share of parameters that differ by more than float rounding after one update of
    the same agent, eager vs compiled; and the two (timed next, so the graph compiles once).

    Adam's first step moves every parameter by ≈ lr·sign(g), so an entry whose gradient is
    ≈ 0 and rounds to the other sign lands 2·lr away: a few such entries are rounding too."""
    eager, batch = build(domain)
    compiled, _ = build(domain)
    step = CompiledUpdate(compiled)
    torch.manual_seed(1)
    eager.update(batch, STEP, reward_free=True)
    torch.manual_seed(1)
    step(batch)
    assert eager.method is not None and compiled.method is not None
    pairs = [
        (getattr(eager, n), getattr(compiled, n)) for n in ("actor", "critic", "critic_target")
    ]
    pairs.append((eager.method.predictor, compiled.method.predictor))
    differ = total = 0
    for a, c in pairs:
        for key, value in a.state_dict().items():
            gap = (value - c.state_dict()[key]).abs()
            if gap.max() > 2.01 * eager.lr:
                raise SystemExit(f"the compiled update is not the same function ({key}): no timing")
            differ += int((gap > 1e-6).sum())
            total += gap.numel()
    return differ / total, eager, step, batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", default="walker", choices=OBS_DIM)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--updates", type=int, default=20, help="updates a block")
    parser.add_argument("--cpp-wrapper", action="store_true", help="inductor's C++ wrapper")
    args = parser.parse_args()
    flush_denormals()
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    inductor_config.cpp_wrapper = args.cpp_wrapper
    t0 = time.perf_counter()
    flipped, eager, step, batch = check(args.domain)
    print(f"one update, eager vs compiled: {100 * flipped:.3f}% of the parameters differ by more "
          "than rounding (gradients ≈ 0 of the other sign) "
          f"(compiling took {time.perf_counter() - t0:.0f} s)")  # fmt: skip
    if flipped > 1e-3:
        raise SystemExit("the compiled update is not the same function: no timing")
    calls: dict[str, Callable[[], Any]] = {
        "eager": lambda: eager.update(batch, STEP, reward_free=True),
        "compiled": lambda: step(batch),
    }
    blocks: dict[str, list[float]] = {name: [] for name in calls}
    for call in calls.values():
        for _ in range(10):
            call()
    for _ in range(args.rounds):
        for name, call in calls.items():
            t = time.perf_counter()
            for _ in range(args.updates):
                call()
            blocks[name].append((time.perf_counter() - t) / args.updates * 1e3)
    e, c = statistics.median(blocks["eager"]), statistics.median(blocks["compiled"])
    ratio = statistics.median(
        b / a for a, b in zip(blocks["eager"], blocks["compiled"], strict=True)
    )
    rounded = {name: [round(x, 1) for x in b] for name, b in blocks.items()}
    print(f"{args.domain}, {args.threads} threads, cpp_wrapper={args.cpp_wrapper}: "
          f"eager {e:.1f} ms, compiled {c:.1f} ms an update; compiled/eager "
          f"{ratio:.2f} (the median of the rounds' ratios); "
          f"blocks {rounded['eager']} / {rounded['compiled']}")  # fmt: skip


if __name__ == "__main__":
    main()
