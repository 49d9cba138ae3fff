"""`selfref maze`: grid coverage and entropy against hand-computed values, the wall-cell rule on
known coordinates and against the MuJoCo model, the frame split of replay rows against a real
ReplayBuffer, the figures from synthetic data, one-line input errors, and a tiny real run."""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import TINY, TINY_SR
from omegaconf import OmegaConf

from selfref import envs, maze
from selfref.replay import ReplayBuffer

#: Hand-derived from the geometry: the bars grown by the ball's radius cover |x| <= 0.19,
#: |y| <= 0.03 and |x| <= 0.03, |y| <= 0.19; on 0.03-wide cells from -0.3 that is rows 9-10 ×
#: columns 4-15 and columns 9-10 × rows 4-15 (2·24 − 4 shared = 44 cells, 356 reachable).
WALL = np.zeros((20, 20), bool)
WALL[9:11, 4:16] = True
WALL[4:16, 9:11] = True
REACHABLE = 400 - 44


def centre(row: int, col: int) -> tuple[float, float]:
    return (-0.3 + 0.03 * col + 0.015, -0.3 + 0.03 * row + 0.015)


# ------------------------------------------------------------------------------ geometry
def test_geometry_constants_match_the_model() -> None:
    env = envs.make("point_mass_maze_reach_top_left", 0)
    size = env.physics.named.model.geom_size
    assert tuple(size["bar_along_x", :2]) == pytest.approx(maze.BARS[0])
    assert tuple(size["bar_along_y", :2]) == pytest.approx(maze.BARS[1])
    assert size["pointmass", 0] == pytest.approx(maze.BALL_RADIUS)
    assert size["ground", 0] == pytest.approx(maze.ARENA)


def test_wall_cells_on_known_coordinates() -> None:
    blocked = maze.wall_cells()
    assert blocked.sum() == 44
    np.testing.assert_array_equal(blocked, WALL)
    inside = [(0.015, 0.015), (-0.165, 0.015), (0.165, -0.015), (0.015, 0.165), (-0.015, -0.165),
              (0.045, 0.015), (0.1, -0.01)]  # fmt: skip
    free = [(0.195, 0.015), (-0.195, -0.015), (0.015, 0.195), (-0.015, -0.25), (0.045, 0.045),
            (0.285, 0.285), (-0.29, -0.29), (-0.2, 0.2)]  # fmt: skip
    for xy in inside:
        rows, cols = maze.cell_index(np.array([xy]))
        assert blocked[rows[0], cols[0]], xy
    for xy in free:
        rows, cols = maze.cell_index(np.array([xy]))
        assert not blocked[rows[0], cols[0]], xy


def test_cell_index_rows_are_y_and_border_positions_clip() -> None:
    rows, cols = maze.cell_index(np.array([[-0.299, 0.299], [0.3, -0.3], [0.31, 0.0]]))
    assert rows.tolist() == [19, 0, 10] and cols.tolist() == [0, 19, 19]


# ------------------------------------------------------------------------ coverage, entropy
def test_coverage_and_entropy_of_three_cells() -> None:
    # Four states in three reachable cells: counts 1, 1, 2.
    xy = np.array([centre(0, 0), centre(19, 19), centre(5, 3), centre(5, 3)])
    assert maze.coverage(xy) == pytest.approx(3 / REACHABLE)
    # H = -(1/4 ln 1/4 + 1/4 ln 1/4 + 1/2 ln 1/2) = 1.5 ln 2
    assert maze.visitation_entropy(xy) == pytest.approx(1.5 * math.log(2) / math.log(REACHABLE))


def test_room_coverage_by_hand() -> None:
    # Each room holds 100 cells, 11 of them wall (the 44 wall cells split evenly): 89 reachable.
    rooms = {"top_left": [(15, 2), (19, 0)], "bottom_right": [(0, 19)], "top_right": []}
    xy = np.array([centre(r, c) for cells in rooms.values() for r, c in cells] + [centre(3, 3)])
    cov = maze.room_coverage(xy)
    assert cov == pytest.approx(
        {"top_left": 2 / 89, "top_right": 0.0, "bottom_left": 1 / 89, "bottom_right": 1 / 89}
    )
    full = [centre(r, c) for r in range(10, 20) for c in range(10, 20) if not WALL[r, c]]
    assert maze.room_coverage(np.array(full))["top_right"] == pytest.approx(1.0)
    assert sum(maze.room_coverage(np.array(full)).values()) == pytest.approx(1.0)


def test_uniform_visitation_over_reachable_cells() -> None:
    cells = [centre(r, c) for r in range(20) for c in range(20) if not WALL[r, c]]
    xy = np.repeat(np.array(cells), 3, axis=0)
    assert maze.coverage(xy) == pytest.approx(1.0)
    assert maze.visitation_entropy(xy) == pytest.approx(1.0)


def test_one_cell() -> None:
    one = np.array([centre(15, 2)] * 10)
    assert maze.coverage(one) == pytest.approx(1 / REACHABLE)
    assert maze.visitation_entropy(one) == 0.0
    assert maze.coverage(np.zeros((0, 2))) == 0.0 and maze.visitation_entropy(np.zeros((0, 2))) == 0


def test_states_pressed_into_a_wall_cell_count_for_the_cell_beside_it() -> None:
    # Soft contacts: a ball resting on a bar sits ~1.7 mm inside the band its radius excludes.
    on_bar_x = (-0.1, 0.0285)  # wall cell (10, 6); beside it: (11, 6)
    on_bar_y = (0.0285, 0.1)  # wall cell (13, 10); beside it: (13, 11)
    in_corner = (0.029, 0.0295)  # wall cell (10, 10); (10, 11) and (11, 10) are wall: (11, 11)
    rows, cols = maze.assign_cells(np.array([on_bar_x, on_bar_y, in_corner, centre(0, 0)]))
    assert list(zip(rows.tolist(), cols.tolist(), strict=True)) == [
        (11, 6), (13, 11), (11, 11), (0, 0)
    ]  # fmt: skip
    same = np.array([on_bar_x, centre(11, 6)])
    assert maze.coverage(same) == pytest.approx(1 / REACHABLE)
    assert maze.visitation_entropy(same) == 0.0
    four = np.array([on_bar_x, on_bar_y, in_corner, centre(0, 0)])
    assert maze.coverage(four) == pytest.approx(4 / REACHABLE)
    assert maze.visitation_entropy(four) == pytest.approx(math.log(4) / math.log(REACHABLE))
    assert maze.visit_counts(four)[WALL].sum() == 0


# ------------------------------------------------------------------------- the frame split
def test_quarters() -> None:
    assert maze.quarters(100_000) == [25_000, 50_000, 75_000, 100_000]
    assert maze.quarters(20_000) == [5_000, 10_000, 15_000, 20_000]


def test_rows_at_frame_by_hand() -> None:
    # Two closed 3-step episodes: rows t0 t1 t2 F | t3 t4 t5 F.
    ep = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    got = [maze.rows_at_frame(ep, 2, 1, f) for f in range(8)]
    assert got == [0, 1, 2, 4, 5, 6, 8, 8]
    assert maze.rows_at_frame(ep, 2, 2, 4) == 2  # action repeat 2: 4 frames = 2 steps
    assert maze.rows_at_frame(ep, 2, 2, 6) == 4
    # An open episode has no final row: its last rows are transitions.
    ep_open = np.array([0, 0, 0, 0, 1, 1])
    assert [maze.rows_at_frame(ep_open, 1, 1, f) for f in (3, 4, 5, 9)] == [4, 5, 6, 6]


def test_rows_at_frame_matches_a_real_replay_buffer() -> None:
    """The truth is the buffer's own size at the moment the run reached each frame."""
    rng = np.random.default_rng(0)
    repeat = 2
    buf = ReplayBuffer(2, 1, capacity=10_000, nstep=1)
    sizes: dict[int, int] = {0: 0}
    step = 0
    for _ in range(12):
        length = int(rng.integers(1, 9))
        for _ in range(length):
            buf.add(rng.normal(size=2), np.zeros(1), 0.0, 1.0)
            step += 1
            sizes[step * repeat] = len(buf)
        buf.end_episode(rng.normal(size=2))
        sizes[step * repeat] = len(buf)
    for _ in range(3):  # an unfinished episode at the end
        buf.add(rng.normal(size=2), np.zeros(1), 0.0, 1.0)
        step += 1
        sizes[step * repeat] = len(buf)
    episode = buf.episode[: len(buf)]
    for frames, size in sizes.items():
        assert maze.rows_at_frame(episode, buf.num_episodes, repeat, frames) == size, frames
        # Odd frames lie between two steps: the buffer as it was at the earlier step.
        assert maze.rows_at_frame(episode, buf.num_episodes, repeat, frames + 1) == size


# ---------------------------------------------------------------------------------- figures
def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_figures_from_synthetic_data(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    positions = {
        m: {f: rng.uniform(-0.3, 0.3, size=(f // 10, 2)) for f in (250, 500, 750, 1000)}
        for m in ("apt", "apt+sr")
    }
    paths = maze.plot_visitation(positions, tmp_path / "visitation")
    assert [p.name for p in paths] == ["visitation.png", "visitation.pdf"]
    assert _is_png(paths[0]) and paths[1].read_bytes()[:4] == b"%PDF"

    table = pd.DataFrame(
        [
            {"method": m, "seed": s, "frames": f, "coverage": rng.uniform(), "entropy": 0.5}
            for m in ("apt", "apt+sr")
            for s in (0, 1)
            for f in (250, 500)
        ]
    )
    paths = maze.plot_coverage(table, tmp_path / "coverage")
    assert _is_png(paths[0]) and paths[1].stat().st_size > 0

    T, k, D = 30, 3, 4
    trace = maze.QueryTrace(
        states=rng.uniform(-0.3, 0.3, (T, 4)),
        queries=rng.uniform(-0.4, 0.4, (T, 4)),
        references=rng.uniform(-0.3, 0.3, (T, k, D, 4)),
        retrievable=rng.uniform(-0.3, 0.3, (500, 2)),
        cosine=rng.uniform(size=T),
        episode_return=3.0,
        label="synthetic",
        target=(-0.15, 0.15),
    )
    assert _is_png(maze.plot_queries(trace, tmp_path / "q.png", panels=3))
    assert maze.panel_steps(30, 3) == [0, 14, 29]


def test_summarize_mean_and_standard_error() -> None:
    table = pd.DataFrame(
        {
            "method": ["a", "a", "a", "b"],
            "seed": [0, 1, 2, 0],
            "frames": [10, 10, 10, 10],
            "coverage": [0.1, 0.2, 0.6, 0.4],
            "entropy": [0.5, 0.5, 0.5, 0.7],
            "room_bottom_right": [0.0, 0.3, 0.3, 1.0],
        }
    )
    s = maze.summarize(table).set_index("method")
    assert s.loc["a", "room_bottom_right"] == pytest.approx(0.2)
    # sample sd of (0, 0.3, 0.3) = sqrt(0.03), s.e. = sqrt(0.03 / 3) = 0.1
    assert s.loc["a", "room_bottom_right_se"] == pytest.approx(0.1)
    assert s.loc["a", "coverage"] == pytest.approx(0.3)
    # sample sd of (0.1, 0.2, 0.6) = sqrt(0.07), s.e. = sqrt(0.07 / 3)
    assert s.loc["a", "coverage_se"] == pytest.approx(math.sqrt(0.07 / 3))
    assert s.loc["b", "coverage_se"] == 0.0 and s.loc["b", "seeds"] == 1


# ------------------------------------------------------------------------------ input errors
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--agent", "nope"], "unknown agent 'nope'"),
        (["--agent", "ddpg"], "unknown agent 'ddpg'"),
        (["--frames", "0"], "--frames=0"),
        (["--seeds", "0"], "--seeds=0"),
        (["--seeds", "-2"], "--seeds=-2"),
        (["--finetune-frames", "-1"], "--finetune-frames=-1"),
        (["--task", "walker_stand"], "not a maze task"),
        (["--task", "nowhere"], "nowhere"),
        (["seed=3"], "--seeds"),
        (["sr=on"], "sr="),
        (["ddpg.hidden_dim"], "key=value"),
        (["nokey=1"], "nokey"),
        (["sr.k=0"], "sr.k=0"),
        (["--workers", "0"], "--workers=0"),
    ],
)
def test_bad_input_is_one_line(
    args: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        maze.main([*args, "--root", str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("selfref: error: ") and err.count("\n") == 1, err
    assert needle in err
    assert not (tmp_path / "runs").exists() and not (tmp_path / "out").exists()


# ------------------------------------------------------------------------ runs side by side
class FakeRuns:
    """Stands in for `sweep.run_process`: records when each run starts and ends, writes the
    snapshots a pretraining run produces, fails on request."""

    def __init__(self, fail: tuple[str, int] | None = None) -> None:
        self.events: list[tuple[str, str]] = []
        self.running = self.most = 0
        self.fail = fail
        self.lock = threading.Lock()

    def __call__(self, run: maze.sweep.Run, log: Path | None) -> int:
        opts = maze._settings(run)
        name = f"{run.phase} sr={opts['sr']} seed={opts['seed']}"
        with self.lock:
            self.events.append(("start", name))
            self.running += 1
            self.most = max(self.most, self.running)
        time.sleep(0.05)
        with self.lock:
            self.running -= 1
            self.events.append(("end", name))
        if self.fail == (opts["sr"], int(opts["seed"])):
            return 1
        for path in run.produces:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.touch()
        return 0


@pytest.fixture
def no_visited(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(maze, "load_visited", lambda run_dir: None)


def test_workers_run_side_by_side_and_finetune_waits_for_its_snapshot(
    tmp_path: Path, no_visited: None
) -> None:
    fake = FakeRuns()
    runs, finetune = maze.run_all(maze.Plan(seeds=2, workers=2, root=tmp_path), fake)
    assert fake.most == 2
    pretrain = tmp_path.resolve() / "pretrain" / "point_mass_maze"
    assert runs == {
        (sr, seed): pretrain / ("apt_sr" if sr else "apt") / f"seed{seed}"
        for seed in (0, 1)
        for sr in (False, True)
    }
    assert list(runs) == [(False, 0), (True, 0), (False, 1), (True, 1)]
    assert finetune.parts[-4:] == ("point_mass_maze_reach_top_left", "apt_sr", "pt100000", "seed0")
    starts = [name for kind, name in fake.events if kind == "start"]
    assert starts[-1] == "finetune sr=on seed=0"  # queued behind every pretraining run...
    assert fake.events.index(("end", "pretrain sr=on seed=0")) < fake.events.index(
        ("start", "finetune sr=on seed=0")  # ... and only once its snapshot exists
    )


def test_one_worker_runs_in_order_and_a_failure_is_one_line(
    tmp_path: Path, no_visited: None
) -> None:
    fake = FakeRuns()
    maze.run_all(maze.Plan(seeds=2, root=tmp_path / "a"), fake)
    assert fake.most == 1
    assert [n for k, n in fake.events if k == "start"] == [
        "pretrain sr=off seed=0", "pretrain sr=on seed=0", "pretrain sr=off seed=1",
        "pretrain sr=on seed=1", "finetune sr=on seed=0",
    ]  # fmt: skip

    # The SR run of seed 0 fails: the other runs go on, the finetuning cannot start.
    fake = FakeRuns(fail=("on", 0))
    with pytest.raises(maze.ConfigError, match=r"sr=on .*failed \(exit status 1\)"):
        maze.run_all(maze.Plan(seeds=2, root=tmp_path / "b"), fake)
    assert [n for k, n in fake.events if k == "start"] == [
        "pretrain sr=off seed=0", "pretrain sr=on seed=0", "pretrain sr=off seed=1",
        "pretrain sr=on seed=1",
    ]  # fmt: skip


def test_the_grid_is_the_sweeps_and_its_runs_are_the_plans() -> None:
    """`selfref maze` runs the `maze` sweep grid: `selfref sweep maze` with the same overrides
    plans the same runs, and each run's config is what the maze asks for."""
    plan = maze.Plan(seeds=2, frames=2000, finetune_frames=1000, extra=["sr.k=5"])
    grid = maze.sweep.plan(maze.SWEEP_GRID, plan.sweep_overrides())
    assert [r.phase for r in grid.runs] == ["pretrain"] * 4 + ["finetune"]
    cfg = maze.compose("pretrain", list(grid.runs[1].overrides))
    assert (cfg.agent.name, cfg.domain, cfg.seed, cfg.sr.enabled) == ("apt", maze.DOMAIN, 0, True)
    assert (cfg.num_train_frames, list(cfg.snapshots), cfg.sr.k) == (
        2000,
        [500, 1000, 1500, 2000],
        5,
    )
    assert cfg.keep_checkpoint
    ft = maze.compose("finetune", list(grid.runs[-1].overrides))
    assert (ft.task, ft.seed, ft.snapshot_ts, ft.num_train_frames) == (maze.TASK, 0, 2000, 1000)
    assert (ft.eval_every_frames, ft.num_eval_episodes, ft.keep_checkpoint) == (0, 1, True)
    assert grid.runs[-1].snapshot == grid.runs[1].produces[-1]


def test_configs_compose_from_several_threads_at_once() -> None:
    """`--workers N` composes each run's config in its own thread; Hydra's compose API has one
    global instance, which refuses a second initialisation while the first is open."""
    overrides = list(
        maze.sweep.plan(maze.SWEEP_GRID, maze.Plan(seeds=1).sweep_overrides()).runs[1].overrides
    )
    want = OmegaConf.to_container(maze.compose("pretrain", overrides))
    with ThreadPoolExecutor(max_workers=4) as pool:
        got = list(pool.map(lambda _: maze.compose("pretrain", overrides), range(8)))
    assert all(OmegaConf.to_container(cfg) == want for cfg in got)


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_tiny_real_run_and_reuse(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    root, out = tmp_path / "runs", tmp_path / "out"
    args = ["--frames", "1000", "--seeds", "1", "--finetune-frames", "1000", "--panels", "2"]
    args += ["--root", str(root), "--out", str(out), *TINY, *TINY_SR]
    maze.main(args)
    printed = capfd.readouterr().out
    assert "[sweep 1/3] start selfref pretrain +experiment=maze_pretrain agent=apt" in printed
    assert "[sweep 3/3] start selfref finetune +experiment=maze_finetune agent=apt" in printed
    for name in ("visitation.png", "visitation.pdf", "coverage.png", "coverage.pdf",
                 "coverage.csv", "queries_pretrain.png", "queries_finetune.png"):  # fmt: skip
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
        assert str(out / name) in printed
    table = pd.read_csv(out / "coverage.csv")
    assert sorted(table["method"].unique()) == ["apt", "apt+sr"]
    assert table["frames"].tolist() == [250, 500, 750, 1000] * 2
    # Action repeat 2: one 500-step episode per 1000 frames, its final state a row of its own.
    assert table["states"].tolist() == [125, 250, 375, 501] * 2
    assert table["coverage"].between(1 / REACHABLE, 1).all()
    assert table["entropy"].between(0, 1).all()
    rooms = table[[f"room_{name}" for name in maze.ROOMS]]
    np.testing.assert_allclose((rooms * 89).sum(axis=1), table["cells"])  # 89 cells a room
    # Both runs take the same uniform random actions in their seed frames (500): same states.
    first = table[table["frames"] == 250].set_index("method")
    assert first.loc["apt", "coverage"] == first.loc["apt+sr", "coverage"]

    # The restored SR agent retrieves as the training loop's evaluation does.
    run_dir = next((root / "pretrain" / "point_mass_maze").glob("apt_sr*/seed0"))
    ws = maze.restore_workspace(run_dir)
    trace = maze.trace_queries(ws, 5)
    assert trace.states.shape == (500, 4) and trace.references.shape == (500, 10, 5, 4)
    for t in (0, 250, 499):
        ids, _ = ws.sr.retrieve(trace.states[t], None, explore=False, store=False)
        np.testing.assert_array_equal(
            ws.sr.memory.trajectories(ids).reshape(10, 5, 4), trace.references[t]
        )

    # Finished runs are reused: a second call starts no training process.
    def no_training(*_: object, **__: object) -> None:
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(maze.sweep.subprocess, "Popen", no_training)
    maze.main(args)
    assert capfd.readouterr().out.count("finished, reused") == 3

    # Each finished pretraining run left its visited positions beside its summary: the
    # replay's own rows, in order. Without the checkpoint the figures come out the same.
    plain = next((root / "pretrain" / "point_mass_maze").glob("apt/seed0"))
    from selfref.train.checkpoint import CHECKPOINT_NAME

    replay = torch.load(plain / CHECKPOINT_NAME, weights_only=False)["replay"]
    with np.load(plain / maze.VISITED_NAME) as small:
        np.testing.assert_array_equal(small["xy"], replay["arrays"]["obs"].numpy()[:, :2])
        np.testing.assert_array_equal(small["episode"], replay["arrays"]["episode"].numpy())
        assert int(small["num_episodes"]) == int(replay["num_episodes"])
    (plain / CHECKPOINT_NAME).unlink()
    maze.main(args)
    pd.testing.assert_frame_equal(pd.read_csv(out / "coverage.csv"), table)
    capfd.readouterr()
    # ... but not one with other settings in the same directory.
    with pytest.raises(SystemExit):
        maze.main([*args, "ddpg.hidden_dim=64"])
    err = capfd.readouterr().err
    assert "holds a finished run with other settings (ddpg.hidden_dim: 32 → 64)" in err
