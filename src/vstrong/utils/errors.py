"""The base class of errors that are the user's input, not a bug."""

from __future__ import annotations


class UserError(Exception):
    """Bad input (a file, a flag, a log): the CLI prints it as one line, no traceback."""
