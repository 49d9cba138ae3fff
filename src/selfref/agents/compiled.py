"""`compile=true`: the DDPG update (with RND's own step when pretraining RND) as one compiled graph.

Why: on a CPU a batch-512 update is made of a few hundred small kernels, and a quarter of its
time is serial framework work (Python, the dispatcher, autograd, the optimiser wrapper) while the
second core waits (`benchmarks/update_threads.py`). Compiling the eager update as it is breaks
into graphs at every `.item()`, `zero_grad` and `autograd.grad` and is slower. Here the same
step is written once more as a pure function of the parameters, Adam's moments and the batch —
gradients from `torch.func`, Adam's arithmetic as `torch.optim.Adam` does it, the soft update —
and compiled whole (`torch.compile(fullgraph=True)`), so one call runs one graph.

The step is `DDPG.update`'s (and `RND.update_and_reward`'s), term for term: the same losses, the
same order of optimiser steps (RND, critic, then the actor against the stepped critic), the same
exploration noise (drawn outside the graph in the order the eager update draws it). Only float
rounding differs (fused kernels reassociate sums), so seeded runs are deterministic but not
bit-identical to `compile=false`; `tests/test_compiled.py` checks parameters and metrics against
the eager update. The optimisers' own state tensors are read and written in place, so a
checkpoint is the same file in both modes and a run may resume in either. Compiling takes about
a minute at a run's first update (pretraining and finetuning compile one graph each).

With Self-Reference the retrieved states are gathered (or searched again, `sr.requery`)
outside the graph, as the eager update does before its critic step, and the networks' own
`reference` code runs inside it on the step's parameters (`_Bound`), so the attention is the
eager update's, folds included; a frozen critic aggregator (finetuning) stays out of the
gradients and of Adam, as it does eagerly.

Supported: `agent=ddpg` (finetuning) and `agent=rnd`, with or without Self-Reference; other
methods (their updates are not written functionally yet) are refused (`check_compile`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call, grad_and_value

from selfref.errors import ConfigError
from selfref.replay import Batch

if TYPE_CHECKING:
    from selfref.agents.ddpg import DDPG
    from selfref.agents.rnd import RND

#: The agents whose update `compile=true` can run.
COMPILABLE = ("ddpg", "rnd")


def inductor_options(onednn: bool = False) -> dict[str, Any]:
    """Inductor's own CPU kernels keep all of torch's threads. Until the attention's softmax ran
    as one contiguous row per head (`selfref.sr.aggregate.mix`), its small generated loops ran
    better on one thread between the multi-threaded products (an SR update at walker, 2 cores:
    63 ms with two, 38.5 with one, 2026-12-24); with today's kernels two threads pay with SR too
    (in-process interleaved, 2 cores, 2026-12-25: quadruped 39.4 → 36.7 ms faster in 14 of 16
    rounds, walker 22.8 → 22.0 in 11 of 16 with `cpu_matmul=onednn`; 49.0 → 45.8 and 32.6 → 30.5
    with MKL's products), as they did without SR (RND: 0.79–0.81 of eager with them, 0.93–1.03
    with one). `benchmarks/compiled_update.py [--sr] [--inductor-threads N]`.
    With `onednn` (`cpu_matmul=onednn`), the graph's products go to oneDNN
    (`selfref.agents.onednn.RouteProducts`)."""
    options: dict[str, Any] = {}
    if onednn:
        from selfref.agents.onednn import RouteProducts

        options["post_grad_custom_post_pass"] = RouteProducts()
    return options


Params = dict[str, Tensor]
Moments = tuple[list[Tensor], list[Tensor], list[Tensor]]  # exp_avg, exp_avg_sq, step
Nets = dict[str, Params]  # actor, critic, target (critic), predictor (RND)
Opts = dict[str, Moments]  # actor, critic, predictor


def check_compile(agent: str) -> None:
    """Refuse, before anything is built, what `compile=true` cannot run."""
    if agent not in COMPILABLE:
        raise ConfigError(
            f"compile=true does not support agent={agent}; valid choices: "
            f"{', '.join(COMPILABLE)} (or compile=false)"
        )


def _params(module: nn.Module, trainable: bool = True) -> Params:
    """The module's parameters as plain tensors sharing their storage: the compiled step writes
    them in place. With `trainable`, only those that learn: frozen ones (a finetune's critic
    aggregator) are left to the module, as constants, just as the eager optimiser never sees a
    gradient for them."""
    return {n: p.detach() for n, p in module.named_parameters() if p.requires_grad or not trainable}


class _Bound(nn.Module):
    """The agent's networks under one roof, so that `functional_call` can run any of their
    methods (it runs only `forward`) on the step's parameters: `_call` below."""

    def __init__(self, **modules: nn.Module) -> None:
        super().__init__()
        for name, module in modules.items():
            self.add_module(name, module)

    def forward(self, fn: Callable[..., object], *args: object) -> object:
        return fn(*args)


def _call(bound: _Bound, nets: Nets, fn: Callable[..., object], *args: object) -> object:
    """`fn(*args)` with the networks named in `nets` (keys: `bound`'s module names) running on
    those parameters."""
    params = {f"{net}.{k}": v for net, p in nets.items() for k, v in p.items()}
    return functional_call(bound, params, (fn, *args))


def _moments(opt: torch.optim.Optimizer) -> Moments:
    """The optimiser's Adam state, created as `torch.optim.Adam` creates it on its first step
    when it has none yet (so either mode can take over from the other)."""
    (group,) = opt.param_groups
    fused = bool(group.get("fused"))
    params = [p for p in group["params"] if p.requires_grad]  # aligned with `_params`
    for p in params:
        if not opt.state[p]:
            step_device = p.device if fused else torch.device("cpu")
            opt.state[p] = {
                "step": torch.zeros((), dtype=torch.float32, device=step_device),
                "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
            }
    states = [opt.state[p] for p in params]
    return (
        [s["exp_avg"] for s in states],
        [s["exp_avg_sq"] for s in states],
        [s["step"] for s in states],
    )


def _hyper(opt: torch.optim.Optimizer) -> tuple[float, float, float, float]:
    (group,) = opt.param_groups
    if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
        raise ConfigError("compile=true runs plain Adam only (no weight decay, amsgrad, maximize)")
    (b1, b2), lr, eps = group["betas"], group["lr"], group["eps"]
    return float(lr), float(b1), float(b2), float(eps)


def adam_(params: Params, grads: Params, moments: Moments, hyper: tuple[float, ...]) -> None:
    """`torch.optim.Adam`'s step (no weight decay, amsgrad or maximize), in place.

    The bias corrections are computed for all parameters at once, as exp(t·log β): written as
    β**t per parameter, inductor inlines the two scalar powers into every parameter's loop and
    recomputes them for each vector of 16 (compiled alone on the SR critic's 414k parameters,
    one thread: 0.39 ms a step, 0.17 with this form); a tensor with an exp in it that several
    loops read is computed once (inductor's reuse rule) and only loaded."""
    lr, b1, b2, eps = hyper
    exp_avg, exp_avg_sq, steps = moments
    torch._foreach_add_(steps, 1)
    t = torch.stack(steps)
    step_size = lr / _bias_correction(b1, t)
    bias2_sqrt = _bias_correction(b2, t).sqrt()
    for i, (p, g, m, v) in enumerate(
        zip(params.values(), grads.values(), exp_avg, exp_avg_sq, strict=True)
    ):
        m.lerp_(g, 1 - b1)
        v.mul_(b2).addcmul_(g, g, value=1 - b2)
        denom = (v.sqrt() / bias2_sqrt[i]).add_(eps)
        p.sub_(m / denom * step_size[i])


def _bias_correction(beta: float, t: Tensor) -> Tensor:
    """1 − β**t for step counts t (β = 0, allowed by Adam, gives ones)."""
    return 1 - torch.exp(t * math.log(beta)) if beta > 0 else torch.ones_like(t)


def _clipped(noise: Tensor, std: Tensor, clip: float) -> Tensor:
    return (noise * std).clamp(-clip, clip)


class CompiledUpdate:
    """`DDPG.update` for agents `check_compile` accepts, as one compiled graph per phase."""

    METRICS_PRETRAIN = (
        "intr/rnd_loss", "intr/rnd_error_std", "train/intr_reward",
        "train/critic_loss", "train/critic_q1", "train/critic_target_q", "train/actor_loss",
    )  # fmt: skip
    METRICS_FINETUNE = (
        "train/extr_reward",
        "train/critic_loss", "train/critic_q1", "train/critic_target_q", "train/actor_loss",
    )  # fmt: skip

    def __init__(
        self, agent: DDPG, compiler: Callable[..., Callable[..., Tensor]] | None = None
    ) -> None:
        """`compiler` turns each step function into what is called (default: torch.compile with
        fullgraph=True; the tests pass the identity, to check the function itself quickly)."""
        check_compile(agent.name)
        self.agent = agent
        self.rnd: RND | None = agent.method  # type: ignore[assignment]
        self.bound = _Bound(actor=agent.actor, critic=agent.critic, target=agent.critic_target)
        options = inductor_options(agent.onednn)
        compile_ = compiler or (lambda f: torch.compile(f, fullgraph=True, options=options))
        self._pretrain = compile_(self._pretrain_step)
        self._finetune = compile_(self._finetune_step)

    # ------------------------------------------------------------------------------ the call
    def __call__(self, batch: Batch, step: int, reward_free: bool) -> dict[str, float]:
        agent = self.agent
        std = torch.tensor(agent.stddev(step), device=agent.device)
        # drawn here, in the order the eager update draws them: SR's inputs (the `noise`
        # ablation's vectors, `sr.requery`'s query samples), the target's noise, the actor's
        refs = next_refs = None
        if agent.extra is not None:
            refs, next_refs = agent.extra.batch_inputs(batch)
        target_noise = torch.randn_like(batch.action)
        actor_noise = torch.randn_like(batch.action)
        nets: Nets = {
            "actor": _params(agent.actor),
            "critic": _params(agent.critic),
            "target": _params(agent.critic_target, trainable=False),
        }
        moments: Opts = {"actor": _moments(agent.actor_opt), "critic": _moments(agent.critic_opt)}
        tensors = (batch.obs, batch.action, batch.reward, batch.discount, batch.next_obs,
                   target_noise, actor_noise, std, refs, next_refs)  # fmt: skip
        if reward_free:
            if self.rnd is None:
                raise ConfigError("agent=ddpg has no intrinsic reward and cannot pretrain")
            nets["predictor"] = _params(self.rnd.predictor)
            moments["predictor"] = _moments(self.rnd.opt)
            values = self._pretrain(nets, moments, *tensors)
            names: tuple[str, ...] = self.METRICS_PRETRAIN
        else:
            values = self._finetune(nets, moments, *tensors)
            names = self.METRICS_FINETUNE
        return dict(zip(names, values.tolist(), strict=True))

    # ----------------------------------------------------------------------------- the steps
    def _pretrain_step(self, nets: Nets, moments: Opts, obs: Tensor, action: Tensor,
                       reward: Tensor, discount: Tensor, next_obs: Tensor, target_noise: Tensor,
                       actor_noise: Tensor, std: Tensor, refs: Tensor | None,
                       next_refs: Tensor | None) -> Tensor:  # fmt: skip
        reward, rnd_metrics = self._rnd_step(nets, moments, obs)
        backbone = self._backbone_step(nets, moments, obs, action, reward, discount, next_obs,
                                       target_noise, actor_noise, std, refs, next_refs)  # fmt: skip
        return torch.cat([rnd_metrics, reward.mean().view(1), backbone])

    def _finetune_step(self, nets: Nets, moments: Opts, obs: Tensor, action: Tensor,
                       reward: Tensor, discount: Tensor, next_obs: Tensor, target_noise: Tensor,
                       actor_noise: Tensor, std: Tensor, refs: Tensor | None,
                       next_refs: Tensor | None) -> Tensor:  # fmt: skip
        backbone = self._backbone_step(nets, moments, obs, action, reward, discount, next_obs,
                                       target_noise, actor_noise, std, refs, next_refs)  # fmt: skip
        return torch.cat([reward.mean().view(1), backbone])

    def _rnd_step(self, nets: Nets, moments: Opts, obs: Tensor) -> tuple[Tensor, Tensor]:
        """`RND.update_and_reward`: the predictor's step on the batch's states, and their reward."""
        rnd = self.rnd
        assert rnd is not None
        hyper = _hyper(rnd.opt)

        def embed() -> Tensor:  # BatchNorm in training mode, as `rnd.normalize(obs)`
            bn = rnd.normalize
            assert bn.momentum is not None  # RND's: an exponential average, as URLB's
            bn.num_batches_tracked.add_(1)  # type: ignore[union-attr]
            x = F.batch_norm(obs, bn.running_mean, bn.running_var, training=True,
                             momentum=bn.momentum, eps=bn.eps)  # fmt: skip
            return x.clamp(-rnd.clip_val, rnd.clip_val)

        x = embed()
        with torch.no_grad():
            goal = rnd.target(x)

        def loss_fn(p: Params) -> tuple[Tensor, Tensor]:
            prediction = functional_call(rnd.predictor, p, (x,))
            return F.mse_loss(prediction, goal), prediction

        grads, (loss, prediction) = grad_and_value(loss_fn, has_aux=True)(nets["predictor"])
        with torch.no_grad():
            error = (prediction - goal).square().mean(dim=-1, keepdim=True)
        adam_(nets["predictor"], grads, moments["predictor"], hyper)
        if rnd.reward_after_update:  # URLB's second pass, one Adam step later
            with torch.no_grad():
                x = embed()
                error = (rnd.predictor(x) - rnd.target(x)).square().mean(dim=-1, keepdim=True)
        rnd.error_rms.update(error)
        error_std = rnd.error_rms.var.sqrt()
        reward = rnd.scale * error / (error_std + 1e-8)
        return reward, torch.cat([loss.detach().view(1), error_std.view(1)])

    def _backbone_step(self, nets: Nets, moments: Opts, obs: Tensor, action: Tensor,
                       reward: Tensor, discount: Tensor, next_obs: Tensor, target_noise: Tensor,
                       actor_noise: Tensor, std: Tensor, refs: Tensor | None,
                       next_refs: Tensor | None) -> Tensor:  # fmt: skip
        """`DDPG.update_critic`, `update_actor` and the soft update; returns their metrics.
        With SR (`refs`), each network's reference term as the eager update computes it."""
        agent, bound = self.agent, self.bound
        clip = agent.stddev_clip
        with torch.no_grad():
            actor_term = target_term = None
            if next_refs is not None:
                actor_term, target_term = _call(
                    bound, {"actor": nets["actor"], "target": nets["target"]},
                    agent.next_reference_terms, next_obs, None, next_refs,
                )  # type: ignore[misc]  # fmt: skip
            next_mu = functional_call(agent.actor, nets["actor"], (next_obs,),
                                      {"ref_term": actor_term})  # fmt: skip
            next_action = (next_mu + _clipped(target_noise, std, clip)).clamp(-1.0, 1.0)
            target_q = functional_call(agent.critic_target, nets["target"], (next_obs, next_action),
                                       {"ref_term": target_term})  # fmt: skip
            target_q = target_q.min(dim=0).values
            target = reward + discount * target_q

        def critic_reference(p: Params) -> Tensor | None:
            if refs is None:
                return None
            return _call(bound, {"critic": p}, agent.critic.reference, obs, None, refs)  # type: ignore[return-value]

        def critic_loss(p: Params) -> tuple[Tensor, tuple[Tensor, ...]]:
            ref_term = critic_reference(p)
            q = functional_call(agent.critic, p, (obs, action), {"ref_term": ref_term})
            loss = F.mse_loss(q, target.unsqueeze(0).expand_as(q)) * q.shape[0]
            return loss, (q,) if ref_term is None else (q, ref_term.detach())  # aux: tensors only

        grads, (loss_c, aux) = grad_and_value(critic_loss, has_aux=True)(nets["critic"])
        q, critic_term = aux[0], aux[1] if len(aux) > 1 else None
        adam_(nets["critic"], grads, moments["critic"], _hyper(agent.critic_opt))
        critic = {k: v.detach() for k, v in nets["critic"].items()}  # the stepped critic
        # The critic's u for the actor's step: the one the critic step computed (before its
        # optimiser step, `sr.reuse_critic_reference`) or, as by default, the stepped critic's,
        # in one attention with the actor's own (`DDPG.reference_terms`).
        reuse = agent.extra is not None and agent.extra.reuse_critic_term

        def actor_loss(p: Params) -> Tensor:
            actor_term, critic_term_ = None, critic_term
            if refs is not None and not reuse:
                actor_term, critic_term_ = _call(
                    bound, {"actor": p, "critic": critic},
                    agent.reference_terms, obs, None, refs, agent.critic,
                )  # type: ignore[misc]  # fmt: skip
                assert critic_term_ is not None
                critic_term_ = critic_term_.detach()
            a = functional_call(agent.actor, p, (obs, None, refs), {"ref_term": actor_term})
            a = a + _clipped(actor_noise, std, clip)
            a = a - a.detach() + a.detach().clamp(-1.0, 1.0)  # straight through, as noisy_action
            q = functional_call(agent.critic, critic, (obs, a), {"ref_term": critic_term_})
            return -q.min(dim=0).values.mean()

        grads, loss_a = grad_and_value(actor_loss)(nets["actor"])
        adam_(nets["actor"], grads, moments["actor"], _hyper(agent.actor_opt))
        # (a frozen critic aggregator's target equals it: leaving it out of the lerp is exact)
        with torch.no_grad():
            torch._foreach_lerp_(
                [nets["target"][k] for k in nets["critic"]], list(nets["critic"].values()),
                agent.critic_target_tau,
            )  # fmt: skip
        return torch.stack([loss_c.detach(), q[0].mean().detach(), target_q.mean(),
                            loss_a.detach()])  # fmt: skip
