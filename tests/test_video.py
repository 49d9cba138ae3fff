"""Evaluation videos (`save_video`) and Weights & Biases logging (`use_wandb`)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TINY

from selfref import envs, schema
from selfref.errors import ConfigError
from selfref.train import logger as logger_module
from selfref.train import video as video_module

MAZE = "point_mass_maze_reach_top_left"


@pytest.mark.parametrize("value", ["maybe", 1, "True", None])
def test_save_video_refuses_anything_but_false_true_last(value) -> None:
    with pytest.raises(ConfigError, match=r"save_video=.* is invalid; valid values: false, true"):
        schema.check_save_video(value)
    assert schema.check_save_video("last") == "last"


def test_missing_packages_are_one_line_naming_what_to_install(monkeypatch, tmp_path) -> None:
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # an import of it fails
    with pytest.raises(ConfigError, match=r"pip install -e '\.\[video\]'"):
        video_module.VideoRecorder(tmp_path)
    monkeypatch.setitem(sys.modules, "wandb", None)
    with pytest.raises(ConfigError, match=r"pip install -e '\.\[wandb\]'"):
        logger_module.start_wandb(tmp_path, "p", "g", "n", {})


def test_rendering_cannot_be_switched_on_after_dm_control_loaded_without_it() -> None:
    envs.make(MAZE, 0)  # loads dm_control with this process's MUJOCO_GL
    backend = sys.modules["dm_control._render"].BACKEND
    if backend != "off":
        pytest.skip(f"this test process renders (MUJOCO_GL={backend})")
    with pytest.raises(ConfigError, match="set MUJOCO_GL=egl"):
        envs.enable_rendering()


@pytest.mark.skipif(sys.platform != "linux", reason="off-screen OpenGL as on the CI machines")
@pytest.mark.slow
def test_a_cpu_run_writes_a_decodable_video_of_its_final_evaluation(tmp_path) -> None:
    """A fresh process (dm_control reads MUJOCO_GL once): a short finetune on the maze whose only
    evaluation is its final one, with W&B offline. At action_repeat 4 an episode is 250 steps:
    the video has the reset frame and one per step, 256 × 256 as URLB's."""
    pytest.importorskip("imageio_ffmpeg")
    pytest.importorskip("wandb")
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    env["WANDB_MODE"] = "offline"
    args = [
        *TINY,
        "agent=ddpg",
        f"task={MAZE}",
        "action_repeat=4",
        "num_seed_frames=500",
        "num_train_frames=1000",
        "eval_every_frames=0",
        "num_eval_episodes=1",
        "save_video=last",
        "use_wandb=true",
        f"root_dir={tmp_path}",
    ]
    cmd = [sys.executable, "-m", "selfref", "finetune", *args]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    if out.returncode and "OpenGL library and none was found" in out.stderr:
        pytest.skip("no off-screen OpenGL library on this machine")
    assert out.returncode == 0, out.stderr[-2000:]
    (run_dir,) = (tmp_path / "finetune").glob("*/*/*/*")
    result = json.loads((run_dir / "result.json").read_text())
    (path,) = (run_dir / "eval_video").iterdir()
    assert path.name == f"{result['finetune_frames']}.mp4"

    import imageio.v2 as imageio

    reader = imageio.get_reader(path)
    frames = [frame for frame in reader]
    assert len(frames) == 1000 // 4 + 1
    assert frames[0].shape == (256, 256, 3)
    assert len({frame.tobytes() for frame in frames[:: len(frames) // 5]}) > 1  # it moves
    # Outputs get the umask's permissions, not mkstemp's 0600.
    mask = os.umask(0)
    os.umask(mask)
    for name in ("result.json", "config.yaml", f"eval_video/{path.name}"):
        assert stat.S_IMODE((run_dir / name).stat().st_mode) == 0o666 & ~mask
    # W&B, offline: the same run id is kept for a resume, and the video went there too.
    run_id = (run_dir / "wandb_id").read_text().strip()
    (offline,) = (run_dir / "wandb").glob(f"offline-run-*-{run_id}")
    assert list(Path(offline).rglob("*.mp4"))
