"""Evaluation videos, as URLB's `save_video`: the first episode of an evaluation rendered
off-screen with MuJoCo and written as `<run_dir>/eval_video/<frame>.mp4` (256 × 256, 20 fps,
URLB's camera: 2 for quadruped, 0 elsewhere)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from selfref.errors import ConfigError
from selfref.utils import file_mode

VIDEO_DIR = "eval_video"


def camera_for(domain: str) -> int:
    """URLB pretrain.py's choice (its finetune.py records camera 0 everywhere): the quadruped's
    camera 0 is a fixed one it soon walks out of."""
    return 2 if domain == "quadruped" else 0


def _imageio() -> Any:
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the mp4 writer imageio needs)
    except ImportError:
        raise ConfigError(
            "save_video needs imageio and imageio-ffmpeg: pip install -e '.[video]'"
        ) from None
    return imageio


class VideoRecorder:
    """Collects rendered frames of one episode and writes them as an mp4 (atomically: a run
    killed mid-write leaves no truncated video under the final name)."""

    def __init__(self, directory: Path, camera_id: int = 0, size: int = 256, fps: int = 20) -> None:
        self.imageio = _imageio()
        self.directory, self.camera_id, self.size, self.fps = directory, camera_id, size, fps
        self.frames: list[np.ndarray] = []

    def render(self, env: Any) -> np.ndarray:
        return np.asarray(
            env.physics.render(height=self.size, width=self.size, camera_id=self.camera_id)
        )

    def start(self, env: Any) -> None:
        self.frames = [self.render(env)]

    def record(self, env: Any) -> None:
        self.frames.append(self.render(env))

    def save(self, frame: int) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"{frame}.mp4"
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.mp4", dir=self.directory)
        os.close(fd)
        try:
            self.imageio.mimsave(tmp, self.frames, fps=self.fps, macro_block_size=1)
            os.chmod(tmp, file_mode())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self.frames = []
        return path
