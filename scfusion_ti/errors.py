"""Errors that are the user's to fix: the CLI prints them as one line, without a traceback."""


class UserError(Exception):
    """A run cannot proceed because of its input (a path, a file, a config value)."""


def missing_extra(what: str, packages: str, extra: str, missing: ImportError) -> UserError:
    """The one-line error for a feature whose optional extra (one that make installs) is absent."""
    return UserError(f"{what} needs {packages} ({missing.name} is not installed): pip install -e '.[{extra}]' "
                     "(make does)")


class ConfigError(UserError):
    """A configuration value or key is invalid; the message names the key."""


class SystemClosedError(UserError, RuntimeError):
    """A call on a reconstruction (`SCFusion`, `DepthReconstruction`) after `close()` or the end of its
    `with` block: its map went back to the process's pool and may already be another system's."""
