"""`selfref maze`: the paper's point_mass_maze figures — visitation, coverage, the query module.

<agent> (APT by default) is pretrained reward-free on point_mass_maze with and without
Self-Reference for several seeds; every run keeps its final checkpoint, whose replay holds every
visited state in insertion order (a prefix of it is what the run had visited after f frames, so
one run gives all of its budget's quarters). From those states: visitation joint plots, and the
coverage and visitation entropy of a grid over the arena per quarter and seed. The first seed's
SR run is then finetuned on a maze task, and the query module of both the pretrained and the
finetuned agent is drawn along an evaluation episode: the state, its query, and the k
trajectories the query retrieves.

    selfref maze --frames 100000 --seeds 3 torch_threads=1

The runs are the `maze` sweep grid (configs/experiment/maze_{pretrain,finetune}.yaml), run by the
sweep's scheduler: each a real `selfref pretrain|finetune` subprocess, `--workers N` side by side
(each with its share of the cores), the finetuning once its snapshot exists, finished runs
reused. `selfref sweep maze` runs the same runs (also on Slurm). docs/maze.md explains the
figures and the choices behind them.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch
from matplotlib.cm import ScalarMappable
from matplotlib.colors import LogNorm, Normalize
from matplotlib.patches import Circle, Rectangle
from omegaconf import DictConfig, OmegaConf

from selfref import config as selfref_config
from selfref import sweep
from selfref.config import changed_settings
from selfref.errors import ConfigError
from selfref.utils import StopRequest

if TYPE_CHECKING:
    from selfref.train.workspace import Workspace

# --------------------------------------------------------------------------------- geometry
#: Half-width of the square arena (assets/point_mass_maze.xml: a ±0.3 floor and walls).
ARENA = 0.3
#: The point mass's radius: its centre stays this far from every wall.
BALL_RADIUS = 0.01
#: Half-sizes (x, y) of the cross's two bars, both centred on the origin.
BARS: tuple[tuple[float, float], ...] = ((0.18, 0.02), (0.02, 0.18))
#: Cells per side of the coverage grid (20 × 20 cells of 0.03 over the arena).
GRID = 20
#: Default maze task for the finetuning half of the query figure.
TASK = "point_mass_maze_reach_top_left"
DOMAIN = "point_mass_maze"
#: Run settings this command sets itself; the rest of `key=value` passes through.
OWN_KEYS = {
    "agent": "--agent",
    "domain": "(always point_mass_maze)",
    "task": "--task",
    "sr": "(both: sr=off and sr=on)",
    "seed": "--seeds",
    "num_train_frames": "--frames / --finetune-frames",
    "root_dir": "--root",
    "keep_checkpoint": "(always true)",
    "snapshots": "(the budget's quarters)",
    "snapshot_ts": "(the pretraining budget)",
    "snapshot": "(the pretraining run's snapshot)",
}
_EPS = 1e-9  # cell edges are sums of 0.03s: compare with a tolerance


def cell_index(xy: np.ndarray, grid: int = GRID) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of the grid cell holding each position; row 0 is the bottom (y = −0.3).
    Positions on or past the border (contact softness) fall in the border cells."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    ij = np.floor((xy + ARENA) / (2 * ARENA) * grid).astype(np.int64)
    ij = np.clip(ij, 0, grid - 1)
    return ij[:, 1], ij[:, 0]


def wall_cells(grid: int = GRID) -> np.ndarray:
    """(grid, grid) boolean map, [row, column]: the cells the ball's centre can never enter.

    A cell is unreachable when it lies wholly inside a bar grown by the ball's radius (the set
    of centres a bar excludes); cells the wall only partly covers stay reachable, as do the
    border cells beyond the joint limits (±0.29). On the 20 × 20 grid: 44 cells."""
    edges = np.linspace(-ARENA, ARENA, grid + 1)
    lo, hi = edges[:-1], edges[1:]
    blocked = np.zeros((grid, grid), bool)
    for hx, hy in BARS:
        ax, ay = hx + BALL_RADIUS + _EPS, hy + BALL_RADIUS + _EPS
        cols = (lo >= -ax) & (hi <= ax)
        rows = (lo >= -ay) & (hi <= ay)
        blocked |= rows[:, None] & cols[None, :]
    return blocked


def assign_cells(xy: np.ndarray, grid: int = GRID) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of the reachable cell each state counts for: its own cell, or, for a
    state in a wall cell, the nearest reachable one. MuJoCo's soft contacts let a ball pressed
    against a bar sink ≈2 mm into the band its radius excludes, which on this grid is a wall
    cell; such states are visits of the room beside the bar, not lost states."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    rows, cols = cell_index(xy, grid)
    blocked = wall_cells(grid)
    inside = np.flatnonzero(blocked[rows, cols])
    if len(inside):
        free_r, free_c = np.nonzero(~blocked)
        size = 2 * ARENA / grid
        lo_x, lo_y = -ARENA + free_c * size, -ARENA + free_r * size
        p = xy[inside]
        # Distance from each state to each reachable cell's rectangle.
        dx = np.maximum(np.maximum(lo_x - p[:, :1], p[:, :1] - (lo_x + size)), 0.0)
        dy = np.maximum(np.maximum(lo_y - p[:, 1:], p[:, 1:] - (lo_y + size)), 0.0)
        nearest = np.argmin(np.hypot(dx, dy), axis=1)
        rows, cols = rows.copy(), cols.copy()
        rows[inside], cols[inside] = free_r[nearest], free_c[nearest]
    return rows, cols


def visit_counts(xy: np.ndarray, grid: int = GRID) -> np.ndarray:
    """(grid, grid) number of states per cell, [row, column] (wall cells stay 0)."""
    rows, cols = assign_cells(xy, grid)
    counts = np.zeros((grid, grid), np.int64)
    np.add.at(counts, (rows, cols), 1)
    return counts


#: The four rooms by the signs of (x, y); the mass starts in the top-left one, so the
#: bottom-right room, behind both of the cross's arms, is the hardest to reach.
ROOMS: dict[str, tuple[int, int]] = {
    "top_left": (-1, 1),
    "top_right": (1, 1),
    "bottom_left": (-1, -1),
    "bottom_right": (1, -1),
}
FAR_ROOM = "bottom_right"


def cell_stats(counts: np.ndarray) -> dict[str, float]:
    """From one `visit_counts` grid: coverage, normalised entropy, visited reachable cells and
    each room's coverage (`room_<name>`), so a table row assigns its states to cells once."""
    grid = counts.shape[0]
    reachable = ~wall_cells(grid)
    visited = (counts > 0) & reachable
    total = counts[reachable].sum()
    p = counts[visited] / max(total, 1)
    # Entropy divided by log(#reachable cells): 1 for uniform visitation, 0 for one cell.
    entropy = float(-(p * np.log(p)).sum() / np.log(reachable.sum())) if total else 0.0
    out = {
        "coverage": float(visited.sum() / reachable.sum()),
        "entropy": entropy,
        "cells": int(visited.sum()),
    }
    upper = np.arange(grid) >= grid // 2  # rows (y) and columns (x) in the positive half
    for name, (sx, sy) in ROOMS.items():
        room = (upper == (sy > 0))[:, None] & (upper == (sx > 0))[None, :]
        out[f"room_{name}"] = float(visited[room].sum() / reachable[room].sum())
    return out


def coverage(xy: np.ndarray, grid: int = GRID) -> float:
    """Fraction of the reachable cells holding at least one state."""
    return cell_stats(visit_counts(xy, grid))["coverage"]


def room_coverage(xy: np.ndarray, grid: int = GRID) -> dict[str, float]:
    """Per room, the fraction of its reachable cells holding at least one state."""
    stats = cell_stats(visit_counts(xy, grid))
    return {name: stats[f"room_{name}"] for name in ROOMS}


def visitation_entropy(xy: np.ndarray, grid: int = GRID) -> float:
    """Shannon entropy (nats) of the states' distribution over reachable cells, divided by
    log(#reachable cells): 1 for uniform visitation, 0 for one cell, comparable across grids."""
    return cell_stats(visit_counts(xy, grid))["entropy"]


def quarters(frames: int) -> list[int]:
    """The budget's quarters: the frames the figures look at (25k, 50k, 75k, 100k of 100k)."""
    return [frames * i // 4 for i in range(1, 5)]


# ----------------------------------------------------------------------------------- replay
def rows_at_frame(episode: np.ndarray, num_episodes: int, action_repeat: int, frames: int) -> int:
    """How many replay rows the run had written after its first `frames` frames.

    An episode of T steps writes T transition rows and then its final state's row, so rows are
    not frames. After n = frames // action_repeat steps the replay holds the transitions taken
    at steps 0..n−1 and the final states of the episodes that ended by step n (the next
    episode's first state is written with its first transition). Rows are in insertion order
    (the replay must not have wrapped), so the answer is a prefix.
    `episode`: the replay's per-row episode ids; `num_episodes`: the episodes it closed."""
    episode = np.asarray(episode)
    if len(episode) == 0:
        return 0
    steps = frames // action_repeat
    last_of_episode = np.append(episode[1:] != episode[:-1], True)
    final = last_of_episode & (episode < num_episodes)  # the open episode has no final row
    before: np.ndarray = np.cumsum(~final) - (~final)  # transitions written before each row
    inside = np.where(final, before <= steps, before < steps)
    return int(inside.sum())


@dataclass
class VisitedStates:
    """A finished pretraining run's replay, as far as visitation needs it."""

    obs: np.ndarray  # (rows, obs_dim), in insertion order
    episode: np.ndarray  # (rows,)
    num_episodes: int
    action_repeat: int
    frames: int  # the run's final frame

    def positions(self, frames: int) -> np.ndarray:
        """(n, 2) positions visited in the first `frames` frames."""
        if frames > self.frames:
            raise ConfigError(f"the run has {self.frames} frames, not {frames}")
        n = rows_at_frame(self.episode, self.num_episodes, self.action_repeat, frames)
        return self.obs[:n, :2]


#: A finished pretraining run's visited positions, written beside its summary.json: what the
#: coverage and visitation figures need (≈1 MB at 100k frames), kept with the run's other small
#: outputs so that a finished run outlives its checkpoint (and the machine that held it).
VISITED_NAME = "visited.npz"


def save_visited(run: VisitedStates, path: Path) -> None:
    """The positions (not the whole states) and the episode layout, compressed."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        np.savez_compressed(
            f,
            xy=run.obs[:, :2].astype(np.float32),
            episode=run.episode.astype(np.int64),
            num_episodes=run.num_episodes,
            action_repeat=run.action_repeat,
            frames=run.frames,
        )
    tmp.replace(path)


def load_visited(run_dir: Path) -> VisitedStates:
    """The visited states of a finished run: its `visited.npz` when there is one, else its kept
    final checkpoint's replay (and then it writes the `visited.npz`)."""
    from selfref.train.checkpoint import CHECKPOINT_NAME

    small = run_dir / VISITED_NAME
    if small.is_file():
        with np.load(small) as f:
            return VisitedStates(
                obs=f["xy"],
                episode=f["episode"],
                num_episodes=int(f["num_episodes"]),
                action_repeat=int(f["action_repeat"]),
                frames=int(f["frames"]),
            )
    run = _visited_from_checkpoint(run_dir / CHECKPOINT_NAME, run_dir)
    save_visited(run, small)
    return run


def _visited_from_checkpoint(path: Path, run_dir: Path) -> VisitedStates:
    from selfref.train.checkpoint import read_checkpoint

    if not path.is_file():
        raise ConfigError(
            f"{run_dir} has no {path.name} (it ran with keep_checkpoint=false); "
            "delete the run directory so that `selfref maze` reruns it"
        )
    ckpt = read_checkpoint(path, "delete the run directory so that `selfref maze` reruns it")
    replay, cfg = ckpt["replay"], ckpt["config"]
    arrays = replay["arrays"]
    written = int(replay["num_transitions"]) + int(replay["num_episodes"])
    if int(replay["size"]) != written or int(replay["cursor"]) != written:
        raise ConfigError(
            f"the replay of {run_dir} wrapped (capacity {cfg['replay']['capacity']} < "
            f"{written} rows written): the earliest states are lost; rerun with a larger "
            "replay.capacity"
        )
    action_repeat = int(cfg["action_repeat"])
    return VisitedStates(
        obs=arrays["obs"].numpy(),
        episode=arrays["episode"].numpy(),
        num_episodes=int(replay["num_episodes"]),
        action_repeat=action_repeat,
        frames=int(ckpt["counters"]["global_step"]) * action_repeat,
    )


def coverage_table(
    visited: dict[tuple[str, int], VisitedStates], frames: Sequence[int], grid: int = GRID
) -> pd.DataFrame:
    """One row per (method, seed, frames): coverage, normalised entropy, visited cells, states,
    and each room's coverage (`room_<name>`)."""
    rows = []
    for (method, seed), run in visited.items():
        for f in frames:
            xy = run.positions(f)
            rows.append(
                {
                    "method": method,
                    "seed": seed,
                    "frames": f,
                    **cell_stats(visit_counts(xy, grid)),
                    "states": len(xy),
                }
            )
    return pd.DataFrame(rows)


def summarize(table: pd.DataFrame) -> pd.DataFrame:
    """Mean and standard error over seeds (s.e. 0 with one seed) per method and frames."""
    groups = table.groupby(["method", "frames"], sort=False)
    cols = [c for c in ("coverage", "entropy", f"room_{FAR_ROOM}") if c in table]
    out = groups[cols].mean()
    n = groups.size()
    for col in cols:
        sd = groups[col].std(ddof=1).fillna(0.0)
        out[f"{col}_se"] = sd / np.sqrt(n)
    out["seeds"] = n
    return out.reset_index()


# ---------------------------------------------------------------------------------- drawing
STYLE = {  # the paper's colours: APT green, APT + SR red
    False: {"color": "tab:green", "cmap": "Greens"},
    True: {"color": "tab:red", "cmap": "Reds"},
}


def method_label(agent: str, sr: bool) -> str:
    return f"{agent}+sr" if sr else agent


def display_name(method: str) -> str:
    return method.upper().replace("+SR", " + SR")


def draw_walls(ax: Any, color: str = "0.35") -> None:
    for hx, hy in BARS:
        ax.add_patch(Rectangle((-hx, -hy), 2 * hx, 2 * hy, color=color, lw=0, zorder=3))
    ax.add_patch(
        Rectangle((-ARENA, -ARENA), 2 * ARENA, 2 * ARENA, fill=False, ec="0.2", lw=1, zorder=3)
    )


def _save(fig: Any, stem: Path, pdf: bool = True) -> list[Path]:
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = [stem.with_suffix(".png")] + ([stem.with_suffix(".pdf")] if pdf else [])
    for path in paths:
        fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return paths


def plot_visitation(
    positions: dict[str, dict[int, np.ndarray]], stem: Path, bins: int = 60
) -> list[Path]:
    """Joint plots: rows = methods, columns = frames; each a 2-D density of (x, y) with the
    marginal histograms of x (top) and y (right), all as probabilities on shared scales."""
    methods = list(positions)
    frames = sorted({f for per in positions.values() for f in per})
    edges = np.linspace(-ARENA, ARENA, bins + 1)
    probs: dict[tuple[str, int], np.ndarray] = {}
    marg_max = 0.0
    for m in methods:
        for f in frames:
            xy = positions[m][f]
            h, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], bins=[edges, edges])
            probs[m, f] = h / max(len(xy), 1)
            for axis in (0, 1):
                marg_max = max(marg_max, float(probs[m, f].sum(axis=1 - axis).max(initial=0)))
    nonzero = [p[p > 0] for p in probs.values() if np.any(p > 0)]
    vmin = min(float(p.min()) for p in nonzero) if nonzero else 1e-6
    vmax = max(float(p.max()) for p in nonzero) if nonzero else 1.0
    norm = LogNorm(vmin=vmin, vmax=max(vmax, vmin * 1.01))
    fig = plt.figure(figsize=(3.3 * len(frames), 3.5 * len(methods)))
    outer = fig.add_gridspec(len(methods), len(frames), wspace=0.25, hspace=0.3)
    for r, m in enumerate(methods):
        style = STYLE["+sr" in m]
        for c, f in enumerate(frames):
            inner = outer[r, c].subgridspec(
                2, 2, width_ratios=(4, 1), height_ratios=(1, 4), wspace=0.04, hspace=0.04
            )
            ax = fig.add_subplot(inner[1, 0])
            top = fig.add_subplot(inner[0, 0], sharex=ax)
            right = fig.add_subplot(inner[1, 1], sharey=ax)
            p = probs[m, f]
            ax.pcolormesh(edges, edges, np.ma.masked_equal(p.T, 0), cmap=style["cmap"], norm=norm)
            draw_walls(ax)
            ax.set(xlim=(-ARENA, ARENA), ylim=(-ARENA, ARENA), aspect="equal")
            ax.tick_params(labelsize=6)
            width = edges[1] - edges[0]
            top.bar(edges[:-1], p.sum(axis=1), width=width, align="edge", color=style["color"])
            right.barh(edges[:-1], p.sum(axis=0), height=width, align="edge", color=style["color"])
            top.set_ylim(0, marg_max * 1.05)
            right.set_xlim(0, marg_max * 1.05)
            top.tick_params(labelbottom=False, labelsize=5)
            right.tick_params(labelleft=False, labelsize=5)
            top.set_title(f"{display_name(m)}, {f / 1000:g}k frames", fontsize=8)
            n = len(positions[m][f])
            ax.text(-0.29, -0.29, f"{n:,} states", fontsize=6, va="bottom")
            if c == 0:
                ax.set_ylabel("y", fontsize=7)
            if r == len(methods) - 1:
                ax.set_xlabel("x", fontsize=7)
    fig.suptitle(
        "Visitation during reward-free pretraining on point_mass_maze "
        "(density per bin as a probability; margins: normalised probability)",
        fontsize=9,
    )
    return _save(fig, stem)


def plot_coverage(table: pd.DataFrame, stem: Path) -> list[Path]:
    """Coverage, normalised visitation entropy and the far room's coverage against frames: each
    seed, and mean ± s.e."""
    summary = summarize(table)
    titles = {
        "coverage": "coverage (fraction of reachable cells visited)",
        "entropy": "visitation entropy / log(#reachable cells)",
        f"room_{FAR_ROOM}": f"coverage of the {FAR_ROOM.replace('_', '-')} room "
        "(farthest from the start)",
    }
    titles = {k: v for k, v in titles.items() if k in table}
    fig, axes = plt.subplots(1, len(titles), figsize=(4.5 * len(titles), 3.4))
    for ax, col in zip(axes, titles, strict=True):
        for m in table["method"].unique():
            style = STYLE["+sr" in m]
            per = table[table["method"] == m]
            ax.scatter(per["frames"], per[col], s=10, color=style["color"], alpha=0.35, lw=0)
            s = summary[summary["method"] == m]
            n = int(s["seeds"].max())
            ax.errorbar(
                s["frames"],
                s[col],
                yerr=s[f"{col}_se"],
                color=style["color"],
                marker="o",
                ms=4,
                capsize=3,
                label=f"{display_name(m)} ({f'mean ± s.e., {n} seeds' if n > 1 else '1 seed'})",
            )
        ax.set(xlabel="pretraining frames", title=titles[col], ylim=(0, 1.02))
        ax.title.set_fontsize(9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return _save(fig, stem)


@dataclass
class QueryTrace:
    """One evaluation episode of an SR agent: per step its state, query and retrieved states."""

    states: np.ndarray  # (T, obs_dim)
    queries: np.ndarray  # (T, obs_dim): the query module's mean output
    references: np.ndarray  # (T, k, D, obs_dim): the k retrieved trajectories, in time order
    retrievable: np.ndarray  # (n, 2): positions of the memory's retrievable window
    cosine: np.ndarray  # (T,): mean cosine similarity of the retrieved keys to the query
    episode_return: float
    label: str = ""
    target: tuple[float, float] | None = None  # the finetuning task's target
    show_return: bool = True  # pretraining ignores the task reward: no return to show


def panel_steps(length: int, panels: int) -> list[int]:
    """Steps spread evenly over an episode (its first and last step included)."""
    return sorted({round(float(t)) for t in np.linspace(0, length - 1, panels)})


def plot_queries(trace: QueryTrace, path: Path, panels: int = 4) -> Path:
    """An overview of the episode (states and queries shaded by time), then one panel per chosen
    step: the state (blue), its query (red star; x, y of a 4-d query) and the k retrieved
    trajectories, each state coloured by its step index 0..D−1, over the retrievable states."""
    steps = panel_steps(len(trace.states), panels)
    D = trace.references.shape[2]
    fig, axes = plt.subplots(1, len(steps) + 1, figsize=(3.1 * (len(steps) + 1) + 0.6, 3.5))
    lim = max(ARENA + 0.02, float(np.abs(trace.queries[:, :2]).max()) + 0.02)
    bins = np.linspace(-ARENA, ARENA, 61)
    h, _, _ = np.histogram2d(trace.retrievable[:, 0], trace.retrievable[:, 1], bins=[bins, bins])

    def base(ax: Any) -> None:
        ax.pcolormesh(
            bins,
            bins,
            np.ma.masked_equal(h.T, 0),
            cmap="Blues",
            alpha=0.45,
            norm=LogNorm(vmin=1, vmax=max(h.max(), 2)),
        )
        draw_walls(ax)
        if trace.target is not None:
            ax.add_patch(Circle(trace.target, 0.015, fc="gold", ec="k", lw=0.8, zorder=6))
        ax.set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", xticks=[], yticks=[])

    t = np.arange(len(trace.states))
    ax = axes[0]
    base(ax)
    ax.scatter(*trace.states[:, :2].T, c=t, cmap="Blues", s=4, vmin=-0.3 * len(t), zorder=4)
    ax.scatter(*trace.queries[:, :2].T, c=t, cmap="Reds", s=4, vmin=-0.3 * len(t), zorder=4)
    title = "episode: states (blue), queries (red);\nbackground: retrievable states"
    if trace.show_return:
        title += f"; return {trace.episode_return:.1f}"
    ax.set_title(title, fontsize=7)
    cmap = plt.get_cmap("viridis")
    step_norm = Normalize(0, max(D - 1, 1))
    for ax, step in zip(axes[1:], steps, strict=True):
        base(ax)
        ax.plot(*trace.states[: step + 1, :2].T, color="tab:blue", lw=0.6, alpha=0.5, zorder=4)
        for traj in trace.references[step]:
            ax.plot(*traj[:, :2].T, color="0.3", lw=0.6, zorder=5)
            ax.scatter(  # step 0 largest, so that states of a slow trajectory stay visible
                *traj[:, :2].T,
                c=np.arange(D),
                cmap=cmap,
                norm=step_norm,
                s=np.linspace(30, 8, D),
                ec="k",
                lw=0.2,
                zorder=6,
            )
        s, q = trace.states[step, :2], trace.queries[step, :2]
        ax.plot([s[0], q[0]], [s[1], q[1]], color="tab:red", lw=0.8, ls="--", zorder=7)
        ax.scatter(*s, s=45, color="tab:blue", ec="k", lw=0.8, zorder=8, label="state")
        ax.scatter(*q, s=90, marker="*", color="tab:red", ec="k", lw=0.6, zorder=8, label="query")
        ax.set_title(f"step {step}: key cosine {trace.cosine[step]:.2f}", fontsize=8)
    axes[1].legend(fontsize=6, loc="lower left")
    bar = fig.colorbar(
        ScalarMappable(norm=step_norm, cmap=cmap), ax=axes.tolist(), fraction=0.012, pad=0.01
    )
    bar.set_label("step in a retrieved trajectory", fontsize=7)
    bar.set_ticks(range(D))
    fig.suptitle(trace.label, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- the runs
def compose(config: str, overrides: list[str]) -> DictConfig:
    """The run's config exactly as `selfref <config>` would build it; safe to call from several
    threads at once (`--workers`)."""
    return selfref_config.compose(config, overrides, context=f"bad override for selfref {config}")


def check_extra(extra: Sequence[str]) -> None:
    for item in extra:
        key = item.partition("=")[0].lstrip("+~")
        if "=" not in item or not key:
            raise ConfigError(f"expected key=value overrides, got {item!r}")
        if key in OWN_KEYS:
            raise ConfigError(f"{key}= is set by selfref maze; use {OWN_KEYS[key]} instead")


@dataclass
class Plan:
    agent: str = "apt"
    frames: int = 100_000
    seeds: int = 3
    finetune_frames: int = 100_000
    task: str = TASK
    root: Path = Path("runs/maze")
    out: Path = Path("results/maze")
    panels: int = 4
    workers: int = 1
    extra: list[str] = field(default_factory=list)

    def validate(self) -> None:
        from selfref import envs
        from selfref.agents import check_agent

        check_agent(self.agent, pretrain=True)
        for name, low in (("frames", 4), ("seeds", 1), ("finetune_frames", 1), ("panels", 1),
                          ("workers", 1)):  # fmt: skip
            value = getattr(self, name)
            if not isinstance(value, int) or value < low:
                raise ConfigError(
                    f"--{name.replace('_', '-')}={value!r} is invalid; valid values: "
                    f"integers >= {low}"
                )
        if envs.domain_of(self.task) != DOMAIN:
            raise ConfigError(
                f"--task {self.task} is not a maze task; valid choices: "
                + ", ".join(envs.TASKS[DOMAIN])
            )
        check_extra(self.extra)

    def sweep_overrides(self) -> list[str]:
        """The `maze` sweep grid's overrides for this plan (`selfref sweep maze <these>` runs
        the same runs)."""
        snaps = ",".join(map(str, sorted(set(quarters(self.frames)))))
        return [
            f"agent={self.agent}",
            "pretrain.seed=" + ",".join(map(str, range(self.seeds))),
            f"pretrain.num_train_frames={self.frames}",
            f"pretrain.snapshots=[{snaps}]",
            f"finetune.task={self.task}",
            f"finetune.snapshot_ts={self.frames}",
            f"finetune.num_train_frames={self.finetune_frames}",
            f"root_dir={self.root.resolve()}",
            *self.extra,
        ]


#: The sweep grid of this experiment: configs/experiment/maze_{pretrain,finetune}.yaml (not
#: `GRID`, the coverage grid's cells per side).
SWEEP_GRID = "maze"


def _same_run(run_dir: Path, cfg: DictConfig) -> None:
    saved = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=True)
    want = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(saved, dict) and isinstance(want, dict)
    # a finished run is reused only if it is this one
    differ = changed_settings(cast(dict[str, Any], saved), cast(dict[str, Any], want))
    if differ:
        raise ConfigError(
            f"{run_dir} holds a finished run with other settings ({'; '.join(differ)}); "
            "pass another --root or delete that directory"
        )


# ------------------------------------------------------------------------ the query module
def restore_workspace(run_dir: Path) -> Workspace:
    """A run's Workspace as its final checkpoint left it (agent, SR memory, query module),
    rebuilt by the same code that trained it from the run's own config.yaml."""
    from selfref.train.workspace import Workspace

    ws = Workspace.restore(run_dir)
    if ws.agent.method is not None and not ws.pretrain:
        ws.agent.method.start_finetune(ws.cfg.num_seed_frames // ws.cfg.action_repeat)
    return ws


@torch.no_grad()
def trace_queries(ws: Workspace, seed: int) -> QueryTrace:
    """An evaluation episode (mean actions, mean queries, nothing stored) recording each step's
    query and retrieved trajectories: what `Workspace.evaluate` does, with the query kept."""
    from selfref import envs

    agent, sr = ws.agent, ws.sr
    if sr is None or sr.query is None:
        raise ConfigError(f"{ws.run_dir} has no learned query module (needs sr=on, sr.mode=query)")
    env = envs.make(ws.task, seed, ws.action_repeat)
    meta = agent.method.init_meta() if agent.method is not None else {}
    states, queries, refs, cosine = [], [], [], []
    total = 0.0
    time_step = env.reset()
    while not time_step.last():
        obs = time_step.observation
        skill = meta.get("skill")
        x = obs if skill is None else np.concatenate([obs, skill]).astype(np.float32)
        query = sr.query.act(x, explore=False, record=False)
        ids_2d, scores = sr.memory.search(query[None], sr.k)
        ids = ids_2d[0]
        cosine.append(float(scores[0][ids >= 0].mean()) if np.any(ids >= 0) else np.nan)
        action = agent.act(obs, meta, ws.counters.global_step, True, extra_keys=ids)
        states.append(obs.copy())
        queries.append(query)
        refs.append(sr.memory.trajectories(ids).reshape(sr.k, sr.D, -1))
        time_step = env.step(action)
        total += time_step.reward
    memory = sr.memory
    window = np.arange(memory.oldest_searchable, memory.total) % memory.capacity
    return QueryTrace(
        states=np.asarray(states),
        queries=np.asarray(queries),
        references=np.asarray(refs),
        cosine=np.asarray(cosine),
        retrievable=memory.states[window, :2].copy(),
        episode_return=total,
    )


def _settings(run: sweep.Run) -> dict[str, str]:
    return dict(o.lstrip("+").split("=", 1) for o in run.overrides if "=" in o)


def run_all(
    plan: Plan, runner: sweep.Runner = sweep.run_process
) -> tuple[dict[tuple[bool, int], Path], Path]:
    """The `maze` grid's runs by the sweep's scheduler (`sweep.run_pool`): `plan.workers` at a
    time, pretraining first, seeds in order, and the finetuning once its snapshot exists. A
    finished run is reused if its settings are these (refused otherwise). Each pretraining
    run's visited positions are written beside its summary (`visited.npz`). Returns the
    pretraining run directories by (sr, seed) and the finetuning one."""
    grid = sweep.plan(SWEEP_GRID, plan.sweep_overrides())
    for run in grid.runs:
        if run.done:
            _same_run(run.run_dir, compose(run.phase, list(run.overrides)))
            print(f"selfref maze: finished, reused {run.run_dir}", flush=True)
    if plan.workers > 1:
        grid = sweep.share_cores(grid, plan.workers)

    def echo(message: str) -> None:
        print(f"selfref maze: {message.removeprefix('[sweep] ')}", flush=True)

    with StopRequest() as stop:
        outcome = sweep.run_pool(grid, plan.workers, runner, logs=False, echo=echo, stop=stop)
    if outcome.signal_name:
        raise ConfigError(
            f"stopped by {outcome.signal_name}; the running runs checkpointed: run the same "
            "command to go on"
        )
    if outcome.failed or outcome.blocked:
        run, code = outcome.failed[0] if outcome.failed else (outcome.blocked[0], None)
        why = f"failed (exit status {code})" if code is not None else "could not start"
        raise ConfigError(f"`{run.command()}` {why}")
    runs: dict[tuple[bool, int], Path] = {}
    finetune_dir = next(r.run_dir for r in grid.runs if r.phase == "finetune")
    for run in grid.runs:
        if run.phase == "pretrain":
            opts = _settings(run)
            runs[opts["sr"] == "on", int(opts["seed"])] = run.run_dir
            load_visited(run.run_dir)  # writes visited.npz beside summary.json once
    return dict(sorted(runs.items(), key=lambda kv: kv[0][::-1])), finetune_dir


# ------------------------------------------------------------------------------------- main
def coverage_figures(
    plan: Plan, runs: dict[tuple[bool, int], Path]
) -> tuple[pd.DataFrame, dict[str, list[Path]]]:
    """coverage.csv, the coverage figure and the visitation joint plots, from each pretraining
    run's visited positions."""
    seeds = list(range(plan.seeds))
    visited = {
        (method_label(plan.agent, sr), seed): load_visited(run_dir)
        for (sr, seed), run_dir in runs.items()
    }
    frames = quarters(plan.frames)
    out: dict[str, list[Path]] = {}
    table = coverage_table(visited, frames)
    plan.out.mkdir(parents=True, exist_ok=True)
    csv = plan.out / "coverage.csv"
    table.to_csv(csv, index=False)
    out["coverage.csv"] = [csv]
    out["coverage"] = plot_coverage(table, plan.out / "coverage")
    positions = {
        method_label(plan.agent, sr): {
            f: np.concatenate(
                [visited[method_label(plan.agent, sr), s].positions(f) for s in seeds]
            )
            for f in frames
        }
        for sr in (False, True)
    }
    out["visitation"] = plot_visitation(positions, plan.out / "visitation")
    return table, out


def query_figures(plan: Plan, pretrain_dir: Path, finetune_dir: Path) -> dict[str, list[Path]]:
    """The query module along an evaluation episode, after pretraining and after finetuning
    (the first seed's SR run, restored from its final checkpoints)."""
    from selfref.envs import point_mass_maze

    name = display_name(method_label(plan.agent, True))
    out: dict[str, list[Path]] = {}
    for phase, run_dir in (("pretrain", pretrain_dir), ("finetune", finetune_dir)):
        ws = restore_workspace(run_dir)
        trace = trace_queries(ws, 20_000)
        where = (
            f"after {plan.frames:,} reward-free frames"
            if phase == "pretrain"
            else f"finetuned {plan.finetune_frames:,} frames on {plan.task}"
        )
        trace.label = f"Query module, {phase}: {name} seed 0, {where}"
        if phase == "finetune":
            trace.target = point_mass_maze.TARGETS[plan.task[len(DOMAIN) + 1 :]]
        else:
            trace.show_return = False
        out[f"queries_{phase}"] = [
            plot_queries(trace, plan.out / f"queries_{phase}.png", plan.panels)
        ]
    return out


def print_summary(table: pd.DataFrame) -> None:
    print(
        "\nselfref maze: coverage, normalised visitation entropy and the far "
        f"({FAR_ROOM.replace('_', '-')}) room's coverage (mean ± s.e. over seeds)"
    )
    far = f"room_{FAR_ROOM}"
    for row in summarize(table).to_dict("records"):
        print(
            f"  {display_name(str(row['method'])):>10}  {int(row['frames']):>8,} frames  "
            + "  ".join(
                f"{name} {row[col]:.3f} ± {row[col + '_se']:.3f}"
                for name, col in (("coverage", "coverage"), ("entropy", "entropy"), ("far", far))
            )
        )


def _shown(path: Path) -> str:
    """Relative to the working directory when inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def run(plan: Plan) -> dict[str, list[Path]]:
    """Every run, figure and table; returns the written files by figure."""
    from selfref.train.workspace import Workspace

    plan.validate()
    # Refuse bad pass-through overrides before the first hour of training, not after it.
    grid = sweep.plan(SWEEP_GRID, plan.sweep_overrides())
    for run in grid.runs[:2]:  # one without SR, one with
        probe = compose("pretrain", list(run.overrides))
        Workspace(probe, probe.run_dir)  # checks the config; builds nothing

    runs, finetune_dir = run_all(plan)
    table, out = coverage_figures(plan, runs)
    out.update(query_figures(plan, runs[True, 0], finetune_dir))
    print_summary(table)
    print("selfref maze: written")
    for paths in out.values():
        for path in paths:
            print(f"  {path}")
    pretrain = {f"{method_label(plan.agent, sr)}/seed{s}": _shown(p) for (sr, s), p in runs.items()}
    listing = {"pretrain": pretrain, "finetune": _shown(finetune_dir), "overrides": plan.extra}
    (plan.out / "maze_runs.json").write_text(json.dumps(listing, indent=2) + "\n")
    return out


def parse_args(argv: Sequence[str]) -> Plan:
    p = argparse.ArgumentParser(
        prog="selfref maze",
        description="point_mass_maze: <agent> vs <agent> + SR reward-free pretraining "
        "(visitation joint plots, coverage, entropy) and the query module in pretraining and "
        "finetuning. Extra key=value arguments pass through to every run.",
    )
    p.add_argument("--agent", default="apt", help="URL method (default %(default)s)")
    p.add_argument(
        "--frames",
        type=int,
        default=100_000,
        help="pretraining frames per run (default %(default)s; the figures look at its quarters)",
    )
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default %(default)s)")
    p.add_argument(
        "--finetune-frames",
        type=int,
        default=100_000,
        help="finetuning frames of the first seed's SR run (default %(default)s)",
    )
    p.add_argument("--task", default=TASK, help="finetuning task (default %(default)s)")
    p.add_argument(
        "--root",
        type=Path,
        default=Path("runs/maze"),
        help="root_dir of the runs (default %(default)s)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/maze"),
        help="output directory (default %(default)s)",
    )
    p.add_argument(
        "--panels",
        type=int,
        default=4,
        help="episode steps drawn in each query figure (default %(default)s)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="runs side by side (default %(default)s; each gets an equal share of the cores "
        "unless torch_threads=... is given)",
    )
    p.add_argument("overrides", nargs="*", help="key=value overrides for every run")
    args = p.parse_intermixed_args(list(argv))
    return Plan(
        agent=args.agent,
        frames=args.frames,
        seeds=args.seeds,
        finetune_frames=args.finetune_frames,
        task=args.task,
        root=args.root,
        out=args.out,
        panels=args.panels,
        workers=args.workers,
        extra=list(args.overrides),
    )


def main(argv: Sequence[str]) -> None:
    plan = parse_args(argv)
    try:
        run(plan)
    except ConfigError as exc:
        print(f"selfref: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main(sys.argv[1:])
