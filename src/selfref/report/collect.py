"""Finding and parsing the runs' `result.json` files, with every problem listed."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from selfref.envs import domain_of
from selfref.errors import ConfigError
from selfref.report.model import Group, Issue, Result, variant_of

MAX_SCORE = 1e6


def parse_result(path: Path) -> Result:
    """One result.json → Result; ValueError with the reason when it is not a usable result."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"not valid JSON ({exc})") from None
    except RecursionError:
        raise ValueError("nested too deeply to be a result") from None
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")

    def need(key: str, kinds: type | tuple[type, ...]) -> Any:
        if key not in data:
            raise ValueError(f"no {key!r}")
        value = data[key]
        # bool is an int to Python, not to us: `"seed": true` is a broken file.
        if not isinstance(value, kinds) or (isinstance(value, bool) and kinds is not bool):
            raise ValueError(f"{key!r} is {value!r}")
        return value

    agent = need("agent", str)
    sr = need("sr", bool)
    sr_mode = data.get("sr_mode")
    if sr_mode is not None and not isinstance(sr_mode, str):
        raise ValueError(f"'sr_mode' is {sr_mode!r}")
    task = need("task", str)
    try:
        domain = domain_of(task)
    except ConfigError:
        raise ValueError(f"unknown task {task!r}") from None
    if "domain" in data and data["domain"] != domain:
        raise ValueError(f"domain {data['domain']!r} does not match task {task!r}")
    seed = need("seed", int)
    frames = need("pretrain_frames", int)
    score = need("score", (int, float))
    # An episode return: at most 1000 steps of rewards in [0, 1] in every URLB task. Far past
    # that is a broken file, and would overflow the statistics into "± inf".
    if not math.isfinite(score) or abs(score) > MAX_SCORE:
        raise ValueError(f"'score' is {score!r} (valid: a finite return within ±{MAX_SCORE:g})")
    group = Group(agent, sr, (sr_mode or "query") if sr else None, frames, variant_of(data))
    forgetting = data.get("forgetting")
    forgetting = dict(forgetting) if isinstance(forgetting, dict) else None
    if forgetting is not None:
        forgetting["kl_mean_to_probe"] = kl_to_probe(
            path.parent, forgetting.get("intr_return_step")
        )
    return Result(path, group, task, seed, float(score), forgetting)


def kl_to_probe(run_dir: Path, probe_step: Any) -> float | None:
    """The mean KL from the pretrained policy over the acting steps up to the intrinsic-return
    probe's episode (the paper's table: "at 10k training steps"), from the run's per-episode
    `forget/kl` in train.csv, each weighted by its acting steps (those past the seed phase of
    config.yaml); None where a file or the probe is missing."""
    import pandas as pd
    import yaml

    if not isinstance(probe_step, int):
        return None
    try:
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
        repeat = int(cfg["action_repeat"])
        seed_steps = int(cfg["num_seed_frames"]) // repeat
        train = pd.read_csv(run_dir / "train.csv", usecols=["step", "episode_length", "forget/kl"])
        rows = train[(train["step"] <= probe_step) & train["forget/kl"].notna()]
        # episode_length counts frames; steps are agent steps (frames / action repeat).
        length = rows["episode_length"] / repeat
        acting = (rows["step"] - seed_steps).clip(lower=0, upper=length)
    except (OSError, KeyError, TypeError, ValueError, ZeroDivisionError, yaml.YAMLError):
        return None
    if acting.sum() <= 0:
        return None
    return float((rows["forget/kl"] * acting).sum() / acting.sum())


def _run_description(run_dir: Path) -> str:
    """What an unfinished run was meant to be, from its config.yaml where readable."""
    import yaml

    try:
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return ""
    if not isinstance(cfg, dict):
        return ""
    agent = cfg.get("agent")
    sr = cfg.get("sr")
    parts = [
        f"phase={cfg.get('phase')}",
        f"agent={agent.get('name') if isinstance(agent, dict) else agent}",
        f"sr={'on' if isinstance(sr, dict) and sr.get('enabled') else 'off'}",
    ]
    where = cfg.get("task") if cfg.get("phase") == "finetune" else cfg.get("domain")
    parts += [f"{'task' if cfg.get('phase') == 'finetune' else 'domain'}={where}"]
    parts += [f"seed={cfg.get('seed')}"]
    return " (" + " ".join(parts) + ")"


def collect(
    dirs: Sequence[Path], exclude: Path | None = None
) -> tuple[list[Result], list[Issue], int]:
    """Every result.json under `dirs` (parsed), the problems met, and the number of pretraining
    summaries seen (complete pretraining runs, which are not finetune results)."""
    results: list[Result] = []
    issues: list[Issue] = []
    seen: set[Path] = set()
    pretrain = 0
    skip = exclude.resolve() if exclude is not None else None
    for root in dirs:
        for dirpath, dirnames, filenames in os.walk(root):
            here = Path(dirpath)
            dirnames.sort()
            if skip is not None:
                dirnames[:] = [d for d in dirnames if (here / d).resolve() != skip]
            if here.resolve() in seen:
                dirnames.clear()  # an input directory inside another one
                continue
            seen.add(here.resolve())
            names = set(filenames)
            if "result.json" in names:
                try:
                    results.append(parse_result(here / "result.json"))
                except ValueError as exc:
                    issues.append(Issue("unparseable", str(here / "result.json"), str(exc)))
            elif "summary.json" in names:
                pretrain += 1
            elif names & {"config.yaml", "train.csv"}:
                found = ", ".join(sorted(names & {"config.yaml", "train.csv", "eval.csv"}))
                issues.append(
                    Issue(
                        "unfinished",
                        str(here),
                        f"{found} but no result.json{_run_description(here)}",
                    )
                )
    results.sort(key=lambda r: str(r.path))
    return results, issues, pretrain


# ---------------------------------------------------------------------------------- statistics
