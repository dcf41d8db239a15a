"""The base class of errors that are the user's input, not a bug."""

from __future__ import annotations


class UserError(Exception):
    """Bad input (a file, a flag, a log): the CLI prints it as one line, no traceback."""


class ConfigError(UserError, ValueError):
    """A configuration value (a flag, a YAML key) has the wrong type or an impossible value.

    The message names the dotted key (``optim.lr``, ``vehicle.track_width``) and, where the
    value came from a file, the file. It is also a ``ValueError`` so callers that guard a
    library call with ``except ValueError`` keep working.
    """
