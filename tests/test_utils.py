"""Process-level helpers in `selfref.utils`."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from selfref.utils import StopRequest, first_non_finite, keep_freed_memory

# Minor page faults per 1 MiB activation-sized tensor allocated, written and freed, in a fresh
# process (this one's heap is the test runner's), after the first rounds have grown the heap.
_FAULTS = """
import resource, sys, torch
from selfref.utils import keep_freed_memory
if not keep_freed_memory():
    sys.exit(3)
x = torch.randn(512, 512)
rounds = []
for _ in range(5):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(50):
        y = torch.relu(x)
        del y
    rounds.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 50)
print(min(rounds[2:]))
"""


@pytest.mark.skipif(sys.platform != "linux", reason="glibc's mallopt")
def test_freed_activations_are_reused_without_page_faults() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", _FAULTS], env=env, capture_output=True, text=True)
    if out.returncode == 3:
        pytest.skip("not glibc")
    assert out.returncode == 0, out.stderr
    # Returned to the kernel and mapped again, a 1 MiB buffer faults on each of its 256 pages.
    assert float(out.stdout) < 8


def test_a_users_own_malloc_settings_win(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert keep_freed_memory() is False


def test_first_non_finite_names_the_first_bad_leaf() -> None:
    good = {"a": torch.ones(3), "b": [np.zeros(2), 1.5, None, "text"], "n": torch.arange(3)}
    assert first_non_finite(good) is None
    bad = {**good, "opt": {"state": {4: {"exp_avg_sq": torch.tensor([1.0, float("inf")])}}}}
    assert first_non_finite(bad) == "opt.state.4.exp_avg_sq"
    assert first_non_finite({"x": [np.array([np.nan])]}) == "x.0"
    assert first_non_finite({"mean": float("nan")}) == "mean"
    deep = torch.zeros(1000, 100)
    deep[537, 42] = float("nan")
    assert first_non_finite({"w": torch.ones(3), "v": deep}) == "v"
    assert first_non_finite({"h": torch.tensor([1.0, -float("inf")], dtype=torch.float16)}) == "h"
    assert first_non_finite({"empty": torch.zeros(0)}) is None


def test_stop_request_records_the_first_signal_and_a_second_ctrl_c_stops_at_once() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with StopRequest() as stop:
        os.kill(os.getpid(), signal.SIGUSR2)
        assert stop.signum == signal.SIGUSR2 and stop.name == "SIGUSR2"
        os.kill(os.getpid(), signal.SIGTERM)  # Slurm's SIGTERM after its SIGUSR2: ignored
        assert stop.signum == signal.SIGUSR2
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while stopping: at once
    assert signal.getsignal(signal.SIGTERM) is before  # handlers put back
