"""Errors that reach the user as one line on stderr, never as a traceback."""


class ConfigError(ValueError):
    """Bad user input: a one-line message naming the bad value and the valid choices."""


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
        span = f"{'[' if low_in else '('}{low:g}, {high:g}{']' if high_in else ')'}"
        raise ConfigError(f"{name}={value!r} is invalid; valid range: {span}")
