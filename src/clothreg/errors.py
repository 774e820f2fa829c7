"""Exceptions that the CLI turns into a one-line message and a non-zero exit."""


class ClothregError(Exception):
    """Base class for errors a user can act on (bad input, bad config)."""


class InputError(ClothregError):
    """An input file or directory is missing, unreadable or inconsistent."""


class ConfigError(ClothregError):
    """The configuration is invalid."""


class ClothregWarning(UserWarning):
    """Something the user should know that does not stop the command (the CLI prints it
    as ``clothreg <command>: warning: ...``)."""
