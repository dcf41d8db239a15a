"""``vstrong labels``: compute (or reuse) self-supervision labels of a log."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from numpy.typing import NDArray

from vstrong.labels import LabelConfig, LabelSet, ensure_labels, label_quality, write_overlays
from vstrong.labels.config import FootprintConfig, ProposerConfig, SamplingConfig
from vstrong.labels.errors import DepthShapeError, HorizonError
from vstrong.labels.frame import has_depth
from vstrong.labels.geometric import (
    GROUND,
    IGNORED,
    OBSTACLE,
    GeometricTruth,
    GeometricTruthConfig,
    TruthAgreement,
    frame_geometric_truth,
    truth_agreement,
)
from vstrong.labels.overlay import geometric_truth_panels
from vstrong.labels.rig import (
    EgoFootprintCheck,
    camera_label_stats,
    ego_check_plain,
    ego_footprint_check,
    ego_mask_warning,
)
from vstrong.logs import Log
from vstrong.logs.imageio import encode_png
from vstrong.logs.rig import Rig
from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text, make_temp_dir, replace_dir
from vstrong.utils.config import to_plain
from vstrong.utils.errors import ConfigError
from vstrong.utils.progress import progress as progress_bar

OUTPUT_NAMES = frozenset(
    {
        "config.yaml",
        "summary.json",
        "overlays",
        "label_quality.json",
        "geometric",
        "geometric.json",
    }
)
"""Everything ``vstrong labels`` writes into --out; a folder holding anything else is not
replaced."""
RIG_SUMMARY = "cameras.json"
"""A rig's --out holds one folder per camera (the one-camera layout) and this summary."""


def labels(
    log: Path,
    out: Path,
    proposer: Literal["classical", "sam", "none"] = "classical",
    sam_weights: Path | None = None,
    cache_dir: Path | None = None,
    horizon: float = FootprintConfig.horizon,
    horizon_unit: Literal["samples", "metres", "seconds"] = FootprintConfig.horizon_unit,
    past_horizon: float = FootprintConfig.past_horizon_s,
    cameras: str | None = None,
    seed: int = SamplingConfig.seed,
    overlays: int = 20,
    frames: tuple[int, ...] = (),
    geometric: bool = False,
    ground_tol: float = GeometricTruthConfig.ground_tol,
    obstacle_height: float = GeometricTruthConfig.obstacle_height,
    quiet: bool = False,
) -> int:
    """Compute footprint labels, mask proposals and point samples of a driving log.

    Labels are cached per frame under <log>/cache/labels/<config hash>-<log hash>/ (or
    --cache-dir), keyed by the label settings and the log's content, and reused on the
    next run; an interrupted run resumes. OUT receives config.yaml, summary.json (counts
    and skip reasons), overlays/NNNNNN.png (traces before / after occlusion filtering,
    samples, selected mask) and, when the log has ground-truth labels,
    label_quality.json. With --geometric also the geometric truth (ground / obstacle /
    ignored per pixel from the depth or LiDAR, docs/labels.md "Geometric truth") of the
    frames: geometric/NNNNNN.png for the overlays' frames and geometric.json (thresholds,
    shares per frame, agreement with the log's ground-truth labels when it has them).
    A rig log labels every camera (or --cameras): OUT holds one such folder per camera
    and cameras.json (per camera: shares of frames with future / past footprint
    positives, pixels per frame, precision, the ego-mask check). A camera whose
    footprint lands on the robot's body gets a one-line warning.
    OUT is written as a whole (into a hidden folder beside it, then renamed): an
    interrupted run leaves the previous OUT, never half of a new one.

    Args:
        log: the log folder.
        out: folder for the summary, overlays and quality report.
        proposer: mask proposer: classical (offline, default), sam or none.
        sam_weights: local folder of a transformers SAM checkpoint (for --proposer sam).
        cache_dir: label cache root (default <log>/cache/labels).
        horizon: footprint horizon length, in --horizon-unit.
        horizon_unit: samples (pose-table samples, the paper's T=300), metres or seconds.
        past_horizon: also label the wheel track driven in this many seconds before
            each frame (0: none, the default): what cameras looking back see.
        cameras: a rig log's cameras to label, separated by commas (default all).
        seed: sampling seed.
        overlays: number of overlay pictures per camera (evenly spread over the labelled
            frames).
        frames: compute only these frame positions (default: all; of every camera).
        geometric: also derive the geometric truth of the frames (needs depth or LiDAR).
        ground_tol: geometric truth: ground is at most this high above the local ground (m).
        obstacle_height: geometric truth: obstacles stand at least this high above it (m).
        quiet: no progress bar.
    """
    truth_config = _truth_config(geometric, ground_tol, obstacle_height)
    config = LabelConfig(
        footprint=replace(
            FootprintConfig(),
            horizon=horizon,
            horizon_unit=horizon_unit,
            past_horizon_s=past_horizon,
        ),
        proposer=replace(
            ProposerConfig(),
            name=proposer,
            sam_weights=None if sam_weights is None else str(sam_weights),
        ),
        sampling=replace(SamplingConfig(), seed=seed),
    )
    _check_horizons(horizon, past_horizon)
    rig = Rig.open(log, _camera_list(cameras))
    run = _Run(config, cache_dir, overlays, list(frames) or None, truth_config, not quiet)
    if not rig.meta.is_rig:
        return _label_one(run, out, rig[rig.names[0]])
    return _label_rig(run, out, rig)


def _check_horizons(horizon: float, past_horizon: float) -> None:
    """Refuse a horizon that labels nothing or nonsense before any work, naming the flag
    (a NaN would otherwise surface later as the cache key's unreadable config value)."""
    if not (np.isfinite(horizon) and horizon > 0):
        raise ConfigError(f"--horizon must be a positive finite number, got {horizon}")
    if not (np.isfinite(past_horizon) and past_horizon >= 0):
        raise ConfigError(f"--past-horizon must be seconds >= 0 (finite), got {past_horizon}")


@dataclass(frozen=True)
class _Run:
    """The settings of one ``vstrong labels`` run, the same for every camera."""

    config: LabelConfig
    cache_dir: Path | None
    overlays: int
    frames: list[int] | None
    truth_config: GeometricTruthConfig | None
    progress: bool

    def label(self, lg: Log) -> LabelSet:
        return ensure_labels(
            lg, self.config, cache_dir=self.cache_dir, progress=self.progress, frames=self.frames
        )


def _camera_list(text: str | None) -> list[str] | None:
    """``--cameras "front,left"`` -> ["front", "left"]; None or "all" -> None."""
    if text is None or text.strip() == "all":
        return None
    names = [p.strip() for p in text.split(",")]
    if not all(names):
        raise ConfigError(f"--cameras: expected names separated by commas, got {text!r}")
    return names


def _label_one(run: _Run, out: Path, lg: Log) -> int:
    """A one-camera log: OUT as it always was."""
    _check_out(out)
    result = run.label(lg)
    check = ego_footprint_check(lg, run.config, result.frames)
    q, g = _write_out(out, lg, result, run.overlays, run.truth_config, run.progress)
    _print_summary(result, q)
    if run.config.footprint.past_horizon_s > 0:
        print(_stats_line(camera_label_stats(lg, result)))
    if g is not None:
        print(_geometric_line(g))
    _warn(check)
    return 0


def _label_rig(run: _Run, out: Path, rig: Rig) -> int:
    """Every chosen camera of a rig: OUT/<camera>/ each, and OUT/cameras.json."""
    _check_out(out, _rig_output_names(rig))
    tmp = _temp_out(out)
    try:
        report: dict[str, object] = {"config": run.config.to_dict(), "cameras": {}}
        printed = []
        for lg in rig:
            result = run.label(lg)
            q, g = _write_camera(
                tmp / lg.camera_name, lg, result, run.overlays, run.truth_config, run.progress
            )
            stats = camera_label_stats(lg, result)
            check = ego_footprint_check(lg, run.config, result.frames)
            stats["ego_check"] = ego_check_plain(check)
            report["cameras"][lg.camera_name] = stats  # type: ignore[index]
            printed.append((lg.camera_name, result, q, g, stats, check))
        atomic_write_text(tmp / RIG_SUMMARY, json.dumps(report, indent=2))
        _check_out(out, _rig_output_names(rig))
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for name, result, q, g, stats, check in printed:
        print(f"camera {name}:")
        _print_summary(result, q)
        print(_stats_line(stats))
        if g is not None:
            print(_geometric_line(g))
        _warn(check)
    return 0


def _rig_output_names(rig: Rig) -> frozenset[str]:
    """Names a rig's --out may hold: every camera's folder (of the whole log, so that
    labelling fewer cameras may replace a full run) and the summary."""
    return frozenset(rig.meta.camera_names) | {RIG_SUMMARY}


def _stats_line(s: dict[str, object]) -> str:
    """The summary's line of a camera's future / past footprint statistics."""

    def pct(x: object) -> str:
        return "-" if x is None else f"{float(x):.0%}"  # type: ignore[arg-type]

    line = (
        f"  footprint: frames with future positives {pct(s['frames_with_future'])}, "
        f"with past positives {pct(s['frames_with_past'])}; pixels per frame "
        f"future {s['future_pixels_per_frame']} past {s['past_pixels_per_frame']}"
    )
    if s["future_precision"] is not None or s["past_precision"] is not None:
        line += f"; precision future {s['future_precision']} past {s['past_precision']}"
    return line


def _warn(check: EgoFootprintCheck) -> None:
    warning = ego_mask_warning(check)
    if warning is not None:
        print(f"warning: {warning}")


def _write_out(
    out: Path,
    lg: Log,
    result: LabelSet,
    overlays: int,
    truth_config: GeometricTruthConfig | None = None,
    progress: bool = False,
) -> tuple[dict[str, object] | None, dict[str, object] | None]:
    """Write --out as one unit (a hidden folder beside it, then renamed); returns the
    label quality when the log has ground-truth labels, and geometric.json's content
    when ``truth_config`` is given."""
    tmp = _temp_out(out)
    try:
        q, g = _write_camera(tmp, lg, result, overlays, truth_config, progress)
        _check_out(out)  # still ours to replace (nothing was put there meanwhile)
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return q, g


def _write_camera(
    tmp: Path,
    lg: Log,
    result: LabelSet,
    overlays: int,
    truth_config: GeometricTruthConfig | None,
    progress: bool,
) -> tuple[dict[str, object] | None, dict[str, object] | None]:
    """One camera's output files into the folder ``tmp`` (see :func:`_write_out`)."""
    config = result.config
    atomic_write_text(tmp / "config.yaml", yaml.safe_dump(config.to_dict(), sort_keys=False))
    summary = result.summary()
    summary["skipped_frames"] = {
        str(i): {"reason": s.reason, "detail": s.detail} for i, s in sorted(result.skipped.items())
    }
    atomic_write_text(tmp / "summary.json", json.dumps(summary, indent=2))
    shown = write_overlays(lg, result, tmp / "overlays", overlays)
    q = label_quality(lg, result) if lg.has_labels and len(result) else None
    if q is not None:
        atomic_write_text(tmp / "label_quality.json", json.dumps(q, indent=2))
    g = None
    if truth_config is not None:
        pictures = {int(p.stem) for p in shown}  # the overlays' frames
        g = geometric_report(lg, result.frames, truth_config, tmp / "geometric", pictures, progress)
        atomic_write_text(tmp / "geometric.json", json.dumps(g, indent=2))
    return q, g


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


# -- geometric truth ---------------------------------------------------------------

#: Why a frame has no geometric truth, as geometric.json counts them.
TRUTH_MISSING = ("no_pose", "no_depth", "depth_shape")
#: geometric.json's names of the truth's classes, in the order of its counts.
TRUTH_CLASSES = (("ground", GROUND), ("obstacle", OBSTACLE), ("ignored", IGNORED))
NO_DEPTH = (
    "geometric truth needs depth or LiDAR (import the log with its depth images or LiDAR clouds)"
)
# GeometricTruthConfig.validate names its fields; the user typed flags.
_FLAG_NAMES = {
    "geometric.ground_tol": "--ground-tol",
    "geometric.obstacle_height": "--obstacle-height",
    "than ground_tol": "than --ground-tol",
}


def _truth_config(
    geometric: bool, ground_tol: float, obstacle_height: float
) -> GeometricTruthConfig | None:
    """The geometric truth's thresholds from the flags, checked before any work; None
    without --geometric.

    Raises:
        ConfigError: a threshold is invalid (one line naming its flag), or one is set
            without --geometric (it would be silently unused).
    """
    config = replace(GeometricTruthConfig(), ground_tol=ground_tol, obstacle_height=obstacle_height)
    try:
        config.validate()
    except ConfigError as e:
        message = str(e)
        for key, flag in _FLAG_NAMES.items():
            message = message.replace(key, flag)
        raise ConfigError(message) from None
    if geometric:
        return config
    if config != GeometricTruthConfig():
        raise ConfigError(
            "--ground-tol and --obstacle-height are thresholds of the geometric truth; "
            "add --geometric to derive it"
        )
    return None


def geometric_report(
    lg: Log,
    frames: list[int],
    config: GeometricTruthConfig,
    folder: Path,
    pictures: set[int],
    progress: bool = False,
) -> dict[str, object]:
    """geometric.json: the geometric truth of frame positions ``frames``, its shares of
    each frame's pixels off the ego mask, the totals and, when the log has ground-truth
    labels, the agreement with them (pixel counts summed over frames); writes
    ``folder/NNNNNN.png`` (image | truth) for the frames of ``pictures`` that have one.
    A frame without truth (no pose, no depth) is counted and described, never fatal."""
    keep = ~lg.ego_mask
    total = np.zeros(len(TRUTH_CLASSES), np.int64)
    agreement = TruthAgreement(0, 0, 0, 0, 0, 0) if lg.has_labels else None
    per_frame: dict[str, object] = {}
    missing = dict.fromkeys(TRUTH_MISSING, 0)
    drawn = []
    bar = progress_bar(frames, desc=f"geometric {lg.root.name}", unit="frame", enabled=progress)
    for i in bar:
        truth = _frame_truth(lg, i, config)
        if isinstance(truth, dict):
            missing[truth["reason"]] += 1
            per_frame[str(i)] = truth
            continue
        counts = _class_counts(truth.label, keep)
        total += counts
        entry: dict[str, object] = {"pixels": int(counts.sum()), **_shares(counts)}
        if agreement is not None:
            a = _frame_agreement(lg, i, truth.label)
            agreement += a
            entry["agreement"] = _ratio(a.agreement)
        if i in pictures:
            g, o, x = (counts / max(int(counts.sum()), 1)).tolist()
            panels = geometric_truth_panels(lg.load_image(i), truth.label, (g, o, x))
            atomic_write_bytes(folder / f"{i:06d}.png", encode_png(panels))
            drawn.append(i)
        per_frame[str(i)] = entry
    with_truth = len(frames) - sum(missing.values())
    return {
        "config": to_plain(config),
        "frames": len(frames),
        "frames_with_truth": with_truth,
        "frames_without_truth": missing,
        "note": NO_DEPTH if frames and missing["no_depth"] == len(frames) else None,
        "pixels": {name: int(c) for (name, _), c in zip(TRUTH_CLASSES, total, strict=True)},
        "shares": _shares(total),
        "agreement": None if agreement is None else _agreement_plain(agreement),
        "pictures": drawn,
        "per_frame": per_frame,
    }


def _frame_truth(lg: Log, i: int, config: GeometricTruthConfig) -> GeometricTruth | dict[str, str]:
    """Frame position ``i``'s geometric truth, or why it has none (reason, detail)."""
    if not has_depth(lg.load_depth(i)):
        return {"reason": "no_depth", "detail": "the depth map knows under 1 % of the pixels"}
    try:
        return frame_geometric_truth(lg, i, config)
    except HorizonError as e:
        return {"reason": "no_pose", "detail": str(e)}
    except DepthShapeError as e:
        return {"reason": "depth_shape", "detail": str(e)}


def _class_counts(label: NDArray[np.uint8], keep: NDArray[np.bool_]) -> NDArray[np.int64]:
    """(3,) ground, obstacle and ignored pixels of the (H, W) truth among (H, W) ``keep``."""
    kept = label[keep]
    return np.array([np.count_nonzero(kept == v) for _, v in TRUTH_CLASSES], np.int64)


def _frame_agreement(lg: Log, i: int, label: NDArray[np.uint8]) -> TruthAgreement:
    """The truth against frame ``i``'s label image; the vehicle's own pixels (ego mask)
    are judged by neither, as in label_quality.json."""
    trav = np.array(lg.meta.ontology.traversability(lg.load_label(i)), copy=True)
    trav[lg.ego_mask] = -1
    return truth_agreement(label, trav)


def _ratio(x: float) -> float | None:
    return round(x, 4) if np.isfinite(x) else None


def _shares(counts: NDArray[np.int64]) -> dict[str, float | None]:
    n = int(counts.sum())
    return {
        name: round(int(c) / n, 4) if n else None
        for (name, _), c in zip(TRUTH_CLASSES, counts, strict=True)
    }


def _agreement_plain(a: TruthAgreement) -> dict[str, object]:
    return {
        "agreement": _ratio(a.agreement),
        "ground_precision": _ratio(a.ground_precision),
        "obstacle_precision": _ratio(a.obstacle_precision),
        "ignored_share": _ratio(a.ignored_share),
        "pixels": {f.name: getattr(a, f.name) for f in fields(a)},
    }


def _geometric_line(g: dict[str, object]) -> str:
    """The summary's line about geometric.json ``g``."""
    n, used = g["frames"], g["frames_with_truth"]
    missing = {k: v for k, v in g["frames_without_truth"].items() if v}  # type: ignore[attr-defined]
    why = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in missing.items())
    if not used:
        if g["note"]:
            return f"  geometric truth: none, no frame has depth; {g['note']}"
        return f"  geometric truth: none of the {n} frames has one ({why})"
    sh = g["shares"]
    line = (
        f"  geometric truth: {used} of {n} frames{f' ({why})' if why else ''}: "
        f"ground {sh['ground']} obstacle {sh['obstacle']} ignored {sh['ignored']}"  # type: ignore[index]
    )
    a = g["agreement"]
    if a is not None:
        line += (
            f"; against the labels: agreement {a['agreement']}, "  # type: ignore[index]
            f"ground precision {a['ground_precision']}, "  # type: ignore[index]
            f"obstacle precision {a['obstacle_precision']}, "  # type: ignore[index]
            f"ignored {a['ignored_share']} of the labelled pixels"  # type: ignore[index]
        )
    return line


def _check_out(out: Path, allowed: frozenset[str] = OUTPUT_NAMES) -> None:
    """Refuse an --out that is a file, or a folder with anything but a previous output
    (names in ``allowed``; it is replaced as a whole)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is a file, not a folder")
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir() if p.name not in allowed)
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
