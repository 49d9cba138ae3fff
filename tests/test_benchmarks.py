"""The benchmarks keep running as the code changes: each one's own code on tiny settings (no
timing is asserted; benchmarks report, tests assert), and update_threads.py's sample sorting."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).parent.parent / "benchmarks"


@pytest.fixture(autouse=True)
def _benchmarks_on_path(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # they import each other as scripts do


@pytest.mark.parametrize("name", sorted(p.stem for p in BENCHMARKS.glob("*.py")))
def test_every_benchmark_imports(name: str) -> None:
    importlib.import_module(name)


def test_perf_samples_sort_per_thread() -> None:
    update_threads = importlib.import_module("update_threads")
    # `perf script -F tid,ip,sym,dso` lines: tid, address, symbol (dso)
    lib = "(/venv/torch/lib/libtorch_cpu.so)"
    script = "\n".join(
        [
            f"101 7f01 mkl_blas_def_sgemm_kernel_0_zen {lib}",
            f"101 7f02 mkl_blas_def_sgemm_kernel_0_zen {lib}",
            f"101 7f03 mkl_blas_def_sgemm_scopy_right16_bdz {lib}",
            "101 7f04 _PyEval_EvalFrameDefault (/usr/lib/libpython3.11.so.1.0)",
            f"102 7f05 mkl_vml_kernel_sTanh_EXHAynn {lib}",
            "102 7f06 [unknown] (/usr/lib/libgomp.so.1)",
            "102 7f07 [unknown] (/usr/lib/libgomp.so.1)",
            f"102 7f08 c10::function_ref<void (char**, long const*, long)>::callback_fn {lib}",
        ]
    )
    shares = update_threads.shares(script)
    # Thread 101 waits least, so it is the main thread.
    assert list(shares) == ["main", "worker 1"]
    main, worker = shares["main"], shares["worker 1"]
    assert (main["gemm"], main["gemm packing"], main["framework"]) == (0.5, 0.25, 0.25)
    assert (worker["vector math"], worker["openmp wait"], worker["aten kernels"]) == (
        0.25,
        0.5,
        0.25,
    )
    assert main["samples"] == worker["samples"] == 4


@pytest.mark.slow
def test_update_benchmarks_run(capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    threads = torch.get_num_threads()
    try:
        update_phases = importlib.import_module("update_phases")
        figures = update_phases.phases("walker", updates=2, repeats=1)
        assert figures["gflop"] > 0 and figures["update_ms"] > 0
        sr_overhead = importlib.import_module("sr_overhead")
        overhead = sr_overhead.update_overhead("walker", repeats=1)
        # The FLOP counts are exact: an SR update does more matmul work than a plain one.
        assert overhead["gflop_on"] > overhead["gflop_off"] > 0
    finally:
        torch.set_num_threads(threads)


@pytest.mark.slow
def test_train_speed_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    train_speed = importlib.import_module("train_speed")
    out = tmp_path / "speed.json"
    argv = ["train_speed.py", "--domains", "walker", "--episodes", "2", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    train_speed.main()
    assert out.exists() and "NaN" not in out.read_text()


def test_onednn_update_times_both_libraries_per_product(monkeypatch: pytest.MonkeyPatch) -> None:
    onednn_update = importlib.import_module("onednn_update")
    monkeypatch.setattr(onednn_update, "SHAPES", [(64, 32, 48)])
    rows = onednn_update.products()
    assert [r["product"] for r in rows] == ["forward", "dx", "dW"]
    assert all(r["mkl_us"] > 0 and r["onednn_us"] > 0 for r in rows)


@pytest.mark.parametrize(
    ("variant", "expected"),
    [
        ("rnd", ["sr=off", "compile=false", "cpu_matmul=blas"]),
        ("rnd_onednn", ["sr=off", "compile=false", "cpu_matmul=onednn"]),
        ("rnd_sr_onednn_compiled", ["sr=on", "compile=true", "cpu_matmul=onednn"]),
    ],
)
def test_vs_urlb_runs_each_variant_with_its_settings(
    variant: str, expected: list[str], tmp_path: Path
) -> None:
    vs_urlb = importlib.import_module("vs_urlb")
    setup = vs_urlb.Setup(tmp_path, tmp_path, 7010, 2, [])
    cmd = vs_urlb.command(variant, "walker", tmp_path / "run", setup)
    assert all(e in cmd for e in expected), cmd


def test_update_profile_sums_the_time_by_the_library_that_ran() -> None:
    update_profile = importlib.import_module("update_profile")
    dnnl = update_profile.profile_update("walker", False, False, True, updates=2)
    blas = update_profile.profile_update("walker", False, False, False, updates=2)
    assert dnnl["by_kind_ms"]["onednn products"] > 0 and dnnl["profiled_ms"] > 0
    assert "onednn products" not in blas["by_kind_ms"]
    assert blas["by_kind_ms"]["MKL products (mm, addmm)"] > 0
    assert update_profile.kind_of("## Call CompiledFxGraph abc ##").startswith("inductor")
