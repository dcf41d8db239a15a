"""Errors and the skip signal of the label stage."""

from __future__ import annotations

from vstrong.utils.errors import UserError


class LabelError(UserError, ValueError):
    """Bad input to the label stage (the log, a frame, or the proposer setup)."""


class HorizonError(LabelError):
    """The poses needed for a frame's horizon are missing (frame time outside the pose
    table, or inside a gap of it)."""


class DepthShapeError(LabelError):
    """A depth map (or the ego mask) does not match the camera's image size."""


class ProposerWeightsError(LabelError):
    """The SAM weights folder is missing, incomplete or holds another kind of model."""


class FrameIndexError(LabelError, IndexError):
    """Requested frame positions are outside the log (an IndexError too, for callers that
    catch that)."""


class CacheDirError(LabelError):
    """A cache root (``cache_dir`` / ``--cache-dir``) is not a usable folder."""


class SkipFrame(Exception):  # noqa: N818 - a signal, not an error: skipped frames are normal
    """A frame yields no usable labels; ``reason`` is a short code, ``detail`` a sentence.

    Raised by :func:`vstrong.labels.compute_frame_labels`; :func:`ensure_labels` records
    it per frame (``LabelSet.skipped``) and counts it by reason.
    """

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")
