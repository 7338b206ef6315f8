"""Errors that the shell turns into a one-line message and an exit code, never a traceback."""


class TrfcdError(Exception):
    """A user-facing error: bad config, bad argument, unusable file or interface. Exit code 2 by default."""

    exit_code = 2


class ConfigError(TrfcdError):
    """A configuration or parameter file is unusable; the message names the file and the key."""


class InterfaceError(TrfcdError):
    """A CAN interface cannot be opened; the message says what to do about it."""

    exit_code = 1
