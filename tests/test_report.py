"""`selfref report`: statistics against rliable called directly, the table against hand-computed
means and standard errors, normalisation against URLB's expert numbers, and the listing of missing
or partial runs."""

from __future__ import annotations

import base64
import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from helpers import load_script
from rliable import library as rly
from rliable import metrics

from selfref import report
from selfref.report import build_report, main, normalised

#: One worker runs this file, so its module-scoped fixture is built once.
pytestmark = pytest.mark.xdist_group("report")

REPS = 200
SEED = 7

#: URLB expert scores (DDPG from scratch, 2M frames), typed from the URLB issue tracker's table.
EXPERT = {
    "walker_stand": 984,
    "walker_walk": 971,
    "walker_run": 796,
    "walker_flip": 799,
    "quadruped_walk": 866,
    "quadruped_run": 888,
    "quadruped_stand": 920,
    "quadruped_jump": 888,
    "jaco_reach_top_left": 191,
    "jaco_reach_top_right": 223,
    "jaco_reach_bottom_left": 193,
    "jaco_reach_bottom_right": 203,
}

MAZE = "point_mass_maze_reach_top_left"
#: The report's column order: domains in URLB order, tasks alphabetical within a domain.
NORMALISED_TASKS = ["walker_run", "walker_stand", "quadruped_walk", "jaco_reach_top_left"]

#: (agent, sr) -> task -> scores of seeds 0, 1, 2; every normalised score is below 1.
SCORES: dict[tuple[str, bool], dict[str, list[float]]] = {
    ("rnd", False): {
        "walker_run": [300.0, 330.0, 390.0],
        "walker_stand": [900.0, 930.0, 960.0],
        "quadruped_walk": [600.0, 650.0, 700.0],
        "jaco_reach_top_left": [100.0, 120.0, 140.0],
        MAZE: [500.0, 520.0, 540.0],
    },
    ("rnd", True): {
        "walker_run": [420.0, 480.0, 450.0],
        "walker_stand": [950.0, 940.0, 970.0],
        "quadruped_walk": [610.0, 580.0, 760.0],
        "jaco_reach_top_left": [150.0, 170.0, 130.0],
        MAZE: [610.0, 590.0, 700.0],
    },
}


def write_result(
    root: Path,
    agent: str,
    sr: bool,
    task: str,
    seed: int,
    score: float,
    frames: int = 100_000,
    mode: str = "query",
) -> Path:
    """A finetune result.json as the workspace writes it, in the workspace's directory layout."""
    domain = "point_mass_maze" if task.startswith("point_mass_maze") else task.split("_")[0]
    run = root / "finetune" / task / (agent + ("_sr" if sr else "")) / f"pt{frames}" / f"seed{seed}"
    run.mkdir(parents=True, exist_ok=True)
    result = {
        "agent": agent,
        "sr": sr,
        "sr_mode": mode if sr else None,
        "domain": domain,
        "task": task,
        "seed": seed,
        "pretrain_frames": frames,
        "finetune_frames": 100_010,
        "score": score,
        "eval_returns": [score] * 10,
        "snapshot": f"/runs/pretrain/{domain}/{agent}/seed{seed}/snapshots/snapshot_{frames}.pt",
    }
    (run / "result.json").write_text(json.dumps(result, indent=2))
    return run


def write_dataset(root: Path) -> Path:
    for (agent, sr), tasks in SCORES.items():
        for task, scores in tasks.items():
            for seed, score in enumerate(scores):
                write_result(root, agent, sr, task, seed, score)
    return root


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def run_report(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    main([*args, "--reps", str(REPS), "--seed", str(SEED)])
    return capsys.readouterr().out


def rliable_reference(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """rliable called directly: IQM, optimality gap (γ=1), mean, median on one bootstrap."""

    def aggregates(x: np.ndarray) -> np.ndarray:
        return np.array(
            [
                metrics.aggregate_iqm(x),
                metrics.aggregate_optimality_gap(x, gamma=1),
                metrics.aggregate_mean(x),
                metrics.aggregate_median(x),
            ]
        )

    np.random.seed(SEED)  # rliable's stratified bootstrap draws from numpy's global RNG
    point, interval = rly.get_interval_estimates({"m": matrix}, aggregates, reps=REPS)
    return point["m"], interval["m"]


def hand_matrix(agent: str, sr: bool, tasks: list[str]) -> np.ndarray:
    """(seeds × tasks) of expert-normalised scores, from the typed tables above."""
    return np.array(
        [[SCORES[(agent, sr)][t][s] / EXPERT[t] for t in tasks] for s in range(3)], dtype=float
    )


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = write_dataset(tmp_path_factory.mktemp("runs"))
    main([str(root), "--reps", str(REPS), "--seed", str(SEED)])
    return root / "report"


def test_normalisation_uses_urlb_expert_scores():
    for task, expert in EXPERT.items():
        assert normalised(task, 500.0) == pytest.approx(500.0 / expert)
    assert normalised(MAZE, 500.0) is None


def test_scores_csv_normalises_by_expert(report_dir: Path):
    rows = {(r["method"], r["task"]): r for r in read_csv(report_dir / "scores.csv")}
    stand = rows[("RND", "walker_stand")]
    assert float(stand["expert"]) == 984
    assert float(stand["normalised_mean"]) == pytest.approx(930.0 / 984)
    maze = rows[("RND+SR", MAZE)]
    assert maze["expert"] == maze["normalised_mean"] == maze["normalised_se"] == ""
    assert float(maze["mean"]) == pytest.approx(1900.0 / 3)  # un-normalised, still in the table


def test_table_mean_and_standard_error(report_dir: Path):
    rows = {(r["method"], r["task"]): r for r in read_csv(report_dir / "scores.csv")}
    run = rows[("RND", "walker_run")]  # 300, 330, 390: deviations -40, -10, 50
    assert float(run["mean"]) == pytest.approx(340.0)
    # sample variance (1600 + 100 + 2500) / 2 = 2100; SE = sqrt(2100 / 3) = sqrt(700)
    assert float(run["se"]) == pytest.approx(math.sqrt(700.0))
    assert run["n"] == "3" and run["seeds"] == "0 1 2"
    jaco = rows[("RND+SR", "jaco_reach_top_left")]  # 150, 170, 130: std 20, SE 20 / sqrt(3)
    assert float(jaco["mean"]) == pytest.approx(150.0)
    assert float(jaco["se"]) == pytest.approx(20.0 / math.sqrt(3))

    table = (report_dir / "scores.md").read_text()
    assert re.search(r"\| RND \| 340 ± 26 \| 930 ± 17 \|", table), table  # sqrt(300)=17.3
    latex = (report_dir / "scores.tex").read_text()
    assert r"RND+SR & 450 $\pm$ 17" in latex  # 420, 480, 450: std 30, SE 17.3
    assert r"\multicolumn{2}{c|}{Walker}" in latex and "Top Left" in latex
    # baselines first, then +SR, as in the paper's table
    assert latex.index("\nRND &") < latex.index("\nRND+SR &")


def test_aggregates_match_rliable(report_dir: Path):
    rows = read_csv(report_dir / "aggregates.csv")
    for sr, method in ((False, "RND"), (True, "RND+SR")):
        for scope, tasks in (
            ("all", NORMALISED_TASKS),
            ("walker", ["walker_run", "walker_stand"]),
            ("jaco", ["jaco_reach_top_left"]),
        ):
            matrix = hand_matrix("rnd", sr, tasks)
            point, interval = rliable_reference(matrix)
            got = {r["metric"]: r for r in rows if r["scope"] == scope and r["method"] == method}
            assert list(got) == ["IQM", "Optimality gap", "Mean", "Median"]
            for i, name in enumerate(got):
                assert float(got[name]["estimate"]) == pytest.approx(point[i], abs=1e-12)
                assert float(got[name]["ci_low"]) == pytest.approx(interval[0, i], abs=1e-12)
                assert float(got[name]["ci_high"]) == pytest.approx(interval[1, i], abs=1e-12)
                assert got[name]["n_tasks"] == str(len(tasks)) and got[name]["n_seeds"] == "3"
    # point estimates from first principles too: 12 values, IQM = mean of the middle 6
    x = hand_matrix("rnd", False, NORMALISED_TASKS)
    got = {
        r["metric"]: float(r["estimate"])
        for r in rows
        if (r["scope"], r["method"]) == ("all", "RND")
    }
    assert got["IQM"] == pytest.approx(np.sort(x.ravel())[3:9].mean())
    assert got["Mean"] == pytest.approx(x.mean())
    assert got["Median"] == pytest.approx(np.median(x.mean(axis=0)))
    assert got["Optimality gap"] == pytest.approx(1.0 - x.mean())  # all scores are below 1


def test_performance_profiles_match_rliable(report_dir: Path):
    rows = [r for r in read_csv(report_dir / "profiles.csv") if r["scope"] == "all"]
    taus = np.linspace(0.0, 1.0, 101)  # every normalised score is below 1
    for sr, method in ((False, "RND"), (True, "RND+SR")):
        mine = [r for r in rows if r["method"] == method]
        np.testing.assert_allclose([float(r["tau"]) for r in mine], taus)
        matrix = hand_matrix("rnd", sr, NORMALISED_TASKS)
        np.random.seed(SEED)
        profile, band = rly.create_performance_profile({"m": matrix}, taus, reps=REPS)
        np.testing.assert_allclose([float(r["fraction"]) for r in mine], profile["m"])
        np.testing.assert_allclose([float(r["ci_low"]) for r in mine], band["m"][0])
        np.testing.assert_allclose([float(r["ci_high"]) for r in mine], band["m"][1])
        expected = [(matrix > tau).mean() for tau in taus]  # fraction of runs above τ
        np.testing.assert_allclose([float(r["fraction"]) for r in mine], expected)


def test_point_mass_maze_is_reported_raw_and_left_out_of_aggregates(report_dir: Path):
    scopes = {r["scope"] for r in read_csv(report_dir / "aggregates.csv")}
    assert scopes == {"all", "walker", "quadruped", "jaco"}
    md = (report_dir / "report.md").read_text()
    assert f"No published expert score for {MAZE}" in md
    assert MAZE in (report_dir / "scores.md").read_text()


def test_html_is_self_contained_and_embeds_every_plot(report_dir: Path):
    page = (report_dir / "report.html").read_text()
    pngs = sorted(p.name for p in report_dir.glob("*.png"))
    assert {"aggregates_all.png", "aggregates_walker.png", "profiles.png", "tasks.png"} <= set(pngs)
    for png in pngs:
        assert (report_dir / png.replace(".png", ".pdf")).read_bytes().startswith(b"%PDF")
    sources = re.findall(r'src="([^"]*)"', page)
    assert len(sources) == len(pngs)
    embedded = set()
    for src in sources:
        assert src.startswith("data:image/png;base64,")
        data = base64.b64decode(src.split(",", 1)[1])
        assert data.startswith(b"\x89PNG\r\n\x1a\n")
        embedded.add(data)
    assert embedded == {(report_dir / png).read_bytes() for png in pngs}
    assert "<table>" in page and "340 ± 26" in page and "Missing or partial" in page


def test_common_seeds_form_the_matrix_and_the_rest_is_listed(tmp_path: Path, capsys):
    scores = {"walker_stand": [900.0, 950.0, 700.0], "walker_run": [300.0, 500.0]}
    for task, values in scores.items():
        for seed, score in enumerate(values):
            write_result(tmp_path, "icm", False, task, seed, score)
            write_result(tmp_path, "icm", True, task, seed, score + 10)
    write_result(tmp_path, "icm", True, "walker_run", 2, 400.0)  # SR has all three seeds
    out = run_report(capsys, str(tmp_path))

    rows = read_csv(tmp_path / "report" / "aggregates.csv")
    iqm = {r["method"]: r for r in rows if r["scope"] == "walker" and r["metric"] == "IQM"}
    assert iqm["ICM"]["n_seeds"] == "2" and iqm["ICM+SR"]["n_seeds"] == "3"
    # seeds 0 and 1 only; columns walker_run, walker_stand
    matrix = np.array([[300 / 796, 900 / 984], [500 / 796, 950 / 984]])
    point, interval = rliable_reference(matrix)
    assert float(iqm["ICM"]["estimate"]) == pytest.approx(point[0])
    assert float(iqm["ICM"]["ci_low"]) == pytest.approx(interval[0, 0])
    assert "[partial] ICM on walker_run: 2 seed(s) where other methods have up to 3" in out
    assert "missing seeds 2" in out
    assert (
        "[partial] ICM: seed(s) 2 not on every task, left out of the aggregate over walker" in out
    )
    md = (tmp_path / "report" / "scores.md").read_text()
    assert "400 ± 100 (n=2)" in md  # 300, 500: std 100·√2, SE 100
    assert "850 ± 76" in md  # ICM walker_stand, 3 seeds: variance 35000 / 2, SE 76.4


def test_missing_and_partial_runs_are_listed(tmp_path: Path, capsys):
    for seed in range(2):
        write_result(tmp_path, "rnd", False, "walker_stand", seed, 900.0 + seed)
        write_result(tmp_path, "rnd", False, "walker_run", seed, 300.0 + seed)
        write_result(tmp_path, "rnd", True, "walker_stand", seed, 910.0 + seed)
    unfinished = tmp_path / "finetune" / "walker_run" / "rnd_sr" / "pt100000" / "seed0"
    unfinished.mkdir(parents=True)
    (unfinished / "config.yaml").write_text(
        "phase: finetune\nagent:\n  name: rnd\nsr:\n  enabled: true\ntask: walker_run\nseed: 0\n"
    )
    (unfinished / "train.csv").write_text("frame,episode_reward\n1000,3.0\n")
    broken = tmp_path / "broken" / "result.json"
    broken.parent.mkdir()
    broken.write_text('{"agent": "rnd", "sr": fal')
    odd = write_result(tmp_path / "odd", "rnd", False, "walker_stand", 5, 1.0) / "result.json"
    odd.write_text(odd.read_text().replace('"walker_stand"', '"walker_fly"'))
    original = tmp_path / "finetune/walker_stand/rnd/pt100000/seed1/result.json"
    twin = tmp_path / "zz_copy" / "result.json"  # the first in path order is kept
    twin.parent.mkdir()
    twin.write_text(original.read_text())
    pretrain = tmp_path / "pretrain" / "walker" / "rnd" / "seed0"
    pretrain.mkdir(parents=True)
    (pretrain / "config.yaml").write_text("phase: pretrain\n")
    (pretrain / "summary.json").write_text("{}")

    out = run_report(capsys, str(tmp_path))
    expected = [
        f"[unfinished] {unfinished}: config.yaml, train.csv but no result.json "
        "(phase=finetune agent=rnd sr=on task=walker_run seed=0)",
        f"[unparseable] {broken}: not valid JSON",
        f"[unparseable] {odd}: unknown task 'walker_fly'",
        f"[duplicate] {twin}: same method, task and seed as {original}; left out",
        "[missing] RND+SR: no results on walker_run",
    ]
    md = (tmp_path / "report" / "report.md").read_text()
    page = (tmp_path / "report" / "report.html").read_text()
    section = md.split("## Missing or partial", 1)[1].split("## Aggregates", 1)[0]
    for line in expected:
        assert line in out
        assert line in section
        assert line.replace("'", "&#x27;") in page
    assert "Skipped 1 pretraining run(s)" in out
    assert "Missing or partial (5):" in out
    # the duplicate is not averaged in: seed 1 counts once
    rows = {(r["method"], r["task"]): r for r in read_csv(tmp_path / "report" / "scores.csv")}
    assert rows[("RND", "walker_stand")]["n"] == "2"


@pytest.mark.parametrize(
    ("make", "bad"),
    [
        (lambda root: [str(root / "nope")], "nope' does not exist"),
        (lambda root: [str(root)], "no usable result.json under"),
        (lambda root: [str(root), str(root / "missing_too")], "missing_too' does not exist"),
    ],
)
def test_bad_input_gives_a_one_line_error(tmp_path: Path, capsys, make, bad):
    with pytest.raises(SystemExit) as exc:
        main(make(tmp_path))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("selfref: error:") and bad in err


def test_only_unparseable_results_is_an_error(tmp_path: Path, capsys):
    (tmp_path / "result.json").write_text("[1, 2]")
    with pytest.raises(SystemExit):
        main([str(tmp_path)])
    err = capsys.readouterr().err
    assert f"no usable result.json under '{tmp_path}' (1 unparseable)" in err


def test_refuses_to_overwrite_a_directory_it_did_not_write(tmp_path: Path, capsys):
    write_result(tmp_path / "runs", "rnd", False, "walker_stand", 0, 900.0)
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit):
        main([str(tmp_path / "runs"), "--out", str(precious)])
    err = capsys.readouterr().err
    assert "precious' exists and is not a selfref report directory" in err
    assert (precious / "notes.txt").read_text() == "keep me"
    with pytest.raises(SystemExit):
        main([str(tmp_path / "runs"), "--reps", "0"])
    assert "--reps must be at least 1, got 0" in capsys.readouterr().err


def test_rerun_is_deterministic_and_ignores_its_own_output(tmp_path: Path, capsys):
    runs = write_dataset(tmp_path / "runs")
    first = run_report(capsys, str(runs))
    assert f"report: {runs / 'report' / 'report.html'}" in first
    snapshot = {p.name: p.read_bytes() for p in (runs / "report").iterdir()}
    second = run_report(capsys, str(runs))  # the default --out is now a report: replaced
    assert second == first
    assert {p.name: p.read_bytes() for p in (runs / "report").iterdir()} == snapshot
    run_report(capsys, str(runs), "--out", str(tmp_path / "elsewhere"))
    assert {p.name: p.read_bytes() for p in (tmp_path / "elsewhere").iterdir()} == snapshot


def test_pretraining_budgets_label_rows_when_they_differ(tmp_path: Path, capsys):
    for frames in (100_000, 2_000_000):
        for seed in range(2):
            write_result(tmp_path, "cic", True, "walker_walk", seed, 800.0 + seed, frames=frames)
    write_result(tmp_path, "ddpg", False, "walker_walk", 0, 500.0, frames=0)
    write_result(tmp_path, "ddpg", False, "walker_walk", 1, 520.0, frames=0)
    out = run_report(capsys, str(tmp_path))
    assert "Pretraining budgets differ (100k, 2M)" in out
    methods = [r["method"] for r in read_csv(tmp_path / "report" / "scores.csv")]
    assert methods == ["DDPG", "CIC+SR @100k", "CIC+SR @2M"]  # from scratch: no budget


def test_sr_modes_are_separate_groups(tmp_path: Path, capsys):
    for seed in range(2):
        write_result(tmp_path, "apt", True, "jaco_reach_top_right", seed, 100.0 + seed)
        write_result(tmp_path / "nn", "apt", True, "jaco_reach_top_right", seed, 50.0, mode="nn")
    run_report(capsys, str(tmp_path))
    rows = {r["method"]: r for r in read_csv(tmp_path / "report" / "scores.csv")}
    assert set(rows) == {"APT+SR", "APT+SR-nn"}
    assert float(rows["APT+SR-nn"]["normalised_mean"]) == pytest.approx(50.0 / 223)


def _edit_result(run: Path, **fields) -> None:
    path = run / "result.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **fields}))


def test_ablations_recorded_in_the_run_name_are_separate_groups(tmp_path: Path, capsys):
    for seed in range(2):
        run = write_result(tmp_path / "k5", "rnd", True, "walker_run", seed, 400.0)
        _edit_result(run, run_name="rnd_sr-k5")
        run = write_result(tmp_path / "nnD3", "rnd", True, "walker_run", seed, 300.0, mode="nn")
        _edit_result(run, run_name="rnd_sr-nn-D3")
        run = write_result(tmp_path / "big", "rnd", False, "walker_run", seed, 200.0)
        _edit_result(run, run_name="rnd", hidden_dim=1024)
        write_result(tmp_path / "plain", "rnd", True, "walker_run", seed, 500.0)
    out = run_report(capsys, str(tmp_path))
    assert "duplicate" not in out
    rows = {r["method"]: r for r in read_csv(tmp_path / "report" / "scores.csv")}
    assert set(rows) == {"RND (hidden1024)", "RND+SR", "RND+SR (k5)", "RND+SR-nn (D3)"}
    assert float(rows["RND+SR (k5)"]["normalised_mean"]) == pytest.approx(400.0 / 796)


def test_forgetting_measures_are_tabled_with_standard_errors(tmp_path: Path, capsys):
    kls, norms = [0.4, 0.6, 0.8], [0.5, 0.7, 0.6]
    for seed, (kl, norm) in enumerate(zip(kls, norms, strict=True)):
        run = write_result(tmp_path, "rnd", True, "quadruped_walk", seed, 600.0)
        _edit_result(run, forgetting={"kl_mean": kl, "intr_return_norm": norm})
        write_result(tmp_path, "rnd", False, "quadruped_walk", seed, 500.0)  # measured nothing
    run_report(capsys, str(tmp_path))
    rows = read_csv(tmp_path / "report" / "forgetting.csv")
    assert [r["method"] for r in rows] == ["RND+SR"]
    # mean ± sample std / √3, by hand: KL 0.6 ± 0.2/√3 = 0.1155; norm 0.6 ± 0.1/√3 = 0.0577
    assert rows[0]["KL from pretrained"] == "0.6 ± 0.12"
    assert rows[0]["norm. intrinsic return"] == "0.6 ± 0.058"
    assert rows[0]["seeds"] == "3"
    assert "Policy change during finetuning" in (tmp_path / "report" / "report.html").read_text()
    # Which KL it is (a sum over the action dimensions), next to the table and in the page.
    for name in ("forgetting.md", "report.md", "report.html"):
        assert "a sum over the A action dimensions" in (tmp_path / "report" / name).read_text()


def test_bootstrap_leaves_the_global_numpy_rng_alone(tmp_path: Path):
    write_dataset(tmp_path)
    np.random.seed(123)
    expected = np.random.random(3)
    np.random.seed(123)
    build_report([tmp_path], reps=20, seed=SEED)
    np.testing.assert_array_equal(np.random.random(3), expected)


def test_runs_with_videos_show_their_curve_and_last_video(tmp_path: Path, capsys):
    """A run that saved evaluation videos (`save_video`) gets its evaluation curve and its last
    video (the highest frame) side by side; runs without videos get no such entry."""
    with_video = write_result(tmp_path, "rnd", True, "walker_run", 0, 450.0)
    write_result(tmp_path, "rnd", False, "walker_run", 0, 300.0)  # no video
    (with_video / "eval.csv").write_text("frame,episode_reward\n50000,120.0\n100000,450.0\n")
    videos = with_video / "eval_video"
    videos.mkdir()
    (videos / "50000.mp4").write_bytes(b"early")
    (videos / "100000.mp4").write_bytes(b"last")
    run_report(capsys, str(tmp_path))
    out = tmp_path / "report"
    page = (out / "report.html").read_text()
    (src,) = re.findall(r'<video[^>]*src="([^"]+)"', page)
    assert (out / src).read_bytes() == b"last"
    assert "frame 100000" in page and str(with_video) in page
    assert page.count("<video") == 1
    assert (out / src.replace(".mp4", ".png")).read_bytes().startswith(b"\x89PNG")


def test_results_no_episode_can_have_are_unparseable_not_a_crash(tmp_path: Path) -> None:
    good = write_result(tmp_path, "rnd", False, "walker_stand", 0, 900.0) / "result.json"
    assert report.parse_result(good).score == 900.0
    nested = tmp_path / "nested.json"
    nested.write_text("[" * 100_000 + "]" * 100_000)  # json.loads recurses past the limit
    with pytest.raises(ValueError, match="nested too deeply"):
        report.parse_result(nested)
    huge = tmp_path / "huge.json"
    huge.write_text(good.read_text().replace("900.0", "1e308"))
    with pytest.raises(ValueError, match=r"'score' is 1e\+308 \(valid: a finite return"):
        report.parse_result(huge)


def _write_train_csv(run: Path, seed_frames: int, kls: list[float | None]) -> None:
    """train.csv rows of 1000-step episodes with their `forget/kl` (None: not logged, the seed
    phase), and the config.yaml beside it (action repeat 1)."""
    lines = ["frame,step,episode,episode_length,forget/kl"]
    for i, kl in enumerate(kls, 1):
        lines.append(f"{i * 1000},{i * 1000},{i},1000,{'' if kl is None else kl}")
    (run / "train.csv").write_text("\n".join(lines) + "\n")
    (run / "config.yaml").write_text(f"num_seed_frames: {seed_frames}\naction_repeat: 1\n")


def test_kl_to_the_probe_step_weights_each_episode_by_its_acting_steps(tmp_path: Path, capsys):
    """The KL "at 10k training steps": the episodes up to the probe's (ending at step 3000
    here), each weighted by its steps past the seed phase; later episodes are left out."""
    # Seed 0: 1500 seed frames: episode 2 acts 500 steps, episode 3 all 1000.
    run = write_result(tmp_path, "rnd", True, "quadruped_walk", 0, 600.0)
    _write_train_csv(run, 1500, [None, 0.3, 0.6, 5.0])
    _edit_result(
        run, forgetting={"kl_mean": 1.0, "intr_return_norm": 0.5, "intr_return_step": 3000}
    )
    # Seed 1: 1000 seed frames: episodes 2 and 3 act 1000 steps each.
    run = write_result(tmp_path, "rnd", True, "quadruped_walk", 1, 600.0)
    _write_train_csv(run, 1000, [None, 0.2, 0.4, 9.0])
    _edit_result(
        run, forgetting={"kl_mean": 2.0, "intr_return_norm": 0.7, "intr_return_step": 3000}
    )
    by_hand = [(0.3 * 500 + 0.6 * 1000) / 1500, (0.2 + 0.4) / 2]  # 0.5, 0.3
    found = [
        report.parse_result(r / "result.json").forgetting
        for r in sorted(
            (tmp_path / "finetune" / "quadruped_walk" / "rnd_sr" / "pt100000").iterdir()
        )
    ]
    assert [f["kl_mean_to_probe"] for f in found] == pytest.approx(by_hand)
    run_report(capsys, str(tmp_path))
    (row,) = read_csv(tmp_path / "report" / "forgetting.csv")
    assert row["KL to the probe step"] == "0.4 ± 0.1"  # mean 0.4, std 0.1414 / √2 = 0.1
    assert row["KL from pretrained"] == "1.5 ± 0.5"
    # At action repeat 2 train.csv's episode_length counts frames (1000 frames = 500 steps).
    (run / "config.yaml").write_text("num_seed_frames: 1000\naction_repeat: 2\n")
    lines = ["frame,step,episode,episode_length,forget/kl",
             "1000,500,1,1000,", "2000,1000,2,1000,0.2", "3000,1500,3,1000,0.4"]  # fmt: skip
    (run / "train.csv").write_text("\n".join(lines) + "\n")
    # 500 seed steps: episode 2 (steps 500–1000) acts 500, episode 3 all 500; probe at 3000.
    got = report.parse_result(run / "result.json").forgetting["kl_mean_to_probe"]
    assert got == pytest.approx((0.2 * 500 + 0.4 * 500) / 1000)
    # Without train.csv (or without a probe step) there is nothing to rebuild it from.
    (run / "train.csv").unlink()
    assert report.parse_result(run / "result.json").forgetting["kl_mean_to_probe"] is None


def test_forgetting_table_has_an_all_tasks_row_pooling_the_runs(tmp_path: Path, capsys):
    values = {"quadruped_walk": ([0.2, 0.4], [0.9, 0.7]), "quadruped_run": ([0.6, 0.8], [0.5, 0.3])}
    for task, (kls, norms) in values.items():
        for seed, (kl, norm) in enumerate(zip(kls, norms, strict=True)):
            run = write_result(tmp_path, "rnd", True, task, seed, 600.0)
            _edit_result(run, forgetting={"kl_mean": kl, "intr_return_norm": norm})
    run_report(capsys, str(tmp_path))
    rows = {r["task"]: r for r in read_csv(tmp_path / "report" / "forgetting.csv")}
    assert set(rows) == {"quadruped_walk", "quadruped_run", "all (2 tasks)"}
    # the four runs pooled, by hand: KL 0.5 ± std(0.2, 0.4, 0.6, 0.8) / 2 = 0.2582 / 2 = 0.129;
    # norm 0.6 ± 0.2582 / 2
    assert rows["all (2 tasks)"]["seeds"] == "4"
    assert rows["all (2 tasks)"]["KL from pretrained"] == "0.5 ± 0.13"
    assert rows["all (2 tasks)"]["norm. intrinsic return"] == "0.6 ± 0.13"


def test_budget_curve_starts_from_ddpg_from_scratch(tmp_path: Path, capsys):
    """The sample-efficiency figure: per SR setting, the IQM at 0 frames (DDPG from scratch)
    and at each pretraining budget, the same IQM as the aggregate table's (and as a trimmed
    mean computed by hand on the same runs × tasks)."""
    tasks = ["quadruped_walk", "quadruped_run", "quadruped_stand", "quadruped_jump"]
    rng = np.random.default_rng(0)
    scores: dict[tuple[str, bool], np.ndarray] = {}
    for agent, frames in (("ddpg", 0), ("rnd", 100_000)):
        for sr in (False, True):
            scores[agent, sr] = rng.uniform(100, 800, (3, len(tasks)))
            for seed in range(3):
                for t, task in enumerate(tasks):
                    value = float(scores[agent, sr][seed, t])
                    write_result(tmp_path, agent, sr, task, seed, value, frames=frames)
    rep = build_report([tmp_path], reps=50, seed=SEED)
    lines = report.plots.budget_lines(rep, "quadruped")
    assert list(lines) == ["RND", "RND+SR"]
    for label, points in lines.items():
        sr = label.endswith("+SR")
        assert [(a.group.agent, a.group.sr, a.group.pretrain_frames) for a in points] == [
            ("ddpg", sr, 0),
            ("rnd", sr, 100_000),
        ]
        for agent, a in zip(("ddpg", "rnd"), points, strict=True):
            normed = np.sort((scores[agent, sr] / [EXPERT[t] for t in tasks]).ravel())
            by_hand = normed[3:9].mean()  # 12 scores: the middle 50% are the 4th to 9th
            assert a.point[0] == pytest.approx(by_hand)
    run_report(capsys, str(tmp_path))
    assert (tmp_path / "report" / "budgets_quadruped.png").stat().st_size > 0
    assert "IQM vs pretraining frames" in (tmp_path / "report" / "report.md").read_text()


def test_the_independent_reaggregation_gives_the_reports_intervals(tmp_path: Path, capsys):
    """issue 13's check: the committed results re-aggregated by plain rliable (and json) give the
    same points and 95% intervals as `selfref report`, seed for seed; the policy-change pair too.
    A 0k and a 100k point, RND vs RND + SR, 4 quadruped tasks × 3 seeds (seed 2 lacks one task
    in one group: left out of that group's matrix by both)."""
    rng = np.random.default_rng(4)
    tasks = ["quadruped_walk", "quadruped_run", "quadruped_stand", "quadruped_jump"]
    for agent, frames in (("ddpg", 0), ("rnd", 100_000)):
        for sr in (False, True):
            for task in tasks:
                for seed in range(3):
                    if (agent, sr, task, seed) == ("rnd", True, "quadruped_jump", 2):
                        continue
                    run = write_result(tmp_path, agent, sr, task, seed, rng.uniform(50, 900),
                                       frames=frames)  # fmt: skip
                    if agent == "rnd":
                        pair = {"kl_mean": rng.uniform(0, 2), "intr_return_norm": rng.uniform()}
                        _edit_result(run, forgetting=pair)
    rep = build_report([tmp_path], reps=300, seed=SEED)
    script = load_script("reaggregate")
    groups = script.load(tmp_path)
    aggregates = {(a.group.agent, a.group.sr, a.group.pretrain_frames): a for a in rep.aggregates}
    assert {k[:3] for k in groups} == set(aggregates) and len(groups) == 4
    for full_key, runs in groups.items():
        key = full_key[:3]
        scores, seeds, found = script.matrix(runs)
        assert seeds == ([0, 1] if key == ("rnd", True, 100_000) else [0, 1, 2])
        point, interval = script.intervals(scores, 300, SEED)
        agg = aggregates[key]
        assert list(agg.seeds) == seeds and list(agg.tasks) == found
        np.testing.assert_allclose(agg.point, point, rtol=1e-12)
        np.testing.assert_allclose(agg.interval, interval, rtol=1e-12)
    assert script.main([str(tmp_path), "--reps", "300"]) == 0
    printed = capsys.readouterr().out.split("mean KL")[1]  # the policy-change table
    run_report(capsys, str(tmp_path), "--reps", "300")
    rows = read_csv(tmp_path / "report" / "forgetting.csv")
    overall = {r["method"]: r for r in rows if r["task"].startswith("all")}
    for name, label in (("RND", "rnd @ 100k"), ("RND+SR", "rnd + SR @ 100k")):
        line = next(x for x in printed.splitlines() if x.startswith(f"| {label} |"))
        assert f"| {overall[name]['KL from pretrained']} |" in line
        assert f"| {overall[name]['norm. intrinsic return']} |" in line


def test_forgetting_curves_average_each_episode_over_the_runs(tmp_path: Path, capsys):
    """The per-episode figure: at each episode end every run has, the mean and standard error
    over a setting's runs of `forget/kl` and of `train/intr_return` over each run's own
    pretraining normaliser; steps some run lacks are left out."""
    data = {  # seed: (pretraining normaliser, [(step, kl, intrinsic return)])
        0: (100.0, [(1000, 0.2, 80.0), (2000, 0.4, 60.0), (3000, 0.9, 50.0)]),
        1: (200.0, [(1000, 0.4, 100.0), (2000, 0.8, 140.0)]),  # no third episode
    }
    for seed, (norm, rows) in data.items():
        run = write_result(tmp_path, "rnd", True, "quadruped_walk", seed, 600.0)
        lines = ["frame,step,episode,episode_length,forget/kl,train/intr_return"]
        lines += [f"{s},{s},{i},1000,{kl},{ret}" for i, (s, kl, ret) in enumerate(rows, 1)]
        (run / "train.csv").write_text("\n".join(lines) + "\n")
        (run / "config.yaml").write_text("num_seed_frames: 0\naction_repeat: 1\n")
        forgetting = {"kl_mean": 0.5, "intr_return_norm": 0.5, "pretrain_intr_return": norm,
                      "intr_return_step": 2000}  # fmt: skip
        _edit_result(run, forgetting=forgetting)
    rep = build_report([tmp_path], reps=50, seed=SEED)
    curves = report.plots.forgetting_curves(rep)
    steps, mean, se = curves["RND+SR"]["kl"]
    assert steps == [1000.0, 2000.0]
    assert mean == pytest.approx([0.3, 0.6])
    assert se == pytest.approx([0.1, 0.2])  # |a − b| / 2 for two runs
    steps, mean, se = curves["RND+SR"]["intr_return"]
    assert mean == pytest.approx([(0.8 + 0.5) / 2, (0.6 + 0.7) / 2])
    assert se == pytest.approx([0.15, 0.05])
    run_report(capsys, str(tmp_path), "--reps", "50")
    assert (tmp_path / "report" / "forgetting.png").is_file()
    page = (tmp_path / "report" / "report.html").read_text()
    assert "Policy change during finetuning, per episode" in page


def test_forgetting_figure_with_intrinsic_returns_but_no_kl_yet(tmp_path: Path, capsys):
    """A run too short for the policy to act after its seed frames logs intrinsic returns but
    no KL: the figure has the one panel's line and its legend, and the report does not fail."""
    run = write_result(tmp_path, "rnd", True, "quadruped_walk", 0, 600.0)
    lines = [
        "frame,step,episode,episode_length,forget/kl,train/intr_return",
        "1000,1000,1,1000,,80",
    ]
    (run / "train.csv").write_text("\n".join(lines) + "\n")
    _edit_result(run, forgetting={"kl_mean": None, "pretrain_intr_return": 100.0})
    run_report(capsys, str(tmp_path), "--reps", "50")
    assert (tmp_path / "report" / "forgetting.png").is_file()
