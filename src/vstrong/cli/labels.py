"""``vstrong labels``: compute (or reuse) self-supervision labels of a log."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Literal

import yaml

from vstrong.labels import LabelConfig, LabelSet, ensure_labels, label_quality, write_overlays
from vstrong.labels.config import FootprintConfig, ProposerConfig, SamplingConfig
from vstrong.logs import Log
from vstrong.utils.atomic import atomic_write_text, make_temp_dir, replace_dir
from vstrong.utils.errors import ConfigError

OUTPUT_NAMES = frozenset({"config.yaml", "summary.json", "overlays", "label_quality.json"})
"""Everything ``vstrong labels`` writes into --out; a folder holding anything else is not
replaced."""


def labels(
    log: Path,
    out: Path,
    proposer: Literal["classical", "sam", "none"] = "classical",
    sam_weights: Path | None = None,
    cache_dir: Path | None = None,
    horizon: float = FootprintConfig.horizon,
    horizon_unit: Literal["samples", "metres", "seconds"] = FootprintConfig.horizon_unit,
    seed: int = SamplingConfig.seed,
    overlays: int = 20,
    frames: tuple[int, ...] = (),
    quiet: bool = False,
) -> int:
    """Compute footprint labels, mask proposals and point samples of a driving log.

    Labels are cached per frame under <log>/cache/labels/<config hash>-<log hash>/ (or
    --cache-dir), keyed by the label settings and the log's content, and reused on the
    next run; an interrupted run resumes. OUT receives config.yaml, summary.json (counts
    and skip reasons), overlays/NNNNNN.png (traces before / after occlusion filtering,
    samples, selected mask) and, when the log has ground-truth labels,
    label_quality.json. OUT is written as a whole (into a hidden folder beside it, then
    renamed): an interrupted run leaves the previous OUT, never half of a new one.

    Args:
        log: the log folder.
        out: folder for the summary, overlays and quality report.
        proposer: mask proposer: classical (offline, default), sam or none.
        sam_weights: local folder of a transformers SAM checkpoint (for --proposer sam).
        cache_dir: label cache root (default <log>/cache/labels).
        horizon: footprint horizon length, in --horizon-unit.
        horizon_unit: samples (pose-table samples, the paper's T=300), metres or seconds.
        seed: sampling seed.
        overlays: number of overlay pictures (evenly spread over the labelled frames).
        frames: compute only these frame positions (default: all).
        quiet: no progress bar.
    """
    config = LabelConfig(
        footprint=replace(FootprintConfig(), horizon=horizon, horizon_unit=horizon_unit),
        proposer=replace(
            ProposerConfig(),
            name=proposer,
            sam_weights=None if sam_weights is None else str(sam_weights),
        ),
        sampling=replace(SamplingConfig(), seed=seed),
    )
    _check_out(out)
    lg = Log.open(log)
    result = ensure_labels(
        lg, config, cache_dir=cache_dir, progress=not quiet, frames=list(frames) or None
    )
    q = _write_out(out, lg, result, overlays)
    _print_summary(result, q)
    return 0


def _write_out(out: Path, lg: Log, result: LabelSet, overlays: int) -> dict[str, object] | None:
    """Write --out as one unit (a hidden folder beside it, then renamed); returns the
    label quality when the log has ground-truth labels."""
    tmp = _temp_out(out)
    try:
        config = result.config
        atomic_write_text(tmp / "config.yaml", yaml.safe_dump(config.to_dict(), sort_keys=False))
        summary = result.summary()
        summary["skipped_frames"] = {
            str(i): {"reason": s.reason, "detail": s.detail}
            for i, s in sorted(result.skipped.items())
        }
        atomic_write_text(tmp / "summary.json", json.dumps(summary, indent=2))
        write_overlays(lg, result, tmp / "overlays", overlays)
        q = label_quality(lg, result) if lg.has_labels and len(result) else None
        if q is not None:
            atomic_write_text(tmp / "label_quality.json", json.dumps(q, indent=2))
        _check_out(out)  # still ours to replace (nothing was put there meanwhile)
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return q


def _print_summary(result: LabelSet, q: dict[str, object] | None) -> None:
    print(
        f"labels: {len(result)} of {len(result.frames)} frames labelled "
        f"({result.computed} computed, cache {result.folder})"
    )
    for reason, n in sorted(result.skip_counts.items()):
        print(f"  skipped {n} frame(s): {reason}")
    if q is not None:
        t, m = q["trajectory_mask"], q["proposer_mask"]
        print(f"  trajectory mask: precision {t['precision']} coverage {t['coverage']}")  # type: ignore[index]
        if m is not None:
            print(
                f"  proposer mask:   precision {m['precision']} iou {m['iou']} coverage "  # type: ignore[index]
                f"{m['coverage']} ({q['frames_with_mask']} frames, "  # type: ignore[index]
                f"{q['mask_over_traj_area']}x the trajectory's traversable area)"
            )


def _check_out(out: Path) -> None:
    """Refuse an --out that is a file, or a folder with anything but a previous output
    (it is replaced as a whole)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is a file, not a folder")
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir() if p.name not in OUTPUT_NAMES)
        if other:
            shown = ", ".join(other[:3]) + (", ..." if len(other) > 3 else "")
            raise ConfigError(
                f"--out {out}: exists and holds files vstrong labels did not write ({shown}); "
                "the output folder is replaced as a whole, so choose a new or empty folder"
            )


def _temp_out(out: Path) -> Path:
    """A fresh hidden folder beside ``out`` (same file system, so the rename is atomic);
    folders left by killed runs are removed first."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out {out}: cannot create its parent folder ({e.strerror})") from e
    prefix = f".{out.name}.tmp-"
    for stale in out.parent.glob(prefix + "*"):
        pid = stale.name[len(prefix) :].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)
    return make_temp_dir(out.parent, f"{prefix}{os.getpid()}-")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
