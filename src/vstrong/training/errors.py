"""Errors of the training stage: each is the user's input (a flag, the logs), not a bug,
so the CLI prints it as one line."""

from __future__ import annotations

from vstrong.utils.errors import UserError


class TrainingDivergedError(UserError, RuntimeError):
    """The loss or a weight became NaN / infinite; nothing of the diverged model was saved.

    ``step`` is the 1-based optimiser step at which it was seen.
    """

    def __init__(self, message: str, step: int) -> None:
        super().__init__(message)
        self.step = step


class NoTrainingDataError(UserError, ValueError):
    """No logs, or no labelled frame in them, to train on. Also a ``ValueError`` so
    callers that guarded ``train`` with ``except ValueError`` keep working."""


class RunFolderError(UserError):
    """``--out`` cannot be used as it is: it holds files vstrong did not write (which it
    never deletes or overwrites), or is not a folder."""


class RunLockedError(RunFolderError):
    """Another vstrong run holds the run folder's lock (``<out>/.lock``).

    ``pid`` is the holder's process id as it wrote it into the lock file (None if unknown).
    """

    def __init__(self, message: str, pid: int | None) -> None:
        super().__init__(message)
        self.pid = pid


class ResumeMismatchError(UserError, ValueError):
    """The run folder's resumable state was made with another configuration or other
    training data. Also a ``ValueError``, as this refusal was before."""


class TrainingStateError(UserError, RuntimeError):
    """The run folder's resumable state is unreadable, or its files do not belong to one
    checkpoint. Also a ``RuntimeError``, as an unreadable state was before."""
