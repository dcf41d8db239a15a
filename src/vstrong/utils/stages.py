"""Stages of a multi-step job (``vstrong demo``, ``vstrong experiment paper``) that are
reused only when they would come out the same.

A stage's output is a folder; beside it, ``<folder>.stage.json`` records the stage's
*key*, a hash of everything that changes the output (its config, seed, sizes, the keys of
the stages it reads, the package's algorithm versions), and whether it finished. A
rerun reuses a finished stage with the same key; any other key (a ``--quick`` run
followed by a full one into the same folder) removes the old output and computes it
again. An unfinished stage with the same key is continued (a training run resumes from
its own state). The record is written before the stage starts, so a folder without one
was not made by this mechanism: it is replaced only when it holds the stage's own output
files (a folder written before stage records existed), otherwise it is left alone and
the job stops with one line.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.errors import UserError

__all__ = ["RECORD_SUFFIX", "Stage", "StageError", "stage_key"]

RECORD_SUFFIX = ".stage.json"
_FORMAT = "vstrong-stage"


class StageError(UserError):
    """A stage's output folder exists but holds something this job did not write."""


def stage_key(inputs: Mapping[str, Any]) -> str:
    """16 hex digits of SHA-256 over ``inputs`` as canonical JSON (sorted keys; tuples
    and lists alike). ``inputs`` must be plain data (``vstrong.utils.plain.to_plain``)."""
    blob = json.dumps(inputs, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class Stage:
    """One stage: its output ``folder`` and the ``inputs`` that decide what it holds.

    Args:
        folder: the stage's output folder (removed as a whole when the key changed).
        inputs: plain data naming everything that changes the output.
        outputs: files (relative to ``folder``) a finished stage has; a finished record
            whose files are gone is not reused.
        markers: files that only this stage writes (default: ``outputs``); a folder
            without a record that holds any of them is taken for an older output of this
            stage (one from before stage records, or an interrupted one) and replaced.
    """

    def __init__(
        self,
        folder: str | os.PathLike[str],
        inputs: Mapping[str, Any],
        outputs: tuple[str, ...] = (),
        markers: tuple[str, ...] | None = None,
    ) -> None:
        self.folder = Path(folder)
        self.inputs = dict(inputs)
        self.outputs = outputs
        self.markers = outputs if markers is None else markers
        self.key = stage_key(self.inputs)

    @property
    def record_path(self) -> Path:
        return self.folder.with_name(self.folder.name + RECORD_SUFFIX)

    def record(self) -> dict[str, Any] | None:
        """The stage record on disk, or None (missing, unreadable, not a stage record)."""
        try:
            doc = json.loads(self.record_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None
        if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
            return None
        return doc

    def done(self) -> bool:
        """True when the folder holds a finished output made with this key."""
        doc = self.record()
        return (
            doc is not None
            and doc.get("key") == self.key
            and doc.get("complete") is True
            and self.folder.is_dir()
            and all((self.folder / name).exists() for name in self.outputs)
        )

    def begin(self) -> None:
        """Make way for computing the stage: remove an output made with another key (or
        an older output without a record), then record the key as unfinished.

        Raises:
            StageError: the folder exists without a record and does not look like this
                stage's output; nothing is removed.
        """
        doc = self.record()
        if self.folder.exists() or self.folder.is_symlink():
            if doc is None:
                if self.folder.is_symlink() or not self.folder.is_dir() or not self._looks_own():
                    raise StageError(
                        f"{self.folder} exists but was not written by this job (no "
                        f"{self.record_path.name} beside it); move it away or choose "
                        "another output folder"
                    )
                shutil.rmtree(self.folder)
            elif doc.get("key") != self.key:
                shutil.rmtree(self.folder)
        self._write(complete=False)

    def finish(self) -> None:
        """Record the stage as finished."""
        self._write(complete=True)

    def ensure(self, build: Callable[[], Any]) -> bool:
        """Run ``build`` unless the stage is done; True when it ran."""
        if self.done():
            return False
        self.begin()
        build()
        self.finish()
        return True

    # ------------------------------------------------------------------------ internals
    def _looks_own(self) -> bool:
        if not any(self.folder.iterdir()):
            return True  # an empty folder holds nothing to lose
        return any((self.folder / name).exists() for name in self.markers)

    def _write(self, complete: bool) -> None:
        doc = {"format": _FORMAT, "key": self.key, "complete": complete, "inputs": self.inputs}
        atomic_write_text(self.record_path, json.dumps(doc, indent=2, sort_keys=True) + "\n")
