"""Errors that reach the user as one line on stderr, never as a traceback."""

from __future__ import annotations

import sys
from typing import NoReturn


class ConfigError(ValueError):
    """Bad user input: a one-line message naming the bad value and the valid choices."""


class SnapshotNotFound(ConfigError):
    """The snapshot a finetuning run starts from is not there (`path`)."""

    def __init__(self, message: str, path: str) -> None:
        super().__init__(message)
        self.path = path


def interval_text(low: float, high: float, low_in: bool, high_in: bool) -> str:
    """`(0, inf)`, `(0, 1]`: an interval as the one-line errors write it."""
    return f"{'[' if low_in else '('}{low:g}, {high:g}{']' if high_in else ')'}"


def check_range(
    name: str, value: object, low: float, high: float, low_in: bool, high_in: bool
) -> None:
    """Refuse `value` unless it is a real number in the interval (`low_in`/`high_in`: whether
    the ends belong to it), naming the setting and the interval: `ddpg.lr='fast' is invalid;
    valid range: (0, inf)`."""
    real = isinstance(value, int | float) and not isinstance(value, bool)
    inside = real and (value >= low if low_in else value > low)  # type: ignore[operator]
    inside = inside and (value <= high if high_in else value < high)  # type: ignore[operator]
    if not inside:
        span = interval_text(low, high, low_in, high_in)
        raise ConfigError(f"{name}={value!r} is invalid; valid range: {span}")


class RunStopped(Exception):
    """A run that stopped itself on purpose, with one line saying why and what was kept; the
    exit status tells a scheduler what happened."""

    exit_code = 1


class NonFiniteError(RunStopped):
    """A loss, action, reward or weight became NaN or infinite: stopped before it was saved."""


def first_line(exc: BaseException, limit: int = 200) -> str:
    """An exception's first message line (or its type's name), for a one-line error about an
    error from a library whose exceptions share no base class."""
    line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return line if len(line) <= limit else line[: limit - 3] + "..."


class Preempted(RunStopped):
    """A stop signal: the run checkpointed after its current step and exits with 128 + the
    signal's number, as if the signal had ended it (what shells and schedulers expect)."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.exit_code = 128 + signum


class StoppedAsAsked(RunStopped):
    """`stop_at_frame` reached: the run checkpointed and stopped, as its command asked (exit
    status 0); the same command without it goes on."""

    exit_code = 0


class WriteFailed(RunStopped):
    """A full disk, a quota, a read-only or forbidden directory met while the run writes."""


def fail(message: str) -> NoReturn:
    """The one-line refusal every command ends with: `selfref: error: ...`, exit status 2."""
    print(f"selfref: error: {message}", file=sys.stderr)
    raise SystemExit(2)
