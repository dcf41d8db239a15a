"""The run folder (``--out``): what a training run may write, delete and resume there.

- **Lock**: a run holds an exclusive, non-blocking ``flock`` on ``<out>/.lock`` (with its
  PID and host written inside) from before it writes anything until it returns or dies;
  a second run into the same folder fails at once naming the holder. The kernel drops the
  lock with the process, so a lock file left by a killed run blocks nothing. Under
  torch.distributed only rank 0 (the only writer) takes it.
- **Whose folder**: vstrong writes into ``--out`` only when it is missing, empty, or holds
  nothing but the names a run writes (:data:`RUN_ENTRIES`); it never deletes or overwrites
  anything else.
- **Resumable state**: ``<out>/state/`` is written as one unit: every file goes into a
  fresh ``.state.tmp-*`` folder which then replaces ``state/`` (``utils.atomic.replace_dir``),
  so ``state/`` is always one whole checkpoint. ``state/state.json`` (the manifest) tags the
  folder as vstrong's (``format: vstrong-train-state``), records the step, a run id and the
  training data; the step and run id are also in both safetensors files' metadata and are
  cross-checked on load.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from safetensors import SafetensorError, safe_open
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

import vstrong
from vstrong.logs import log_fingerprint
from vstrong.training.data import PreparedLog
from vstrong.training.errors import (
    ResumeMismatchError,
    RunFolderError,
    RunLockedError,
    TrainingStateError,
)
from vstrong.utils.atomic import (
    atomic_write_bytes,
    atomic_write_text,
    make_temp_dir,
    replace_dir,
)

LOCK_FILE = ".lock"
STATE_DIR = "state"
STATE_MANIFEST = "state.json"
STATE_FORMAT = "vstrong-train-state"
STATE_VERSION = 1
STATE_FILES = frozenset(
    {"model.safetensors", "model.yaml", "trainer.safetensors", "config.yaml", STATE_MANIFEST}
)
"""Exactly the files of a ``state/`` folder."""
_LEGACY_STATE_FILES = STATE_FILES - {STATE_MANIFEST}
"""A ``state/`` of vstrong before the manifest (files written one by one)."""
RUN_ENTRIES = frozenset(
    {
        "model.safetensors",
        "model.yaml",
        "config.yaml",
        "metrics.jsonl",
        "train_summary.json",
        STATE_DIR,
        LOCK_FILE,
    }
)
"""The names a training run (V-STRONG or a baseline) writes directly in ``--out``."""
_TMP_PREFIX = f".{STATE_DIR}.tmp-"
_OLD_PREFIX = f".{STATE_DIR}.old-"  # replace_dir's name for the folder it moves aside
_RETRY_HINT = "rerun with --no-resume to start over, or use another --out"


def _is_write_leftover(name: str, names: frozenset[str]) -> bool:
    """An ``atomic_write_*`` temp file of one of ``names`` left by a killed process."""
    return name.endswith(".tmp") and any(name.startswith(f".{n}.") for n in names)


def _ours_in_out(name: str) -> bool:
    return (
        name in RUN_ENTRIES
        or name.startswith((_TMP_PREFIX, _OLD_PREFIX))
        or _is_write_leftover(name, RUN_ENTRIES)
    )


def check_out_folder(out: Path) -> None:
    """Refuse an ``out`` that is not a folder, or holds anything a run does not write.

    Raises:
        RunFolderError: naming the folder and (some of) the foreign entries.
    """
    if out.is_symlink() and not out.exists():
        raise RunFolderError(f"--out {out} is a broken symbolic link")
    if not out.exists():
        return
    if not out.is_dir():
        raise RunFolderError(f"--out {out} exists and is not a folder")
    foreign = sorted(p.name for p in out.iterdir() if not _ours_in_out(p.name))
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        shown = ", ".join(foreign[:3]) + more
        raise RunFolderError(
            f"--out {out} holds files that are not a vstrong run ({shown}); vstrong writes only "
            "into a new or empty folder or an earlier run's folder: use another --out"
        )


class RunLock:
    """An exclusive, non-blocking ``flock`` on ``folder/.lock`` holding the owner's PID."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / LOCK_FILE
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        for _ in range(5):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise self._locked() from None
            except OSError as e:
                os.close(fd)
                raise RunFolderError(f"cannot lock {self.path}: {e.strerror}") from None
            # The holder before us may have deleted the file after we opened it: then our
            # lock is on a file nobody else will open, so try again on the current one.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
                self._fd = fd
                return self
            os.close(fd)
        raise RunFolderError(f"cannot lock {self.path}: it keeps being replaced")

    def _locked(self) -> RunLockedError:
        try:
            parts = self.path.read_text().split()
        except OSError:
            parts = []
        pid = int(parts[0]) if parts and parts[0].isdigit() else None
        who = "PID unknown" if pid is None else f"PID {pid}"
        if len(parts) > 1 and parts[1] != socket.gethostname():
            who += f" on {parts[1]}"
        return RunLockedError(
            f"--out {self.path.parent} is in use by another vstrong run ({who}, holding "
            f"{self.path}); wait for it to finish or use another --out",
            pid,
        )

    def release(self, remove: bool = False) -> None:
        """Drop the lock; ``remove`` also deletes the lock file (while still holding it,
        so nobody can be holding it at that moment)."""
        if self._fd is None:
            return
        if remove:
            self.path.unlink(missing_ok=True)
        os.close(self._fd)  # closing drops the flock
        self._fd = None


@contextmanager
def claim_run_folder(out: Path, main: bool = True) -> Iterator[None]:
    """Hold ``out``'s lock for the ``with`` block, after checking ``out`` is ours to write.

    A folder this call created that holds nothing but the lock when the block ends (the
    run failed before writing anything) is removed again. ``main=False`` (ranks other
    than 0, which write nothing) does nothing.

    Raises:
        RunFolderError: ``out`` holds foreign files or is not a folder.
        RunLockedError: another run holds the lock.
    """
    if not main:
        yield
        return
    out = Path(out)
    check_out_folder(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    lock = RunLock(out)
    try:
        lock.acquire()
    except BaseException:
        if created:
            _remove_if_only_lock(out)
        raise
    only_lock = False
    try:
        yield
    finally:
        only_lock = created and [p.name for p in out.iterdir()] == [LOCK_FILE]
        lock.release(remove=only_lock)
        if only_lock:
            _remove_if_only_lock(out)


def _remove_if_only_lock(out: Path) -> None:
    try:
        if [p.name for p in out.iterdir()] == [LOCK_FILE]:
            (out / LOCK_FILE).unlink()
        out.rmdir()
    except OSError:
        pass  # someone else is using it by now: theirs


# --- recognising, writing and checking state/ -------------------------------------------


def _foreign_state(state: Path, why: str) -> RunFolderError:
    return RunFolderError(
        f"{state} was not written by vstrong ({why}); vstrong neither resumes from it nor "
        "deletes it: move it away or use another --out"
    )


def safetensors_metadata(path: Path) -> dict[str, str]:
    """The string metadata of a safetensors file.

    Raises:
        TrainingStateError: the file is missing or not a (whole) safetensors file.
    """
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except (OSError, SafetensorError, ValueError) as e:
        why = (str(e).splitlines() or [type(e).__name__])[0]
        raise TrainingStateError(
            f"{path}: unreadable training state ({why}); {_RETRY_HINT}"
        ) from None


def recognise_state(state: Path) -> dict[str, Any] | None:
    """Whether ``state`` is a training state vstrong wrote.

    Returns:
        Its manifest, or None for a state of an older vstrong (no manifest: exactly the
        files it wrote, and a ``trainer.safetensors`` with vstrong's metadata).

    Raises:
        RunFolderError: anything else (a user's own ``state/`` folder).
        TrainingStateError: a manifest of a newer format.
    """
    if state.is_symlink() or not state.is_dir():
        raise _foreign_state(state, "not a folder")
    names = {p.name for p in state.iterdir() if not _is_write_leftover(p.name, STATE_FILES)}
    if STATE_MANIFEST in names:
        try:
            manifest = json.loads((state / STATE_MANIFEST).read_text())
        except (OSError, ValueError) as e:
            raise _foreign_state(state, f"{STATE_MANIFEST} is unreadable: {e}") from None
        if not isinstance(manifest, dict) or manifest.get("format") != STATE_FORMAT:
            raise _foreign_state(state, f"{STATE_MANIFEST} has no format: {STATE_FORMAT}")
        if names != STATE_FILES:
            extra, missing = sorted(names - STATE_FILES), sorted(STATE_FILES - names)
            raise _foreign_state(
                state,
                "its files are not a vstrong state: "
                + ", ".join([f"unexpected {n}" for n in extra] + [f"missing {n}" for n in missing]),
            )
        if not isinstance(manifest.get("version"), int) or manifest["version"] > STATE_VERSION:
            raise TrainingStateError(
                f"{state} was written by a newer vstrong (state format "
                f"{manifest.get('version')}); update vstrong, or {_RETRY_HINT}"
            )
        return manifest
    if names <= _LEGACY_STATE_FILES and "trainer.safetensors" in names:
        try:
            meta = safetensors_metadata(state / "trainer.safetensors")
        except TrainingStateError:
            meta = {}
        if {"step", "scalars", "param_groups"} <= meta.keys():
            return None
    unexpected = sorted(names - _LEGACY_STATE_FILES)
    why = f"unexpected {', '.join(unexpected[:3])}" if unexpected else f"no {STATE_MANIFEST}"
    raise _foreign_state(state, why)


def _spare_states(out: Path) -> list[Path]:
    """Unfinished (``.state.tmp-*``) and moved-aside (``.state.old-*``) state folders."""
    found = [*out.glob(f"{_OLD_PREFIX}*"), *out.glob(f"{_TMP_PREFIX}*")]
    return [p for p in found if p.is_dir() and not p.is_symlink()]


def prepare_state(out: Path, resume: bool) -> None:
    """Tidy ``out/state`` before a run (rank 0, lock held).

    Recovers a state left aside by a kill in the middle of a swap, removes unfinished temp
    states, removes an empty ``state/``, and without ``resume`` deletes the state, but only
    one vstrong wrote.

    Raises:
        RunFolderError: without ``resume``, ``state/`` is not vstrong's.
    """
    state = out / STATE_DIR
    if not state.exists() and not state.is_symlink():
        # replace_dir moves the old state aside, then the new one into place: killed in
        # between, both are complete; adopt the later one.
        best: tuple[int, Path] | None = None
        for cand in _spare_states(out):
            try:
                manifest = recognise_state(cand)
                step = int(manifest["step"]) if manifest is not None else None
            except (RunFolderError, TrainingStateError, KeyError, TypeError, ValueError):
                continue
            if step is not None and (best is None or step > best[0]):
                best = (step, cand)
        if best is not None:
            os.replace(best[1], state)
    # Whatever else is left of earlier swaps is vstrong's own leftovers (only its files).
    for spare in _spare_states(out):
        if all(
            p.name in STATE_FILES or _is_write_leftover(p.name, STATE_FILES)
            for p in spare.iterdir()
        ):
            shutil.rmtree(spare, ignore_errors=True)
    if state.is_dir() and not state.is_symlink() and not any(state.iterdir()):
        state.rmdir()
    if not resume and (state.exists() or state.is_symlink()):
        recognise_state(state)
        shutil.rmtree(state)


def write_state(out: Path, fill: Callable[[Path], None]) -> None:
    """Write ``out/state`` as one unit: ``fill`` writes the files into a fresh temp folder
    (the manifest last), which then replaces ``state/``."""
    tmp = make_temp_dir(out, _TMP_PREFIX)
    try:
        fill(tmp)
        replace_dir(tmp, out / STATE_DIR)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def new_run_id() -> str:
    return uuid.uuid4().hex[:16]


def write_manifest(folder: Path, run_id: str, step: int, data: list[dict[str, Any]]) -> None:
    manifest = {
        "format": STATE_FORMAT,
        "version": STATE_VERSION,
        "run_id": run_id,
        "step": step,
        "vstrong_version": vstrong.__version__,
        "data": data,
    }
    atomic_write_text(folder / STATE_MANIFEST, json.dumps(manifest, indent=1))


def stamp_safetensors(path: Path, run_id: str, step: int) -> None:
    """Add the run id and step to a safetensors file's metadata (rewriting it)."""
    raw = path.read_bytes()
    meta = safetensors_metadata(path)
    meta.update(run_id=run_id, step=str(step))
    atomic_write_bytes(path, st_save(st_load(raw), metadata=meta))


def training_data(prepared: Sequence[PreparedLog]) -> list[dict[str, Any]]:
    """What a run trains on, as recorded in its state: per log, in order, its resolved
    path, content fingerprint (:func:`vstrong.logs.log_fingerprint`: what training reads
    of it) and the frame positions of its samples."""
    return [
        {
            "log": str(p.log.root.resolve()),
            # A rig's cameras share the folder; one-camera records stay as they were, so
            # a run from before rigs still resumes.
            **({"camera": p.log.camera_name} if p.log.meta.is_rig else {}),
            "fingerprint": log_fingerprint(p.log),
            "samples": len(p.samples),
            "frames": [s.position for s in p.samples],
        }
        for p in prepared
    ]


def _data_difference(saved: list[dict[str, Any]], now: list[dict[str, Any]]) -> str | None:
    if len(saved) != len(now) or any("fingerprint" not in d for d in saved):
        then = ", ".join(str(d.get("log", "?")) for d in saved)
        return (
            f"it was trained on {len(saved)} log(s) ({then}), "
            f"not {len(now)} ({', '.join(d['log'] for d in now)})"
        )
    for i, (a, b) in enumerate(zip(saved, now, strict=True)):
        which = f"log {i + 1}" if len(now) > 1 else "the log"
        # The path alone may change (a log moved or copied): the content decides.
        if a["fingerprint"] != b["fingerprint"]:
            return (
                f"{which} {b['log']} is not the log it was trained on ({a['log']}): its "
                "content differs (log.yaml, the frame / pose tables or the frame files)"
            )
        if a.get("frames") != b["frames"]:
            counts = f"{a.get('samples')} frames then, {b['samples']} now"
            if a.get("samples") == b["samples"]:
                counts = f"{b['samples']} frames, not the same ones"
            return f"the frames selected from {which} {b['log']} differ ({counts})"
    return None


RESUME_IGNORED = ("backend", "uncertainty")
"""Training-config keys a resumed run may change: they alter no training step. The encoder
backend computes the same features (OpenVINO's CPU plugin runs torch's oneDNN kernels;
bitwise equal on Lite1), and the uncertainty memory is fitted after the last step."""


def config_difference(saved: Any, now: Any, prefix: str = "") -> list[str]:
    """``key: old -> new`` for every dotted key whose value differs."""
    if isinstance(saved, Mapping) and isinstance(now, Mapping):
        out: list[str] = []
        for k in list(saved) + [k for k in now if k not in saved]:
            key = f"{prefix}{k}"
            if k not in now:
                out.append(f"{key}: {saved[k]!r} -> (absent)")
            elif k not in saved:
                out.append(f"{key}: (absent) -> {now[k]!r}")
            else:
                out += config_difference(saved[k], now[k], f"{key}.")
        return out
    return [] if saved == now else [f"{prefix.rstrip('.')}: {saved!r} -> {now!r}"]


def precheck_state(state: Path, resume: bool, config: dict[str, Any]) -> None:
    """The checks of ``state`` that need no training data, made before a run's label /
    feature pass so that it fails at once: a ``state/`` vstrong did not write (neither
    resumed from nor deleted), and resuming with another config."""
    if not (state.exists() or state.is_symlink()):
        return
    if state.is_dir() and not state.is_symlink() and not any(state.iterdir()):
        return
    if resume:
        check_resumable(state, config)
    else:
        recognise_state(state)


def check_resumable(
    state: Path, config: dict[str, Any], data: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """Everything that must hold before resuming from ``state``, cheapest first: it is
    vstrong's, was made with this config and this data (skipped when ``data`` is None),
    and its files are one checkpoint.

    Returns:
        The manifest.

    Raises:
        RunFolderError: not vstrong's state.
        ResumeMismatchError: another config or other data (the message says which).
        TrainingStateError: unreadable, torn, or from an older vstrong.
    """
    import yaml

    out = state.parent
    manifest = recognise_state(state)
    if manifest is None:
        raise TrainingStateError(
            f"{state} was written by an older vstrong that did not record its training "
            f"data, so resuming from it cannot be checked; {_RETRY_HINT}"
        )
    try:
        saved_config = yaml.safe_load((state / "config.yaml").read_text())
    except (OSError, ValueError, yaml.YAMLError) as e:
        raise TrainingStateError(
            f"{state / 'config.yaml'}: unreadable training state ({e}); {_RETRY_HINT}"
        ) from None
    diff = [
        d
        for d in config_difference(saved_config, config)
        if d.split(":", 1)[0].split(".", 1)[0] not in RESUME_IGNORED
    ]
    if diff:
        shown = "; ".join(diff[:4]) + (f"; and {len(diff) - 4} more" if len(diff) > 4 else "")
        raise ResumeMismatchError(
            f"{out} holds a run with a different config ({shown}) that cannot be resumed; "
            f"{_RETRY_HINT}"
        )
    if data is None:
        return manifest
    why = _data_difference(list(manifest.get("data") or []), data)
    if why:
        raise ResumeMismatchError(f"cannot resume {out}: {why}; {_RETRY_HINT}")
    steps = {STATE_MANIFEST: (str(manifest.get("step")), str(manifest.get("run_id")))}
    for name, needs in (
        ("model.safetensors", {"step", "run_id"}),
        ("trainer.safetensors", {"step", "run_id", "scalars", "param_groups"}),
    ):
        meta = safetensors_metadata(state / name)
        if not needs <= meta.keys():
            raise TrainingStateError(
                f"{state / name}: unreadable training state (its metadata lacks "
                f"{', '.join(sorted(needs - meta.keys()))}); {_RETRY_HINT}"
            )
        steps[name] = (meta["step"], meta["run_id"])
    if len(set(steps.values())) > 1:
        at = ", ".join(f"{n} is at step {s}" for n, (s, _) in steps.items())
        runs = len({r for _, r in steps.values()})
        raise TrainingStateError(
            f"{state} does not hold one checkpoint ({at}"
            + (", from different runs" if runs > 1 else "")
            + f"); {_RETRY_HINT}"
        )
    return manifest
