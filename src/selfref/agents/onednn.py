"""`cpu_matmul=onednn`: the networks' fp32 products on a CPU through oneDNN instead of MKL.

Why: PyTorch's CPU wheels send every fp32 product to MKL, and on AMD CPUs MKL runs its generic
Zen kernels (`mkl_blas_def_sgemm_kernel_0_zen` under perf), not its AVX-512 ones. oneDNN, which
the same wheels ship, picks its kernels by the CPU's instruction set and runs AVX-512 there: a
512×256 by 256×1024 product took 0.79 ms against MKL's 1.52 on this project's 2-core AMD EPYC
(Zen 5) VM (`benchmarks/onednn_update.py`). PyTorch routes fp32 products to oneDNN itself only
on aarch64 or at reduced precision (`matmul_precision`, bf16 inputs); this routes them at full
precision: IEEE fp32 products with fp32 accumulation, summed in another order than MKL's, so
runs are deterministic but not bit-identical to `cpu_matmul=blas` (`tests/test_onednn.py`).

How: `selfref::linear`, one custom op (oneDNN's linear; its gradient in `_Linear`), is what
every `nn.Linear` of the agent's networks calls after `use_onednn` (`OneDNNLinear`), and SR's
aggregators call for their own products (`addmm`). With `compile=true` the networks trace as
plain `F.linear`, and an inductor pass (`RouteProducts`) puts the op in place of the graph's
large products, the gradient's included; the op is opaque to inductor, one kernel call
(inductor's own oneDNN lowering needs frozen weights). Products too small to repay oneDNN's
~20 µs per call, and tensors not on a CPU or not fp32, take PyTorch's own path.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch._inductor.custom_graph_pass import CustomGraphPass

from selfref.errors import ConfigError

#: Below this many multiply-adds (m·k·n), or with a side under `_MIN_SIDE`, a product stays
#: with MKL: oneDNN's per-call cost (~20 µs: its primitive cache) exceeds what its kernels save,
#: and on a thin side (walker's 24-d states, an action head) MKL was as fast or faster
#: (`benchmarks/onednn_update.py`).
_MIN_MACS = 1 << 20
_MIN_SIDE = 32


def available() -> bool:
    """Whether this PyTorch build has oneDNN (every official x86 and aarch64 wheel does)."""
    return bool(torch.backends.mkldnn.is_available())


def _onednn_linear(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")


def _onednn_linear_add(x: Tensor, other: Tensor, weight: Tensor) -> Tensor:
    """other + x·weightᵀ, the sum a post-op of the product (a gradient's two terms summed)."""
    return torch.ops.mkldnn._linear_pointwise.binary(x, other, weight, None, "add")


def _fake(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    return x.new_empty((*x.shape[:-1], weight.shape[0]))


def _fake_add(x: Tensor, other: Tensor, weight: Tensor) -> Tensor:
    return x.new_empty((*x.shape[:-1], weight.shape[0]))


# selfref's own ops, each registered once per process: `importlib.reload` (a notebook's
# autoreload, perhaps of a newer version with more ops) runs this module again, and defining an
# op twice raises.
# A Library unregisters its ops when collected: the list outlives a reload.
_LIBS: list[torch.library.Library] = globals().get("_LIBS", [])
for _name, _schema, _impl, _fake_impl in (
    ("linear", "(Tensor x, Tensor weight, Tensor? bias) -> Tensor", _onednn_linear, _fake),
    ("linear_add", "(Tensor x, Tensor other, Tensor weight) -> Tensor", _onednn_linear_add,
     _fake_add),
):  # fmt: skip
    if not hasattr(torch.ops.selfref, _name):
        _lib = torch.library.Library("selfref", "FRAGMENT")
        _lib.define(_name + _schema)
        _lib.impl(_name, _impl, "CPU")
        torch.library.register_fake(f"selfref::{_name}", _fake_impl, lib=_lib)
        _LIBS.append(_lib)


def _routed(a: Tensor, b: Tensor, m: int, k: int, n: int) -> bool:
    """Whether an m×k by k×n product of `a` and `b` (tensors or the graph's fake ones) goes to
    oneDNN: fp32 on a CPU, and large enough to pay."""
    return (
        a.device.type == "cpu"
        and a.dtype == b.dtype == torch.float32
        and m * k * n >= _MIN_MACS
        and min(m, k, n) >= _MIN_SIDE
    )


def _transposed_pays(a: Tensor, b: Tensor) -> bool:
    """Whether a @ b is cheaper as (bᵀ @ aᵀ)ᵀ = `linear(bᵀ, a)ᵀ`: oneDNN's input (not its weight)
    must be contiguous, so `linear(a, bᵀ)` copies a non-contiguous a (m·k values), and the
    transposed form a non-contiguous bᵀ (n·k) plus its transposed result back into row-major
    order (m·n: a weight's gradient is accumulated, or read by the compiled graph, in the
    weight's layout). A weight gradient gᵀ·x over a batch has both operands transposed: at
    quadruped's first layer (256 × 78 over 512 rows) the transposed form copies 40k + 20k values
    against 131k."""
    (m, k), n = a.shape, b.shape[1]
    copy_a = 0 if a.is_contiguous() else m * k
    copy_bt = (0 if b.t().is_contiguous() else n * k) + m * n
    return copy_bt < copy_a


def linear(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """`F.linear(x, weight, bias)`, through oneDNN where that pays (see the module's doc).
    Under `torch.compile` it is `F.linear`: there `RouteProducts` reroutes the graph's
    products, the gradient's included (dynamo traces `torch.func`'s gradient through the op,
    not through `_Linear.backward`)."""
    rows = x.numel() // max(x.shape[-1], 1)
    if not torch.compiler.is_compiling() and _routed(x, weight, rows, x.shape[-1], weight.shape[0]):
        return _Linear.apply(x, weight, bias)
    return F.linear(x, weight, bias)


def mm(a: Tensor, b: Tensor) -> Tensor:
    """a @ b (2-D) through `linear`, in whichever orientation copies less (`_transposed_pays`):
    a weight gradient gᵀ·x."""
    if _transposed_pays(a, b):
        return linear(b.t(), a).t()
    return linear(a, b.t())


def addmm(bias: Tensor | None, a: Tensor, b: Tensor, onednn: bool) -> Tensor:
    """`bias + a @ b` (2-D a and b, bias a row or None), through `linear` with `onednn`; for
    modules that multiply outside an `nn.Linear` (SR's aggregators)."""
    if onednn:
        return linear(a, b.t(), bias)
    return a @ b if bias is None else torch.addmm(bias, a, b)


class _Linear(torch.autograd.Function):
    """`selfref::linear` with its gradient: dx = g·W and dW = gᵀ·x, each a product `linear`
    routes on its own shape. (An autograd.Function with `setup_context`, which `torch.func`'s
    transforms in `compile=true` accept; `torch.library.register_autograd` they refuse.)"""

    @staticmethod
    def forward(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:  # type: ignore[override]
        return torch.ops.selfref.linear(x, weight, bias)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Tensor) -> None:  # type: ignore[override]
        x, weight, bias = inputs
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        x, weight = ctx.saved_tensors
        needs = ctx.needs_input_grad
        g2 = grad.reshape(-1, grad.shape[-1])
        gx = gw = gb = None
        if needs[0]:
            gx = linear(g2, weight.t()).view(x.shape)
        if needs[1]:
            gw = mm(g2.t(), x.reshape(-1, x.shape[-1]))
        if ctx.has_bias and needs[2]:
            gb = g2.sum(dim=0)
        return gx, gw, gb


class OneDNNLinear(nn.Linear):
    """`nn.Linear` whose product is `linear` above: the same parameters and state-dict keys."""

    def forward(self, x: Tensor) -> Tensor:
        return linear(x, self.weight, self.bias)


class RouteProducts(CustomGraphPass):
    """An inductor post-grad pass (`compile=true` with `cpu_matmul=onednn`): each fp32 CPU
    `mm(a, b)` and `addmm(bias, a, b)` (unit scales) that `linear` would route becomes
    `selfref::linear(a, bᵀ, bias)` for a row bias, `selfref::linear_add(a, bias, bᵀ)` for a
    matrix one (where the gradient sums two paths' terms, oneDNN adds it as a post-op). After
    the gradient is traced, so the forward's and the backward's products alike; inductor calls
    the op as one opaque kernel."""

    def __call__(self, graph: torch.fx.Graph) -> None:
        aten = torch.ops.aten
        for node in list(graph.nodes):
            if node.op != "call_function":
                continue
            if node.target is aten.mm.default:
                (a, b), bias = node.args, None
            elif node.target is aten.addmm.default and not node.kwargs:
                bias, a, b = node.args
            else:
                continue
            va, vb = a.meta["val"], b.meta["val"]
            if not _routed(va, vb, va.shape[0], *vb.shape):
                continue
            add = False
            if bias is not None:
                shape = bias.meta["val"].shape
                add = shape == (va.shape[0], vb.shape[1])  # a matrix: summed as a post-op
                if not add and shape != (vb.shape[1],):  # oneDNN's bias is a full row: a
                    continue  # broadcast (1,) one is left to MKL
            with graph.inserting_before(node):
                bt = graph.call_function(aten.permute.default, (b, [1, 0]))
                bt.meta["val"] = vb.permute(1, 0)
                if bias is None and _transposed_pays(va, vb):  # (bᵀ·aᵀ)ᵀ
                    out_t = graph.call_function(torch.ops.selfref.linear.default, (bt, a, None))
                    out_t.meta["val"] = va.new_empty((vb.shape[1], va.shape[0]))
                    new = graph.call_function(aten.permute.default, (out_t, [1, 0]))
                    new.meta.update(node.meta)
                    new.meta["val"] = out_t.meta["val"].permute(1, 0)
                else:
                    args: tuple[Any, ...]
                    if add:
                        args, op = (a, bias, bt), torch.ops.selfref.linear_add.default
                    else:
                        args, op = (a, bt, bias), torch.ops.selfref.linear.default
                    new = graph.call_function(op, args)
                    new.meta.update(node.meta)
            node.replace_all_uses_with(new)
            graph.erase_node(node)

    def uuid(self) -> str:
        return f"selfref.onednn.RouteProducts:3:{_MIN_MACS}:{_MIN_SIDE}"


def use_onednn(*modules: nn.Module | None) -> int:
    """Route every `nn.Linear` inside `modules` through `linear`, and set `onednn = True` on
    the modules that multiply on their own (an `onednn` attribute: SR's aggregators, which
    then use `addmm`); returns how many layers. The layers change class in place
    (`OneDNNLinear` adds no state), so optimisers, copies made before and checkpoints all keep
    working."""
    if not available():
        raise ConfigError(
            "cpu_matmul=onednn: this PyTorch build has no oneDNN (mkldnn); valid choices here: blas"
        )
    count = 0
    for module in modules:
        for layer in module.modules() if module is not None else ():
            if type(layer) is nn.Linear:
                layer.__class__ = OneDNNLinear
                count += 1
            elif isinstance(getattr(layer, "onednn", None), bool):
                layer.onednn = True  # type: ignore[assignment]
    return count
