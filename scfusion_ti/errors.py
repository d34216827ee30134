"""Errors that are the user's to fix: the CLI prints them as one line, without a traceback."""


class UserError(Exception):
    """A run cannot proceed because of its input (a path, a file, a config value)."""


class ConfigError(UserError):
    """A configuration value or key is invalid; the message names the key."""
