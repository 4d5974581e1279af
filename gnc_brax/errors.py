"""The one error type of bad user input."""


class ConfigError(ValueError):
    """Bad user input: reported in one line, exit code 2."""
