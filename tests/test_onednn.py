"""`cpu_matmul=onednn` (selfref.agents.onednn): oneDNN's products are the products.

The truths: each product and its gradient computed in float64 by PyTorch's own `F.linear` (so
oneDNN's fp32 result must be within fp32 rounding of it), which op actually ran (a dispatch log,
so a silent fallback to MKL cannot pass), and `DDPG.update` on an identical twin with
`cpu_matmul=blas`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import compose_cfg
from test_compiled import assert_metrics, assert_same, sr_train, sr_twins, train, twins
from test_compiled import state as state_of
from test_methods import ACT as M_ACT
from test_methods import DDPG_CFG as M_DDPG
from test_methods import OBS as M_OBS
from test_methods import random_batch as method_batch
from test_workspace import pretrain
from torch import nn
from torch.func import grad
from torch.fx.experimental.proxy_tensor import make_fx
from torch.utils._python_dispatch import TorchDispatchMode

from selfref.agents import METHODS, make_agent, onednn
from selfref.agents.onednn import OneDNNLinear, RouteProducts, linear, use_onednn
from selfref.errors import ConfigError
from selfref.train.workspace import Workspace

pytestmark = pytest.mark.skipif(not onednn.available(), reason="PyTorch built without oneDNN")
OP = "selfref.linear.default"


class OpLog(TorchDispatchMode):
    """The names of the ATen and custom ops that ran."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        self.ops.append(str(func))
        return func(*args, **(kwargs or {}))


def reference(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    return F.linear(x.double(), w.double(), None if b is None else b.double())


@pytest.mark.parametrize("shape", [(512, 256, 256), (300, 78, 512), (4, 128, 256, 64)])
@pytest.mark.parametrize("bias", [True, False])
def test_a_large_product_runs_in_onednn_and_equals_the_float64_product(shape, bias):
    *rows, k, n = shape
    g = torch.Generator().manual_seed(0)
    x = torch.randn(*rows, k, generator=g, requires_grad=True)
    w = torch.randn(n, k, generator=g, requires_grad=True)
    b = torch.randn(n, generator=g, requires_grad=True) if bias else None
    with OpLog() as log:
        y = linear(x, w, b)
    assert OP in log.ops and "aten.addmm.default" not in log.ops
    torch.testing.assert_close(y.double(), reference(x, w, b), rtol=1e-5, atol=1e-4)
    upstream = torch.randn(y.shape, generator=g)
    inputs = (x, w) if b is None else (x, w, b)
    got = torch.autograd.grad(y, inputs, upstream)
    want = torch.autograd.grad(reference(x, w, b), inputs, upstream.double())
    for a, e in zip(got, want, strict=True):
        torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize(
    ("k", "n", "copied"),
    [
        (78, 256, [(78, 512), (256, 78)]),  # xᵀ for oneDNN, then (xᵀg)ᵀ into w's layout
        (512, 256, [(256, 512)]),  # gᵀ for oneDNN: the transposed form would copy more
    ],
)
def test_a_weight_gradient_copies_the_fewest_values(k, n, copied):
    """dW = gᵀ·x over a batch of 512: oneDNN needs its input contiguous, and gᵀ and xᵀ both
    are not. Either gᵀ (n×512) is copied, or xᵀ (k×512) and then the transposed result back
    into the weight's layout (n×k) when the gradient is accumulated: whichever is fewer values.
    The profiler shows which copies ran; the gradient is checked against float64."""
    g, x = torch.randn(512, n), torch.randn(512, k)
    w = torch.randn(n, k, requires_grad=True)
    y = linear(x, w)
    with torch.profiler.profile(record_shapes=True) as prof:
        y.backward(g)
    shapes = [tuple(e.input_shapes[0]) for e in prof.events() if e.name == "aten::copy_"]
    assert shapes == copied
    assert w.grad is not None
    torch.testing.assert_close(w.grad.double(), g.double().t() @ x.double(), rtol=1e-5, atol=1e-3)


def test_the_module_survives_a_reload():
    """A notebook's autoreload runs the module again: its ops are not defined twice (which
    raises) and still compute. In a fresh interpreter, not to replace this one's classes."""
    code = (
        # the namespace as an earlier version left it: defined, with `linear` alone
        "import importlib, torch; lib = torch.library.Library('selfref', 'DEF'); "
        "lib.define('linear(Tensor x, Tensor weight, Tensor? bias) -> Tensor'); "
        "lib.impl('linear', lambda x, w, b: torch.nn.functional.linear(x, w, b), 'CPU'); "
        "import selfref.agents.onednn as m; importlib.reload(m); "
        "assert hasattr(torch.ops.selfref, 'linear_add'); "
        "x, w = torch.randn(64, 64), torch.randn(64, 64); "
        "assert torch.allclose(m.linear(x, w), x @ w.t(), atol=1e-4); print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_small_or_non_fp32_products_stay_with_pytorch_exactly():
    x, w = torch.randn(512, 256), torch.randn(6, 256)  # an action head: a side under 32
    tiny_x, tiny_w = torch.randn(1, 24), torch.randn(256, 24)  # acting: one row
    with OpLog() as log:
        a = linear(x, w)
        c = linear(tiny_x, tiny_w)
        d = linear(x.double(), torch.randn(256, 256, dtype=torch.float64))
    assert OP not in log.ops
    assert torch.equal(a, F.linear(x, w)) and torch.equal(c, F.linear(tiny_x, tiny_w))
    assert d.dtype == torch.float64


def test_weights_changed_in_place_are_read_again():
    """Adam steps the parameters in place: a cached copy of the weights would go stale."""
    x, w = torch.randn(512, 256), torch.randn(256, 256)
    before = linear(x, w)
    with torch.no_grad():
        w.mul_(-2.0)
    torch.testing.assert_close(linear(x, w).double(), reference(x, w, None), rtol=1e-5,
                               atol=1e-4)  # fmt: skip
    torch.testing.assert_close(linear(x, w), -2.0 * before, rtol=1e-5, atol=1e-4)


def test_use_onednn_keeps_the_parameters_and_their_names():
    net = nn.Sequential(nn.Linear(24, 256), nn.LayerNorm(256), nn.Linear(256, 6))
    params, keys = list(net.parameters()), list(net.state_dict())
    assert use_onednn(net, None) == 2
    assert [type(m) for m in net] == [OneDNNLinear, nn.LayerNorm, OneDNNLinear]
    assert list(net.parameters()) == params and list(net.state_dict()) == keys


def test_the_inductor_pass_routes_the_gradients_products_and_keeps_their_values():
    """`RouteProducts` on the ATen graph of a gradient (as compile=true's is traced): the
    rewritten graph has oneDNN's op in place of every large mm/addmm and computes the same."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(512, 64, generator=g)
    params = {"w1": torch.randn(256, 64, generator=g) / 8, "b1": torch.randn(256, generator=g),
              "w2": torch.randn(128, 256, generator=g) / 16}  # fmt: skip

    def loss(p: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        return F.linear(torch.tanh(F.linear(x, p["w1"], p["b1"])), p["w2"]).square().mean()

    gm = make_fx(grad(loss))(params, x)
    products = ("aten.mm.default", "aten.addmm.default")
    before = sum(str(n.target) in products for n in gm.graph.nodes)
    RouteProducts()(gm.graph)
    gm.recompile()
    after = [str(n.target) for n in gm.graph.nodes]
    assert before >= 4 and after.count(OP) == before and not set(products) & set(after)
    want = grad(loss)({k: v.double() for k, v in params.items()}, x.double())
    for k, v in gm(params, x).items():
        torch.testing.assert_close(v.double(), want[k], rtol=1e-4, atol=1e-6, msg=k)


def test_an_rnd_update_through_onednn_is_the_blas_update_and_deterministic(monkeypatch):
    monkeypatch.setattr(onednn, "_MIN_MACS", 1)  # route the test's small networks too
    blas, routed = twins("rnd", rep_dim=16)
    _, again = twins("rnd", rep_dim=16)
    routed.use_onednn()
    again.use_onednn()
    with OpLog() as log:
        routed_metrics = train(routed, 5, True)
    assert log.ops.count(OP) > 20  # forward and backward products of every network
    assert_metrics(train(blas, 5, True), routed_metrics)
    assert_same(blas, routed)
    train(again, 5, True)
    for a, b in zip(state_of(routed).values(), state_of(again).values(), strict=True):
        assert torch.equal(a, b)  # seeded: bit for bit


def test_an_sr_update_routes_the_aggregators_own_products_too(monkeypatch):
    """SR's attention multiplies outside any nn.Linear (query folds, folded value maps): those
    products go to oneDNN as well, and the update stays the BLAS one."""
    monkeypatch.setattr(onednn, "_MIN_MACS", 1)
    monkeypatch.setattr(onednn, "_MIN_SIDE", 1)
    blas, routed, replay = sr_twins({"mode": "query"})
    routed.use_onednn()
    aggregators = [routed.actor.aggregator, routed.critic.aggregator,
                   routed.critic_target.aggregator]  # fmt: skip
    assert all(a.onednn for a in aggregators)
    batches = [replay.sample(32) for _ in range(4)]
    with OpLog() as log:
        routed_metrics = sr_train(routed, batches, True)
    with_aggregators = log.ops.count(OP)
    assert_metrics(sr_train(blas, batches, True), routed_metrics)
    assert_same(blas, routed)
    for a in aggregators:
        a.onednn = False
    with OpLog() as log:
        sr_train(routed, batches[:1] * 4, True)
    assert with_aggregators > log.ops.count(OP) > 0


def test_a_run_with_cpu_matmul_onednn_trains_through_it(tmp_path: Path, tiny, monkeypatch):
    monkeypatch.setattr(onednn, "_MIN_MACS", 1)
    ws = pretrain(tmp_path, tiny, cpu_matmul="onednn")
    layers = [m for net in (ws.agent.actor, ws.agent.critic, ws.agent.method)
              for m in net.modules() if isinstance(m, nn.Linear)]  # fmt: skip
    assert layers and all(type(m) is OneDNNLinear for m in layers)
    assert (ws.run_dir / "train.csv").read_text().count("\n") > 1


def test_a_bad_cpu_matmul_is_refused_in_one_line(tmp_path: Path, tiny):
    with pytest.raises(ConfigError, match=r"cpu_matmul.*mkl.*blas, onednn") as info:
        cfg = compose_cfg("pretrain", ["agent=rnd", f"root_dir={tmp_path}", "cpu_matmul=mkl",
                                       *tiny])  # fmt: skip
        Workspace(cfg, cfg.run_dir)
    assert "\n" not in str(info.value)
    assert not any(tmp_path.iterdir())


def compiled_gradient_counting(loss, params, x, op, atol):  # type: ignore[no-untyped-def]
    """grad(loss) inside a real `torch.compile` with `RouteProducts` (caches off, so the pass
    runs), checked against the float64 gradient; returns how many `op` nodes each graph had
    after the pass."""
    counts: list[int] = []

    class Counting(RouteProducts):
        def __call__(self, graph: torch.fx.Graph) -> None:
            super().__call__(graph)
            counts.append(sum(n.target is op for n in graph.nodes))

    options = {"post_grad_custom_post_pass": Counting(), "fx_graph_cache": False}
    got = torch.compile(grad(loss), fullgraph=True, options=options)(params, x)
    want = grad(loss)({k: v.double() for k, v in params.items()}, x.double())
    for k, v in got.items():
        torch.testing.assert_close(v.double(), want[k], rtol=1e-4, atol=atol, msg=k)
    return counts


def test_inductor_runs_the_pass_and_the_compiled_gradient_is_right():
    """The graph's products are rewritten, and the compiled gradient equals the float64 one."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(256, 64, generator=g)
    params = {"w": torch.randn(128, 64, generator=g) / 8, "b": torch.randn(128, generator=g)}

    def loss(p: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(F.linear(x, p["w"], p["b"])).square().mean()

    calls = compiled_gradient_counting(loss, params, x, torch.ops.selfref.linear.default, 1e-6)
    assert calls and calls[0] >= 2  # the forward product and the weight gradient's


def test_a_gradient_summed_over_two_consumers_is_one_product_with_the_sum_as_a_post_op():
    """A feature read by two layers gets its gradient as g1·V1 + g2·V2, which inductor writes
    as addmm with a matrix bias: the pass gives it to `selfref::linear_add` (oneDNN adds the
    matrix to the product), and the compiled gradient still equals the float64 one."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(256, 64, generator=g)
    params = {"w": torch.randn(128, 64, generator=g) / 8,
              "v1": torch.randn(96, 128, generator=g) / 8,
              "v2": torch.randn(96, 128, generator=g) / 8}  # fmt: skip

    def loss(p: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        h = torch.tanh(F.linear(x, p["w"]))
        return (torch.tanh(F.linear(h, p["v1"])) * torch.sigmoid(F.linear(h, p["v2"]))).sum()

    added = compiled_gradient_counting(loss, params, x, torch.ops.selfref.linear_add.default, 1e-5)
    assert added == [1]


@pytest.mark.slow
def test_the_compiled_update_through_onednn_matches_the_eager_update(monkeypatch):
    monkeypatch.setattr(onednn, "_MIN_MACS", 1)
    eager, compiled = twins("rnd", rep_dim=16)
    compiled.use_onednn()
    compiled.compile_update()
    assert_metrics(train(eager, 5, True), train(compiled, 5, True))
    assert_same(eager, compiled)
    monkeypatch.setattr(onednn, "_MIN_SIDE", 1)  # SR's tiny test aggregators too
    eager, compiled, replay = sr_twins({"mode": "query"})
    compiled.use_onednn()
    compiled.compile_update()
    batches = [replay.sample(32) for _ in range(5)]
    assert_metrics(sr_train(eager, batches, True), sr_train(compiled, batches, True))
    assert_same(eager, compiled)


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_method_updates_through_onednn_as_through_blas(name, monkeypatch):
    """`cpu_matmul=onednn` covers every method: its networks' products go to oneDNN, and one
    pretraining update (its own step included) equals the BLAS one on a twin."""
    monkeypatch.setattr(onednn, "_MIN_MACS", 1)
    monkeypatch.setattr(onednn, "_MIN_SIDE", 1)
    agents = []
    for _ in range(2):
        torch.manual_seed(0)
        np.random.seed(0)
        agents.append(make_agent(name, M_OBS, M_ACT, torch.device("cpu"), M_DDPG, {}, 0))
    blas, routed = agents
    routed.use_onednn()
    method = blas.method
    assert method is not None
    batch = method_batch(method.skill_dim)
    if method.skill_dim:  # skills of the method's own kind, the same for both
        np.random.seed(1)
        skills = np.stack([method.init_meta()["skill"] for _ in range(batch.obs.shape[0])])
        batch.extras["skill"] = batch.next_extras["skill"] = torch.as_tensor(skills)
    results = []
    for agent in (blas, routed):
        torch.manual_seed(2)
        np.random.seed(2)
        with OpLog() as log:
            results.append(agent.update(batch, step=10, reward_free=True))
        ops = log.ops
    assert ops.count(OP) > 0
    assert_metrics([results[0]], [results[1]])
    # (SMM's ft_returns is its finetuning record, NaN until then.) atol: Adam's first step is
    # ±lr wherever a gradient is nonzero, so a near-zero gradient's rounding moves an entry by
    # a fraction of lr (SMM's VAE: one entry in 22,500 by 5e-5 where steps are 1e-2).
    assert_same(blas, routed, atol=1e-4, skip=("ft_returns",))
