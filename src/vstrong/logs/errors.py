"""Errors raised for bad driving logs. Each names the file (and line) at fault."""

from __future__ import annotations

from pathlib import Path

from vstrong.utils.errors import UserError


class LogError(UserError):
    """A driving log is unreadable or inconsistent.

    Attributes:
        path: the file at fault.
        line: 1-based line in that file (tables count the header as line 1), if any.
        detail: what is wrong, without the location.
    """

    def __init__(self, path: str | Path, detail: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        self.detail = detail
        where = f"{self.path}" + (f", line {line}" if line is not None else "")
        super().__init__(f"{where}: {detail}")


class LogFormatError(LogError):
    """log.yaml is missing, not YAML, or lacks / mistypes a field."""


class FormatVersionError(LogFormatError):
    """log.yaml declares a format version this vstrong cannot read."""


class RigLogError(LogError):
    """A log's cameras do not fit the request: a rig opened as one camera without naming
    it, an unknown camera name, or cameras whose frames cannot be grouped."""


class MissingFileError(LogError):
    """A file the log refers to does not exist."""


class PathOutsideLogError(LogError):
    """A table points at a file outside the log folder (absolute path or '..')."""


class ImageSizeError(LogError):
    """An image, depth map, label or mask disagrees with the camera's image size."""


class TimestampError(LogError):
    """Timestamps are not finite and strictly increasing."""


class PoseError(LogError):
    """A pose is NaN / infinite or its rotation is not orthonormal."""


class TableError(LogError):
    """A frame or pose table has a bad header or a row that does not parse."""


class BevMapError(LogError):
    """The ground-truth BEV map file is malformed."""


class CorruptImageError(LogError):
    """An image, depth or label file is truncated or its data is corrupt.

    Raised instead of returning the partly grey picture a decoder makes of such a file.
    """


class OutputExistsError(UserError, FileExistsError):
    """A log writer's output exists and may not be replaced: overwrite is off, or it is
    not a vstrong log (nor an empty folder). Also a ``FileExistsError`` for older callers.

    Attributes:
        path: the output path.
        detail: what is wrong, without the path.
    """

    def __init__(self, path: str | Path, detail: str) -> None:
        self.path = Path(path)
        self.detail = detail
        super().__init__(f"{self.path}: {detail}")
