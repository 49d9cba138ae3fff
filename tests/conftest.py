"""Shared fixtures: Hydra configs composed in-process, and tiny-network overrides for fast runs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from fake_env import fake_env  # noqa: F401  (a fixture: loop tests on a tiny stand-in env)
from hydra import compose, initialize_config_dir

from selfref.config import CONFIG_PATH

# Plain asserts in the shared test helpers get pytest's detailed failure messages too.
pytest.register_assert_rewrite("helpers")

# Unit tests use tiny tensors: extra intra-op threads only add synchronisation (and on a shared
# 2-core machine, oversubscription).
torch.set_num_threads(1)

#: Overrides that keep CLI runs to seconds: tiny networks, few seed frames, no TensorBoard.
TINY = [
    "ddpg.hidden_dim=32",
    "ddpg.batch_size=32",
    "num_seed_frames=500",
    "replay.capacity=20000",
    "tensorboard=false",
    "device=cpu",
    "torch_threads=1",  # tiny networks: threads only add synchronisation
]


#: Tiny Self-Reference (with `sr=on`): at action_repeat=2 episodes are 500 steps, so a 600-state
#: window evicts in the second episode and a 128-step rollout fills mid-episode. Fewer PPO
#: epochs/minibatches than CleanRL's keep the PPO updates from dominating the runtime.
TINY_SR = [
    "sr.window=600",
    "sr.ppo.num_steps=128",
    "sr.ppo.update_epochs=2",
    "sr.ppo.num_minibatches=4",
    "sr.ref_dim=16",
    "sr.heads=2",
    "action_repeat=2",
]


def compose_cfg(config: str, overrides: list[str]):
    with initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3"):
        return compose(config_name=config, overrides=overrides)


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 300
) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(
        [sys.executable, "-m", "selfref", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=timeout,
    )


@pytest.fixture
def tiny() -> list[str]:
    return list(TINY)
