"""`compile=true` (selfref.agents.compiled): the functional update is the eager update.

The truth here is `DDPG.update` itself, run on an identical twin agent with the same batches and
the same seeds: the functional step (run uncompiled, which is fast) must give the same parameters,
Adam moments, running statistics and metrics up to float rounding, for RND's pretraining step and
DDPG's finetuning step; and the compiled graph the same again (slow: it compiles)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_SR, compose_cfg
from helpers import random_batch
from test_sr import fill_replay, sr_agent, sr_cfg
from test_workspace import finetune, pretrain

from selfref.agents import make_agent
from selfref.agents.compiled import CompiledUpdate, adam_, check_compile
from selfref.agents.ddpg import DDPG
from selfref.errors import ConfigError
from selfref.replay import ReplayBuffer
from selfref.train.workspace import Workspace

OBS, ACT = 24, 6
DDPG_SETTINGS = {"hidden_dim": 64, "lr": 1e-3, "critic_target_tau": 0.01,
                 "stddev_schedule": "linear(1.0,0.1,50)", "stddev_clip": 0.3}  # fmt: skip


def twins(name: str, **method: object) -> tuple[DDPG, DDPG]:
    agents = []
    for _ in range(2):
        torch.manual_seed(0)
        agents.append(make_agent(name, OBS, ACT, torch.device("cpu"), DDPG_SETTINGS, method, 0))
    return agents[0], agents[1]


def uncompiled(agent: DDPG) -> None:
    agent.compiled = CompiledUpdate(agent, compiler=lambda f: f)


def train(agent: DDPG, updates: int, reward_free: bool, start: int = 0) -> list[dict[str, float]]:
    out = []
    for i in range(start, start + updates):
        torch.manual_seed(100 + i)  # the exploration noise of update i, the same for both
        out.append(agent.update(random_batch(OBS, ACT, 64, seed=i), i, reward_free))
    return out


def state(agent: DDPG) -> dict[str, torch.Tensor]:
    """Every learned tensor: networks, the method's (with BatchNorm's and the RMS's running
    statistics), and the Adam moments and step counts."""
    flat = {}
    for net in ("actor", "critic", "critic_target"):
        flat.update({f"{net}.{k}": v for k, v in getattr(agent, net).state_dict().items()})
    opts = {"actor_opt": agent.actor_opt, "critic_opt": agent.critic_opt}
    if agent.method is not None:
        flat.update({f"method.{k}": v for k, v in agent.method.state_dict().items()})
        opts.update({f"method_{k}": o for k, o in agent.method.optimizers().items()})
    for name, opt in opts.items():
        for i, s in opt.state_dict()["state"].items():
            flat.update({f"{name}.{i}.{k}": v for k, v in s.items()})
    return flat


def assert_same(a: DDPG, b: DDPG, atol: float = 1e-5, skip: tuple[str, ...] = ()) -> None:
    sa, sb = state(a), state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        if k.endswith(skip):
            continue
        assert sa[k].dtype == sb[k].dtype, k
        torch.testing.assert_close(sb[k], sa[k], atol=atol, rtol=1e-4, msg=k)


def assert_metrics(a: list[dict[str, float]], b: list[dict[str, float]]) -> None:
    assert [sorted(m) for m in a] == [sorted(m) for m in b]
    for ma, mb in zip(a, b, strict=True):
        for k in ma:
            assert mb[k] == pytest.approx(ma[k], rel=1e-4, abs=1e-5), k


@pytest.mark.parametrize("reward_after_update", [False, True])
def test_rnd_pretraining_step_matches_the_eager_update(reward_after_update):
    eager, functional = twins("rnd", rep_dim=16, reward_after_update=reward_after_update)
    uncompiled(functional)
    assert_metrics(train(eager, 30, True), train(functional, 30, True))
    assert_same(eager, functional)
    # the update really moved everything compared, so the comparison could fail
    fresh, _ = twins("rnd", rep_dim=16)
    moved = state(fresh)
    assert all(not torch.equal(moved[k], v) for k, v in state(eager).items()
               if k.startswith(("actor.", "critic.", "method.predictor.")))  # fmt: skip
    assert state(functional)["method.normalize.num_batches_tracked"] == 30 * (
        1 + reward_after_update
    )


def test_ddpg_finetuning_step_matches_the_eager_update():
    eager, functional = twins("ddpg")
    uncompiled(functional)
    assert_metrics(train(eager, 30, False), train(functional, 30, False))
    assert_same(eager, functional)


def test_an_rnd_agent_finetunes_without_touching_its_predictor():
    eager, functional = twins("rnd", rep_dim=16)
    uncompiled(functional)
    before = {k: v.clone() for k, v in functional.method.state_dict().items()}  # type: ignore[union-attr]
    assert_metrics(train(eager, 10, False), train(functional, 10, False))
    assert_same(eager, functional)
    after = functional.method.state_dict()  # type: ignore[union-attr]
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_either_mode_takes_over_from_the_other():
    """The optimisers' own state is read and written, so a checkpoint resumes in either mode."""
    reference, mixed = twins("rnd", rep_dim=16)
    train(reference, 20, True)
    uncompiled(mixed)
    train(mixed, 10, True)  # functional first: it creates Adam's state as Adam would
    mixed.compiled = None
    train(mixed, 5, True, start=10)  # eager, on the functional step's moments
    uncompiled(mixed)
    train(mixed, 5, True, start=15)
    assert_same(reference, mixed)
    assert all(float(s["step"]) == 20 for s in mixed.actor_opt.state_dict()["state"].values())


# ---------------------------------------------------------------------- with Self-Reference
def sr_twins(
    cfg_kw: dict[str, object], finetune_from: bool = False
) -> tuple[DDPG, DDPG, ReplayBuffer]:
    """An RND + SR agent that has acted (memory and replay filled by the training loop's
    protocol) and an exact copy of it; with `finetune_from`, a finetuning agent initialised
    from a pretrained one's snapshot (critic aggregator frozen by default)."""
    rng = np.random.default_rng(3)
    cfg = sr_cfg(**cfg_kw)  # type: ignore[arg-type]
    agent = sr_agent("rnd", cfg, seed=1)
    if finetune_from:
        fill_replay(agent, 4, rng)
        pretrained, agent = agent, sr_agent("rnd", cfg, seed=2)
        agent.init_from_pretrained(pretrained.snapshot_state_dict())
        agent.extra.start_finetune(10)
    replay, _ = fill_replay(agent, 4, rng)
    return agent, copy.deepcopy(agent), replay


def sr_train(agent: DDPG, batches: list, reward_free: bool) -> list[dict[str, float]]:
    out = []
    for i, batch in enumerate(batches):
        torch.manual_seed(200 + i)
        out.append(agent.update(batch, 100 + i, reward_free))
    return out


@pytest.mark.parametrize(
    "cfg_kw",
    [
        {"mode": "query"},
        {"mode": "query", "reuse_critic_reference": True},
        {"mode": "nn", "requery": True},
        {"mode": "noise"},
        {"mode": "nn", "encoder": "mlp"},
    ],
    ids=["query", "reuse_critic_reference", "requery", "noise", "mlp_encoder"],
)
def test_an_sr_pretraining_step_matches_the_eager_update(cfg_kw):
    eager, functional, replay = sr_twins(cfg_kw)
    uncompiled(functional)
    batches = [replay.sample(32) for _ in range(8)]
    before = {k: v.clone() for k, v in state(eager).items()}
    assert_metrics(sr_train(eager, batches, True), sr_train(functional, batches, True))
    # An MLP key encoder's last bias adds the same score to every token: softmax ignores it, so
    # its gradient is 0 up to rounding, and Adam turns that rounding into steps of ±lr.
    zero_gradient = ("aggregator.k_enc.2.bias",) if cfg_kw.get("encoder") == "mlp" else ()
    assert_same(eager, functional, skip=zero_gradient)
    after = state(eager)  # the aggregators really learned, so the comparison could fail
    for net in ("actor", "critic"):
        if getattr(eager, net).aggregator is not None:
            keys = [k for k in after if k.startswith(f"{net}.aggregator.")]
            assert keys and all(not torch.equal(before[k], after[k]) for k in keys), net


@pytest.mark.parametrize("freeze", [True, False])
def test_an_sr_finetuning_step_matches_the_eager_update(freeze):
    eager, functional, replay = sr_twins(
        {"mode": "query", "freeze_critic_aggregator": freeze}, finetune_from=True
    )
    uncompiled(functional)
    frozen = {k: v.clone() for k, v in functional.critic.aggregator.state_dict().items()}
    batches = [replay.sample(32) for _ in range(8)]
    assert_metrics(sr_train(eager, batches, False), sr_train(functional, batches, False))
    assert_same(eager, functional)  # Adam's state included: none for frozen parameters
    moved = [not torch.equal(v, functional.critic.aggregator.state_dict()[k])
             for k, v in frozen.items()]  # fmt: skip
    assert not any(moved) if freeze else all(moved)
    target = functional.critic_target.aggregator.state_dict()
    assert all(torch.equal(v, target[k]) for k, v in frozen.items()) == freeze


@pytest.mark.parametrize(
    ("agent", "message"),
    [
        ("icm", r"compile=true does not support agent=icm; valid choices: ddpg, rnd"),
        ("aps", r"compile=true does not support agent=aps; valid choices: ddpg, rnd"),
    ],
)
def test_what_it_cannot_run_is_refused_in_one_line(agent, message):
    with pytest.raises(ConfigError, match=message) as info:
        check_compile(agent)
    assert "\n" not in str(info.value)


def test_a_run_with_compile_and_another_method_is_refused_before_anything_is_written(
    tmp_path: Path, tiny
):
    cfg = compose_cfg("pretrain", ["agent=icm", "domain=point_mass_maze", "compile=true",
                                   f"root_dir={tmp_path}", *tiny])  # fmt: skip
    with pytest.raises(ConfigError, match="compile=true does not support agent=icm"):
        Workspace(cfg, cfg.run_dir)
    assert not any(tmp_path.rglob("*.csv"))


@pytest.mark.slow
def test_the_compiled_graph_matches_the_eager_update():
    eager, compiled = twins("rnd", rep_dim=16)
    compiled.compile_update()
    assert_metrics(train(eager, 5, True), train(compiled, 5, True))
    assert_same(eager, compiled)
    eager, compiled = twins("ddpg")
    compiled.compile_update()
    assert_metrics(train(eager, 5, False), train(compiled, 5, False))
    assert_same(eager, compiled)
    eager, compiled, replay = sr_twins({"mode": "query"})
    compiled.compile_update()
    batches = [replay.sample(32) for _ in range(5)]
    assert_metrics(sr_train(eager, batches, True), sr_train(compiled, batches, True))
    assert_same(eager, compiled)


@pytest.mark.slow
def test_a_compiled_sr_pretraining_and_finetuning_run_end_to_end(tmp_path: Path, tiny):
    ws = pretrain(tmp_path, [*tiny, *TINY_SR], compile="true", sr="on")
    assert ws.agent.compiled is not None and ws.agent.extra is not None
    run = finetune(tmp_path, [*tiny, *TINY_SR], compile="true", sr="on")
    run.run()
    assert run.agent.compiled is not None and (run.run_dir / "result.json").exists()
    assert run.agent.critic_aggregator_frozen  # and the compiled step left it out


@pytest.mark.slow
def test_a_compiled_pretraining_and_finetuning_run_end_to_end(tmp_path: Path, tiny):
    ws = pretrain(tmp_path, tiny, compile="true")
    assert ws.agent.compiled is not None
    assert (ws.run_dir / "train.csv").read_text().count("\n") > 1
    run = finetune(tmp_path, tiny, compile="true")
    run.run()
    assert run.agent.compiled is not None and (run.run_dir / "result.json").exists()


@pytest.mark.parametrize("betas", [(0.9, 0.999), (0.0, 0.99)])
def test_adam_is_torch_adam(betas):
    """`adam_` (bias corrections as exp(t·log β), all parameters at once) against
    torch.optim.Adam over enough steps for the corrections to matter early and fade late."""
    torch.manual_seed(0)
    shapes = [(7, 5), (5,), (3, 4, 2)]
    ref = [torch.randn(s, requires_grad=True) for s in shapes]
    ours = {str(i): p.detach().clone() for i, p in enumerate(ref)}
    opt = torch.optim.Adam(ref, lr=1e-2, betas=betas, eps=1e-8)
    moments = ([torch.zeros(s) for s in shapes], [torch.zeros(s) for s in shapes],
               [torch.zeros(()) for _ in shapes])  # fmt: skip
    for _ in range(300):
        grads = [torch.randn(s) for s in shapes]
        for p, g in zip(ref, grads, strict=True):
            p.grad = g.clone()
        opt.step()
        adam_(ours, dict(zip(ours, grads, strict=True)), moments, (1e-2, *betas, 1e-8))
    for i, p in enumerate(ref):
        torch.testing.assert_close(ours[str(i)], p.detach(), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(moments[1][i], opt.state[p]["exp_avg_sq"])
    assert all(t.item() == 300 for t in moments[2])
