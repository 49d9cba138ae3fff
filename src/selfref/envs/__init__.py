"""The URL Benchmark's 16 state-based tasks behind one `make(task, seed)`.

Four domains of four tasks each (URLB naming, `<domain>_<task>`): walker and quadruped from the
dm_control suite plus URLB's custom tasks, jaco reach from dm_control's manipulation suite with
URLB's fixed targets, and ExORL's point-mass maze. Importing this package is cheap: a domain's
dm_control modules load on its first `make`.
"""

from __future__ import annotations

import ctypes.util
import importlib
import os
import sys

# States only: no OpenGL backend is needed, and probing one prints a GLFW "DISPLAY" warning on
# headless machines (and EGL is absent on laptops). A value set by the user still wins; videos
# (`enable_rendering`) choose a backend before dm_control loads.
_USER_GL = os.environ.get("MUJOCO_GL")
os.environ.setdefault("MUJOCO_GL", "disable")

from selfref.envs.wrapper import Env, TimeStep  # noqa: E402  (after the MUJOCO_GL default)
from selfref.errors import ConfigError  # noqa: E402

#: Off-screen OpenGL backends in the order tried, with the library each needs: EGL runs on
#: GPUs and, through Mesa, on CPU-only machines; OSMesa is Mesa's software renderer.
GL_BACKENDS: tuple[tuple[str, str, str], ...] = (
    ("egl", "EGL", "libegl1"),
    ("osmesa", "OSMesa", "libosmesa6"),
)

DOMAINS: tuple[str, ...] = ("walker", "quadruped", "jaco", "point_mass_maze")

_SUFFIXES: dict[str, tuple[str, ...]] = {
    "walker": ("stand", "walk", "run", "flip"),
    "quadruped": ("walk", "run", "stand", "jump"),
    "jaco": ("reach_top_left", "reach_top_right", "reach_bottom_left", "reach_bottom_right"),
    "point_mass_maze": (
        "reach_top_left",
        "reach_top_right",
        "reach_bottom_left",
        "reach_bottom_right",
    ),
}

TASKS: dict[str, tuple[str, ...]] = {
    domain: tuple(f"{domain}_{suffix}" for suffix in suffixes)
    for domain, suffixes in _SUFFIXES.items()
}

# The task each domain's reward-free pretraining environment is built from (its reward is unused).
PRIMAL_TASK: dict[str, str] = {
    "walker": "walker_stand",
    "quadruped": "quadruped_walk",
    "jaco": "jaco_reach_top_left",
    "point_mass_maze": "point_mass_maze_reach_top_left",
}

ALL_TASKS: tuple[str, ...] = tuple(task for domain in DOMAINS for task in TASKS[domain])

_DOMAIN_OF: dict[str, str] = {task: domain for domain in DOMAINS for task in TASKS[domain]}


def _unknown_task(task: object) -> ConfigError:
    return ConfigError(f"unknown task {task!r}; valid tasks: {', '.join(ALL_TASKS)}")


def domain_of(task: str) -> str:
    """`walker_run` -> `walker`; the split is by table, since domain names contain `_`."""
    try:
        return _DOMAIN_OF[task]
    except (KeyError, TypeError):
        raise _unknown_task(task) from None


def enable_rendering() -> str:
    """Choose the OpenGL backend that off-screen rendering (evaluation videos) uses and return
    its name: the user's MUJOCO_GL, else the first of `GL_BACKENDS` whose library is installed.
    dm_control reads the choice once, when it first loads, so this must run before the first
    `make` of the process."""
    loaded = sys.modules.get("dm_control._render")
    if loaded is not None:
        backend = getattr(loaded, "BACKEND", None)
        if backend in (None, "disable", "disabled", "off", "false", "0"):
            raise ConfigError(
                "save_video needs an OpenGL backend, but dm_control has already loaded without "
                "one in this process; set MUJOCO_GL=egl (or osmesa) before starting it"
            )
        return str(backend)
    if _USER_GL not in (None, "disable"):
        os.environ["MUJOCO_GL"] = _USER_GL
        return _USER_GL
    for name, library, _ in GL_BACKENDS:
        if ctypes.util.find_library(library):
            os.environ["MUJOCO_GL"] = name
            return name
    packages = " or ".join(package for _, _, package in GL_BACKENDS)
    raise ConfigError(
        f"save_video needs an off-screen OpenGL library and none was found; install {packages} "
        "(e.g. apt-get install libegl1), or set MUJOCO_GL"
    )


def make(task: str, seed: int, action_repeat: int = 1) -> Env:
    """Build `task` with its episode RNG seeded by `seed`: same seed, same episodes."""
    domain = domain_of(task)
    if not isinstance(action_repeat, int) or action_repeat < 1:
        raise ConfigError(f"action_repeat={action_repeat!r} must be an integer >= 1")
    module = importlib.import_module(f"selfref.envs.{domain}")
    suffix = task[len(domain) + 1 :]
    return Env(module.load(suffix, int(seed)), task_name=task, action_repeat=action_repeat)


__all__ = [
    "ALL_TASKS",
    "DOMAINS",
    "GL_BACKENDS",
    "PRIMAL_TASK",
    "TASKS",
    "Env",
    "TimeStep",
    "domain_of",
    "enable_rendering",
    "make",
]
