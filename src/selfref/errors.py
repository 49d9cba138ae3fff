"""Errors that reach the user as one line on stderr, never as a traceback."""


class ConfigError(ValueError):
    """Bad user input: a one-line message naming the bad value and the valid choices."""
