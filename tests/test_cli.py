"""The real `selfref` entry points: one-line errors, Hydra options, smoke runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import TINY, TINY_SR, run_cli

from selfref.cli import main
from selfref.errors import ConfigError

TASK = "point_mass_maze_reach_top_left"


@pytest.mark.parametrize(
    ("args", "bad", "choices"),
    [
        (["pretrain", "agent=rndd"], "'rndd'", "rnd"),
        (["pretrain", "agent=ddpg"], "'ddpg'", "rnd"),
        (["finetune", "agent=foo"], "'foo'", "ddpg, icm, disagreement, rnd, apt"),
        (["pretrain", "domain=cheetah"], "'cheetah'", "walker, quadruped, jaco, point_mass_maze"),
        (["finetune", "task=walker_fly"], "'walker_fly'", "walker_stand"),
        (["finetune", "task=walker_run,walker_fly"], "'walker_fly'", "walker_stand"),
        (["train"], "'train'", "pretrain, finetune, demo"),
    ],
)
def test_bad_values_give_one_line_errors(args, bad, choices, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main([*args, f"root_dir={tmp_path}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("selfref: error:") and bad in err and choices in err
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.parametrize(
    ("args", "bad", "choices"),
    [
        (["finetune", "agent=ddpg", "seed=abc"], "seed='abc'", "integers >= 0"),
        (["finetune", "agent=ddpg", "seed=1.5"], "seed=1.5", "integers >= 0"),
        (["finetune", "agent=ddpg", "seed=[1,2]"], "seed=[1, 2]", "integers >= 0"),
        (["pretrain", "num_seed_frames=-100"], "num_seed_frames=-100", "integers >= 0"),
        (["finetune", "agent=ddpg", "num_eval_episodes=0"], "num_eval_episodes=0", ">= 1"),
        (["finetune", "agent=ddpg", "ddpg.lr=fast"], "ddpg.lr='fast'", "(0, inf)"),
        (["finetune", "agent=ddpg", "ddpg.critic_target_tau=2"], "tau=2", "(0, 1]"),
        (["finetune", "agent=ddpg", "save_video=maybe"], "save_video='maybe'", "false, true"),
        (["finetune", "agent=ddpg", "use_wandb=maybe"], "use_wandb='maybe'", "true, false"),
        (["pretrain", "snapshots=[0]"], "snapshots=[0]", "frame counts >= 1"),
        (["pretrain", "matmul_precision=low"], "'low'", "highest, high, medium"),
        (["pretrain", "device=tpu"], "device='tpu'", "auto, cpu, cuda"),
        (["pretrain", "replay.capacity=big"], "replay.capacity='big'", "integers >= 1"),
    ],
)
def test_bad_types_and_ranges_give_one_line_errors(args, bad, choices, capsys, tmp_path):
    """Refused when the config is composed (selfref.schema), before Hydra makes anything."""
    with pytest.raises(SystemExit) as exc:
        main([*args, f"root_dir={tmp_path / 'runs'}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("selfref: error:") and bad in err and choices in err
    assert not any(tmp_path.iterdir())  # nothing written, not even the new root_dir


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["pretrain", "seed=${nope}"], "seed=${nope}: Interpolation key 'nope' not found"),
        (["finetune", "agent=ddpg", "ddpg.lr=${oc.env:SELFREF_NOPE}"],
         "ddpg.lr=${oc.env:SELFREF_NOPE}: KeyError raised while resolving interpolation"),
        (["pretrain", "unknownkey=3"], "unknown setting unknownkey; valid keys: action_repeat, "),
        (["pretrain", "agent=rnd", "agent.foo=1"],
         "unknown setting agent.foo for agent=rnd; valid keys: clip_val, lr, rep_dim, "
         "reward_after_update, scale"),
        (["finetune", "ddpg.hiden_dim=64"], "unknown setting ddpg.hiden_dim; valid keys: batch"),
        (["pretrain", "sr=yes"], "unknown sr 'yes'; valid choices: off, on"),
        (["pretrain", "+experiment=main"],
         "unknown experiment 'main' for pretrain; valid choices: ablation_D_pretrain, "
         "ablation_budget_pretrain, ablation_hidden_pretrain, ablation_k_pretrain, "
         "ablation_mode_pretrain, "
         "ablation_window_pretrain, efficiency_quadruped_pretrain, main_pretrain, maze_pretrain"),
        (["finetune", "+experiment=main_pretrain"],
         "unknown experiment 'main_pretrain' for finetune; valid choices: ablation_D_finetune, "),
    ],
)  # fmt: skip
def test_overrides_hydra_refuses_are_one_line_before_anything_is_made(
    args, message, capsys, tmp_path
):
    with pytest.raises(SystemExit) as exc:
        main([*args, f"root_dir={tmp_path}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not any(tmp_path.iterdir())


def test_an_unwritable_root_dir_is_one_line_before_anything_is_made(capsys, tmp_path):
    (tmp_path / "file").write_text("")
    roots = [tmp_path / "file" / "runs"]  # under a regular file
    if Path("/proc/self").exists():
        roots.append(Path("/proc/selfref-runs"))  # a file system that makes no directories
    for root in roots:
        with pytest.raises(SystemExit) as exc:
            main(["pretrain", f"root_dir={root}"])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert f"root_dir={root}: cannot create {root}/pretrain/walker/rnd/seed0" in err, err
        assert "choose a writable root_dir" in err
    assert [p.name for p in tmp_path.iterdir()] == ["file"]


def test_usage_without_arguments(capsys):
    main([])
    assert "selfref pretrain agent=rnd domain=walker" in capsys.readouterr().out


def test_hydra_cfg_job_prints_resolved_defaults():
    out = run_cli("finetune", "agent=rnd", "task=walker_run", "--cfg", "job")
    assert out.returncode == 0, out.stderr
    assert "num_train_frames: 100010" in out.stdout and "batch_size: 512" in out.stdout
    out = run_cli("pretrain", "--help")
    assert out.returncode == 0
    methods = "aps, apt, cic, ddpg, diayn, disagreement, icm, moss, proto, rnd, smm"
    assert f"agent: {methods}" in out.stdout


def test_cli_pretrain_finetune_and_errors_end_to_end(tmp_path):
    root = f"root_dir={tmp_path}"
    out = run_cli(
        "pretrain",
        "agent=rnd",
        "domain=point_mass_maze",
        "num_train_frames=1000",
        "snapshots=[1000]",
        "agent.rep_dim=16",
        root,
        *TINY,
    )
    assert out.returncode == 0, out.stderr
    assert "fps" in out.stdout and "eta" in out.stdout  # progress line
    snap = tmp_path / "pretrain/point_mass_maze/rnd/seed0/snapshots/snapshot_1000.pt"
    assert snap.is_file()

    out = run_cli(
        "finetune",
        "agent=rnd",
        f"task={TASK}",
        "snapshot_ts=1000",
        "num_train_frames=1000",
        "eval_every_frames=0",
        "num_eval_episodes=1",
        "agent.rep_dim=16",
        root,
        *TINY,
    )
    assert out.returncode == 0, out.stderr
    result = json.loads((tmp_path / f"finetune/{TASK}/rnd/pt1000/seed0/result.json").read_text())
    assert result["pretrain_frames"] == 1000 and result["finetune_frames"] == 1000

    # A snapshot of another domain: one line, non-zero exit, no run directory created.
    out = run_cli("finetune", "agent=rnd", "task=walker_run", f"snapshot={snap}", root, *TINY)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        f"selfref: error: snapshot {snap} was pretrained with domain=point_mass_maze, not "
        "domain=walker; finetune on one of its tasks (point_mass_maze_reach_top_left, "
        "point_mass_maze_reach_top_right, point_mass_maze_reach_bottom_left, "
        "point_mass_maze_reach_bottom_right) or choose another snapshot"
    ]
    assert not (tmp_path / "finetune/walker_run").exists()


def test_multirun_sweeps_into_per_run_directories(tmp_path):
    out = run_cli(
        "finetune",
        "-m",
        "agent=ddpg",
        f"task={TASK}",
        "seed=0,1",
        "num_train_frames=500",
        "num_seed_frames=250",
        "eval_every_frames=0",
        "num_eval_episodes=1",
        f"root_dir={tmp_path}",
        *[t for t in TINY if not t.startswith("num_seed_frames")],
    )
    assert out.returncode == 0, out.stderr
    for seed in (0, 1):
        assert (tmp_path / f"finetune/{TASK}/ddpg/pt0/seed{seed}/result.json").is_file()


@pytest.mark.slow
def test_demo_pretrains_and_finetunes_apt_with_and_without_sr_then_reports(tmp_path, capsys):
    from selfref.demo import run_demo

    summary = run_demo(
        [f"root_dir={tmp_path}", *TINY, *TINY_SR, "save_video=false"],
        pretrain_frames=2000,
        finetune_frames=1000,
        reps=50,
    )
    assert set(summary["finetune"]) == {"APT", "APT + SR"}
    results = {k: v["result"] for k, v in summary["finetune"].items()}
    assert results["APT"]["sr"] is False and results["APT + SR"]["sr"] is True
    assert all(r["pretrain_frames"] == 2000 for r in results.values())
    report = Path(summary["report"])
    assert report.name == "report.html" and report.is_file()
    assert {"APT", "APT+SR"} <= set((report.parent / "scores.md").read_text().split())
    for name in ("visitation.png", "coverage.png", "queries_pretrain.png"):
        assert (tmp_path / "figures" / name).is_file()
    assert set(summary["coverage"]) == {"APT", "APT + SR"}
    assert all(0 < c <= 1 for c in summary["coverage"].values())
    out = capsys.readouterr().out
    assert "selfref demo finished" in out and str(report) in out
    assert (tmp_path / "demo_summary.json").is_file()


def test_demo_videos_the_last_evaluation_only_where_it_can(monkeypatch):
    import importlib.util

    from selfref import demo

    def no_library() -> str:
        raise ConfigError("save_video needs an off-screen OpenGL library and none was found")

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: object())
    monkeypatch.setattr("selfref.envs.enable_rendering", lambda: "egl")
    assert demo.video_setting() == ("save_video=last", None)
    monkeypatch.setattr("selfref.envs.enable_rendering", no_library)
    assert demo.video_setting() == (
        "save_video=false",
        "no video: save_video needs an off-screen OpenGL library and none was found",
    )
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name: None if name == "imageio_ffmpeg" else object()
    )
    assert demo.video_setting() == ("save_video=false", "no video: pip install -e '.[video]'")
    monkeypatch.setattr(importlib.util, "find_spec", real_find_spec)


def test_demo_refuses_overrides_of_what_it_sets(tmp_path):
    from selfref.demo import run_demo

    with pytest.raises(ConfigError, match="the demo sets sr itself"):
        run_demo([f"root_dir={tmp_path}", "sr=on"])


def test_demo_help_prints_usage_and_runs_nothing(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    main(["demo", "--help"])
    assert capsys.readouterr().out.startswith("usage: selfref demo [key=value ...]")
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("arg", "message"),
    [
        ("--frames", "takes key=value overrides, not '--frames'"),
        ("sr.k=0", "sr.k=0 is invalid; valid values: integers >= 1"),
        ("nosuchkey=1", "unknown setting nosuchkey; valid keys: action_repeat"),
        ("root_dir=${nope}", "bad demo override: Interpolation key 'nope' not found"),
    ],
)
def test_demo_refuses_bad_arguments_before_running_anything(arg, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["demo", f"root_dir={tmp_path}", arg])  # a later root_dir= overrides this one
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not any(tmp_path.iterdir())  # nothing ran, nothing written
