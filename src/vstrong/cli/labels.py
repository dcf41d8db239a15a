"""``vstrong labels``: compute (or reuse) self-supervision labels of a log."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Literal

import yaml

from vstrong.labels import LabelConfig, ensure_labels, label_quality, write_overlays
from vstrong.labels.config import FootprintConfig, ProposerConfig, SamplingConfig
from vstrong.logs import Log
from vstrong.utils.atomic import atomic_write_text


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
    progress: bool = True,
) -> int:
    """Compute footprint labels, mask proposals and point samples of a driving log.

    Labels are cached per frame under <log>/cache/labels/<config hash>/ (or --cache-dir)
    and reused on the next run; an interrupted run resumes. OUT receives config.yaml,
    summary.json (counts and skip reasons), overlays/NNNNNN.png (traces before / after
    occlusion filtering, samples, selected mask) and, when the log has ground-truth
    labels, label_quality.json.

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
        progress: show a progress bar.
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
    lg = Log.open(log)
    try:
        result = ensure_labels(
            lg, config, cache_dir=cache_dir, progress=progress, frames=list(frames) or None
        )
    except IndexError as e:
        # Label errors are UserErrors (the dispatcher prints them); a bad --frames is not.
        print(f"vstrong labels: error: {e}", file=sys.stderr)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.yaml", yaml.safe_dump(config.to_dict(), sort_keys=False))
    summary = result.summary()
    summary["skipped_frames"] = {
        str(i): {"reason": s.reason, "detail": s.detail} for i, s in sorted(result.skipped.items())
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    write_overlays(lg, result, out / "overlays", overlays)
    print(
        f"labels: {len(result)} of {len(result.frames)} frames labelled "
        f"({result.computed} computed, cache {result.folder})"
    )
    for reason, n in sorted(result.skip_counts.items()):
        print(f"  skipped {n} frame(s): {reason}")
    if lg.has_labels and len(result):
        q = label_quality(lg, result)
        atomic_write_text(out / "label_quality.json", json.dumps(q, indent=2))
        t, m = q["trajectory_mask"], q["proposer_mask"]
        print(f"  trajectory mask: precision {t['precision']} coverage {t['coverage']}")  # type: ignore[index]
        if m is not None:
            print(
                f"  proposer mask:   precision {m['precision']} iou {m['iou']} coverage "  # type: ignore[index]
                f"{m['coverage']} ({q['frames_with_mask']} frames, "  # type: ignore[index]
                f"{q['mask_over_traj_area']}x the trajectory's traversable area)"
            )
    return 0
