"""The label cache: compute per-frame labels once, reuse them, resume after interruption.

Layout (``root`` defaults to ``<log>/cache/labels``)::

    <root>/<cache_key>-<data_key>/
        config.yaml           the LabelConfig that produced these labels
        frames/000042.npz     FrameLabels of frame position 42 (atomic write)
        skipped/000043.json   {"reason": ..., "detail": ...} for a frame without labels
        summary.json          counts of the last ensure_labels run

The folder name is the key of everything the labels are computed from: ``cache_key`` the
label config (:meth:`LabelConfig.cache_key`), ``data_key`` (:func:`data_key`) the log's
content as the labels read it (log.yaml: calibration, vehicle; the frame and pose tables;
the ego mask; the depth files and, when the proposer looks at images, the image files; the
SAM weights' content for the sam proposer). Any change to those gives a new folder, so a
stale label is never reused; the old folder is left alone (another process may still read
it) and can be deleted. Several logs can share one ``cache_dir``: their data keys differ.

A frame counts as done when either of its files exists; an interrupted run therefore
resumes where it stopped, and frames are independent (seeded per frame), so computing a
subset (a rank's shard, a few-shot split) gives the same labels as a full run.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import os
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from vstrong.labels.config import LabelConfig
from vstrong.labels.errors import (
    CacheDirError,
    FrameIndexError,
    HorizonError,
    LabelError,
    SkipFrame,
)
from vstrong.labels.frame import FrameLabels, compute_frame_labels
from vstrong.labels.proposers import Proposer, create_proposer, default_sam_folder
from vstrong.logs import Log, log_fingerprint
from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.hashing import tree_digest


@dataclass(frozen=True)
class SkipInfo:
    """Why a frame has no labels."""

    reason: str
    detail: str


class LazyLabels(Mapping[int, FrameLabels]):
    """Read-only mapping frame position -> FrameLabels, loaded from the cache on access.

    Keys are the labelled frames; ``get(i)`` is None for skipped or unrequested frames.
    """

    def __init__(self, owner: LabelSet) -> None:
        self._owner = owner

    def __getitem__(self, i: int) -> FrameLabels:
        if not self._owner.has(i):
            raise KeyError(i)
        return FrameLabels.load(self._owner.path(i))

    def __iter__(self) -> Iterator[int]:
        return iter(self._owner.labelled)

    def __len__(self) -> int:
        return len(self._owner.labelled)


@dataclass
class LabelSet:
    """Labels of (a subset of) a log's frames, backed by the cache folder.

    ``labels[i]`` / ``labels.get(i)`` loads the FrameLabels of frame position ``i``
    (None when skipped; ``labels.skipped[i]`` says why).
    """

    config: LabelConfig
    folder: Path
    frames: list[int]
    """Requested frame positions, ascending."""
    labelled: list[int] = field(default_factory=list)
    """Frame positions that have labels."""
    skipped: dict[int, SkipInfo] = field(default_factory=dict)
    computed: int = 0
    """How many frames this run computed (the rest came from the cache)."""

    def path(self, i: int) -> Path:
        return self.folder / "frames" / f"{i:06d}.npz"

    def has(self, i: int) -> bool:
        """Whether frame position ``i`` has labels."""
        k = bisect.bisect_left(self.labelled, i)  # labelled is kept sorted
        return k < len(self.labelled) and self.labelled[k] == i

    @property
    def labels(self) -> LazyLabels:
        """Mapping frame position -> FrameLabels of the labelled frames (lazy)."""
        return LazyLabels(self)

    def get(self, i: int) -> FrameLabels | None:
        """FrameLabels of frame ``i``, None when it was skipped (see ``skipped[i]``).

        Raises:
            KeyError: frame ``i`` was not requested.
        """
        if i in self.skipped:
            return None
        if not self.has(i):
            raise KeyError(f"frame {i} was not requested from this LabelSet")
        return FrameLabels.load(self.path(i))

    def __getitem__(self, i: int) -> FrameLabels | None:
        return self.get(i)

    def __iter__(self) -> Iterator[FrameLabels]:
        """Labelled frames in order (skipped frames are left out; see ``skipped``)."""
        for i in self.labelled:
            yield FrameLabels.load(self.path(i))

    def __len__(self) -> int:
        return len(self.labelled)

    @property
    def skip_counts(self) -> dict[str, int]:
        return dict(Counter(s.reason for s in self.skipped.values()))

    def summary(self) -> dict[str, object]:
        return {
            "cache": str(self.folder),
            "cache_key": self.config.cache_key(),
            "data_key": self.folder.name.rsplit("-", 1)[-1],
            "requested": len(self.frames),
            "labelled": len(self.labelled),
            "skipped": len(self.skipped),
            "skip_reasons": self.skip_counts,
            "computed_this_run": self.computed,
        }


def cache_folder(log: Log, config: LabelConfig, cache_dir: str | os.PathLike[str] | None) -> Path:
    """``<cache_dir or <log>/cache/labels>/<config.cache_key()>-<data_key(log, config)>``.

    Raises:
        CacheDirError: ``cache_dir`` exists and is not a folder.
    """
    root = Path(cache_dir) if cache_dir is not None else log.root / "cache" / "labels"
    check_cache_root(root)
    return root / f"{config.cache_key()}-{data_key(log, config)}"


def data_key(log: Log, config: LabelConfig) -> str:
    """12 hex digits of what the labels of ``log`` read besides the config: log.yaml, the
    frame and pose tables, the ego mask and the depth files (by size and modification
    time; :func:`vstrong.logs.log_fingerprint`), the image files when the proposer reads
    images, the SAM weights' content for the sam proposer, and a rig camera's name."""
    parts = ["meta", "frames", "poses", "ego_mask", "depth"]
    if config.proposer.name != "none":
        parts.append("images")
    h = hashlib.sha256(log_fingerprint(log, parts).encode())
    if log.meta.is_rig:
        # The cameras of a rig share log.yaml; their frame tables differ, and the name
        # says outright that two views of one log never share labels.
        h.update(f"camera {log.camera_name}".encode())
    if config.proposer.name == "sam":
        folder = Path(config.proposer.sam_weights or default_sam_folder()).expanduser()
        # A missing folder is reported by the proposer when it is built, with advice.
        h.update((tree_digest(folder) if folder.is_dir() else f"missing {folder}").encode())
    return h.hexdigest()[:12]


def check_cache_root(root: str | os.PathLike[str]) -> Path:
    """Refuse a cache root that exists but is not a folder (or lies below a file), with
    one line naming it; returns it as a Path. Nothing is created."""
    root = Path(root)
    for p in (root, *root.parents):
        if p.exists():
            if not p.is_dir():
                what = "is a file" if p == root else f"lies below the file {p}"
                raise CacheDirError(
                    f"cache folder {root} {what}, not a folder (check --cache-dir / cache_dir)"
                )
            break
    return root


def _make_dirs(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CacheDirError(f"cannot create cache folder {folder}: {e.strerror or e}") from e


def _skip_path(folder: Path, i: int) -> Path:
    return folder / "skipped" / f"{i:06d}.json"


def ensure_labels(
    log: Log,
    config: LabelConfig | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
    frames: Iterable[int] | None = None,
    proposer: Proposer | None = None,
    strict: bool = False,
    indices: Iterable[int] | None = None,
) -> LabelSet:
    """Compute the labels of ``frames`` (default all) or reuse them from the cache.

    Args:
        log: an open log.
        config: label settings (default: the paper's).
        cache_dir: cache root; default ``<log>/cache/labels``. Labels go to
            ``<cache_dir>/<config.cache_key()>-<data_key(log, config)>/`` (see
            :func:`cache_folder`), so a changed log never reuses old labels.
        progress: show a progress bar.
        frames: frame positions to compute (a shard or a few-shot subset).
        proposer: reuse an already-built proposer (default: built from the config, only
            when some frame needs computing).
        strict: raise HorizonError for a frame with a missing pose instead of recording
            it as skipped with reason "pose_missing".
        indices: another name for ``frames`` (give one of the two).

    Returns:
        :class:`LabelSet`; every requested frame is either labelled or in ``skipped``.
    """
    if indices is not None:
        if frames is not None:
            raise ValueError("give frames or indices, not both")
        frames = indices
    config = config or LabelConfig()
    folder = cache_folder(log, config, cache_dir)
    wanted = _wanted_frames(log, frames)
    _make_dirs(folder)
    cfg_path = folder / "config.yaml"
    if not cfg_path.exists():
        atomic_write_text(cfg_path, yaml.safe_dump(config.to_dict(), sort_keys=False))
    result = LabelSet(config=config, folder=folder, frames=wanted)
    todo = _reuse_cached(result, folder, wanted)
    if todo:
        _compute(log, result, folder, todo, proposer, progress, strict)
    atomic_write_text(folder / "summary.json", json.dumps(result.summary(), indent=2))
    return result


def _wanted_frames(log: Log, frames: Iterable[int] | None) -> list[int]:
    """Sorted distinct frame positions to label (all by default), checked against the log."""
    wanted = sorted(set(range(len(log)) if frames is None else (int(i) for i in frames)))
    bad = [i for i in wanted if not 0 <= i < len(log)]
    if bad:
        # A rig's cameras may have different frame counts: say whose count this is.
        where = f"{log.root} camera {log.camera_name}" if log.meta.is_rig else f"{log.root}"
        raise FrameIndexError(
            f"frame positions {bad[:5]} out of range for {where} with {len(log)} frames "
            f"(positions 0..{len(log) - 1})"
        )
    return wanted


def _reuse_cached(result: LabelSet, folder: Path, wanted: list[int]) -> list[int]:
    """Record the cached labels and skips of ``wanted`` frames in ``result``; return the
    frames still to compute (an unreadable skip record is recomputed)."""
    todo: list[int] = []
    for i in wanted:
        skip = _skip_path(folder, i)
        if result.path(i).is_file():
            result.labelled.append(i)
        elif skip.is_file():
            try:
                doc = json.loads(skip.read_text(encoding="utf-8"))
                result.skipped[i] = SkipInfo(str(doc["reason"]), str(doc["detail"]))
            except (json.JSONDecodeError, KeyError):
                todo.append(i)  # unreadable record: recompute
        else:
            todo.append(i)
    return todo


def _compute(
    log: Log,
    result: LabelSet,
    folder: Path,
    todo: list[int],
    proposer: Proposer | None,
    progress: bool,
    strict: bool,
) -> None:
    """Label the ``todo`` frames (ascending) into the cache and ``result``."""
    config = result.config
    if proposer is None:
        proposer = create_proposer(config.proposer)
    it: Iterable[int] = todo
    if progress:
        from vstrong.utils.progress import progress as progress_bar

        it = progress_bar(todo, desc=f"labels {log.root.name}", unit="frame")
    for i in it:  # frames in ascending order, so labelled stays sorted
        try:
            labels = compute_frame_labels(log, i, config, proposer)
        except SkipFrame as s:
            _record_skip(result, folder, i, s.reason, s.detail)
            continue
        except HorizonError as e:
            if strict:
                raise
            _record_skip(result, folder, i, "pose_missing", str(e))
            continue
        labels.save(result.path(i))
        result.labelled.append(i)
        result.computed += 1
    result.labelled.sort()


def _record_skip(result: LabelSet, folder: Path, i: int, reason: str, detail: str) -> None:
    atomic_write_text(_skip_path(folder, i), json.dumps({"reason": reason, "detail": detail}))
    result.skipped[i] = SkipInfo(reason, detail)
    result.computed += 1


def load_config(folder: str | os.PathLike[str]) -> LabelConfig:
    """The LabelConfig stored in a cache folder."""
    path = Path(folder) / "config.yaml"
    if not path.is_file():
        raise LabelError(f"{path} is missing: not a label cache folder")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        raise LabelError(f"{path}: not valid YAML: {' '.join(str(e).split())}") from None
    return LabelConfig.from_dict(doc, source=path)
