"""The one error type of bad user input, and the one line it is reported in."""


class ConfigError(ValueError):
    """Bad user input: reported in one line, exit code 2."""


def one_line(text) -> str:
    """``text`` with its control characters escaped: a path or value given with a newline in it
    still makes one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))
