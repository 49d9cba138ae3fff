"""Run logs: CSV files (train.csv, eval.csv), TensorBoard events and a console progress line.

Metrics are averaged between log points (as URLB's meters do) and written under namespaced keys
(`train/...`, `eval/...`, `intr/...`). On resume, rows past the checkpoint are dropped so that the
logs read as one uninterrupted run.
"""

from __future__ import annotations

import csv
import datetime
import secrets
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from selfref.errors import ConfigError, first_line
from selfref.utils import atomic_write_text


class CSVLog:
    """A CSV file whose header grows when new keys appear (metrics start after the seed frames)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: list[dict[str, Any]] = []
        self.header: list[str] = []
        if path.exists():
            with path.open(newline="") as f:
                reader = csv.DictReader(f)
                self.header = list(reader.fieldnames or [])
                self.rows = list(reader)

    def truncate_after(self, frame: int) -> None:
        self.rows = [r for r in self.rows if float(r.get("frame", 0)) <= frame]
        self._rewrite()

    def _rewrite(self) -> None:
        lines: list[str] = []
        writer = csv.DictWriter(_ListWriter(lines), fieldnames=self.header, restval="")
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(self.path, "".join(lines))

    def append(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        new = [k for k in row if k not in self.header]
        if new or not self.path.exists():
            self.header += new
            self._rewrite()
            return
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.header, restval="").writerow(row)


class _ListWriter:
    def __init__(self, lines: list[str]) -> None:
        self.lines = lines

    def write(self, s: str) -> int:
        self.lines.append(s)
        return len(s)


class Logger:
    def __init__(
        self,
        run_dir: Path,
        total_frames: int,
        tag: str,
        resume_frame: int = 0,
        next_eval_frame: int = 0,
        tb: bool = True,
        wandb: Any = None,
    ) -> None:
        """On resume from a checkpoint at `resume_frame`, train rows after it and eval rows from
        `next_eval_frame` on (evaluations the checkpoint had not yet done) are dropped. `wandb`:
        a W&B run (`start_wandb`) that gets every row and video too."""
        self.wandb = wandb
        self.run_dir = run_dir
        self.total_frames, self.tag = total_frames, tag
        self.csv = {"train": CSVLog(run_dir / "train.csv"), "eval": CSVLog(run_dir / "eval.csv")}
        if self.csv["train"].rows:
            self.csv["train"].truncate_after(resume_frame)
        if self.csv["eval"].rows:
            self.csv["eval"].truncate_after(min(resume_frame, next_eval_frame - 1))
        self.meters: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])  # type: ignore[arg-type]
        self.writer = None
        if tb:
            from torch.utils.tensorboard import SummaryWriter

            # Events after the checkpoint's frame are from the killed part of the run.
            purge = resume_frame + 1 if resume_frame else None
            self.writer = SummaryWriter(str(run_dir / "tb"), purge_step=purge)
        self._last_time = time.perf_counter()
        self._last_frame = resume_frame

    def add_metrics(self, metrics: dict[str, float]) -> None:
        for k, v in metrics.items():
            meter = self.meters[k]
            meter[0] += v
            meter[1] += 1

    def fps(self, frame: int) -> float:
        now = time.perf_counter()
        fps = (frame - self._last_frame) / max(now - self._last_time, 1e-9)
        self._last_time, self._last_frame = now, frame
        return fps

    def log(self, kind: str, frame: int, values: dict[str, float]) -> dict[str, float]:
        """Write one row (the given values plus the averaged meters, for `train`)."""
        row: dict[str, float] = {"frame": frame, **values}
        if kind == "train":
            row.update({k: s / n for k, (s, n) in self.meters.items() if n})
            self.meters.clear()
        self.csv[kind].append(row)
        if self.writer is not None:
            for k, v in row.items():
                if k == "frame":
                    continue
                key = k if "/" in k else f"{kind}/{k}"
                self.writer.add_scalar(key, float(v), frame)
        if self.wandb is not None:
            self.wandb.log(
                {(k if "/" in k else f"{kind}/{k}"): float(v) for k, v in row.items()},
                step=frame,
            )
        return row

    def add_video(self, path: Path, frame: int) -> None:
        """An evaluation video (the mp4 is in the run directory already; W&B gets a copy)."""
        if self.wandb is not None:
            import wandb

            self.wandb.log({"eval/video": wandb.Video(str(path), format="mp4")}, step=frame)

    def console(self, kind: str, frame: int, row: dict[str, float]) -> None:
        fps = row.get("fps", 0.0)
        eta = ""
        if kind == "train" and fps > 0:
            left = max(self.total_frames - frame, 0) / fps
            eta = f" | eta {datetime.timedelta(seconds=int(left))}"
        pct = 100.0 * frame / max(self.total_frames, 1)
        parts = [
            f"{self.tag} {kind:5s}",
            f"frame {frame:,}/{self.total_frames:,} ({pct:4.1f}%)",
            f"ep {int(row.get('episode', 0))}",
            f"return {row.get('episode_reward', float('nan')):.1f}",
        ]
        if kind == "train":
            parts.append(f"{fps:.0f} fps{eta}")
        print(" | ".join(parts), file=sys.stdout, flush=True)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.flush()
            self.writer.close()
        if self.wandb is not None:
            self.wandb.finish()


WANDB_ID_FILE = "wandb_id"


def start_wandb(run_dir: Path, project: str, group: str, name: str, config: dict[str, Any]) -> Any:
    """A W&B run for this run directory, as URLB's `use_wandb` (project, the agent as group).
    Its id is kept in the run directory, so a resumed run continues the same W&B run (W&B drops
    the steps it already has, the ones the checkpoint is behind). `WANDB_MODE=offline` writes
    to `<run_dir>/wandb` with no network; `wandb sync` uploads it later."""
    try:
        import wandb
    except ImportError:
        raise ConfigError("use_wandb=true needs wandb: pip install -e '.[wandb]'") from None
    id_file = run_dir / WANDB_ID_FILE
    run_id = id_file.read_text().strip() if id_file.is_file() else secrets.token_hex(6)
    if not id_file.is_file():
        atomic_write_text(id_file, run_id + "\n")
    try:
        return wandb.init(
            project=project,
            group=group,
            name=name,
            id=run_id,
            resume="allow",
            config=config,
            dir=str(run_dir),
        )
    except Exception as exc:  # wandb's errors (no login, no network) share no base class
        raise ConfigError(
            f"use_wandb=true: W&B did not start ({first_line(exc)}); run `wandb login`, set "
            "WANDB_API_KEY, or WANDB_MODE=offline"
        ) from None
