"""``vstrong logs ...``: driving-log utilities."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro
from numpy.typing import NDArray

from vstrong.logs import validate
from vstrong.utils.errors import ConfigError


def check(
    log: Annotated[Path, tyro.conf.Positional],
    deep: bool = False,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
) -> int:
    """Validate a driving log folder and print a summary.

    Runs the same checks as opening the log (log.yaml fields and format version, frame
    and pose tables, timestamps, poses, file existence and image sizes). Exits 1 and
    names the file and line of the first problem (on stderr) when the log is bad.

    Args:
        log: the log folder (holding log.yaml).
        deep: also decode every image, depth map and label, and check label ids against
            the ontology (slower: reads every file).
        json_output: print the report as JSON.
    """
    report = validate(log, deep=deep)
    if json_output:
        print(
            json.dumps(
                {
                    "path": str(report.path),
                    "ok": report.ok,
                    "error": None if report.error is None else str(report.error),
                    "warnings": report.warnings,
                    "summary": report.summary,
                },
                indent=2,
            )
        )
        return 0 if report.ok else 1
    if report.error is not None:
        print(f"FAIL {log}")
        # The dispatcher prints it as the one stderr line every command gives for bad
        # input, so scripts see the reason on stderr and the verdict on stdout.
        raise report.error
    print(f"OK   {log}")
    for key, value in report.summary.items():
        print(f"  {key + ' ':<15}{value}")  # a space after a long key
    for w in report.warnings:
        print(f"  warning: {w}")
    return 0


def ego_mask(
    log: Annotated[Path, tyro.conf.Positional],
    polygons: Path | None = None,
    png: str | None = None,
    from_drive: bool = False,
    cameras: str | None = None,
    drive_frames: int = 40,
    threshold: float = 6.0,
    dry_run: bool = False,
    overlays: Path | None = None,
    past_horizon_s: float = 0.0,
) -> int:
    """Give a log's cameras ego masks (the robot's own body) and draw them over the images.

    The masks come from a polygon file (data/ego_masks/*.yaml, drawn on the recorded or
    the log's images; see docs/import-folder.md), PNGs, or the log's own drive: pixels that
    stay the same while the scene moves past are the robot's body. The log is written
    again atomically (hard links for the frames); cameras the source has no mask for keep
    theirs. Prints each camera's masked share and, with --overlays, where the projected
    footprint falls (on the mask or off it).

    Args:
        log: the log folder (one camera or a rig).
        polygons: polygon YAML, per camera (source or log pixel coordinates).
        png: PNG per camera, {name} standing for the camera name (non-zero: robot).
        from_drive: find the static pixels of the log's drive (needs a moving robot).
        cameras: only these cameras (comma-separated; default: every camera).
        drive_frames: frames spread over the log that --from-drive compares.
        threshold: --from-drive: grey-level standard deviation below which a pixel is static.
        dry_run: print the shares and draw the overlays without writing the log.
        overlays: folder for PNGs of each camera's first frame with the mask and footprint.
        past_horizon_s: overlays also show the track driven this many seconds before.
    """
    from vstrong.logs.egomask import StaticMaskConfig, apply_ego_masks, ego_masks
    from vstrong.logs.rig import parse_camera_list

    given = sum([polygons is not None, png is not None, from_drive])
    if given > 1:
        raise ConfigError("give one of --polygons, --png and --from-drive")
    if not given and overlays is None:
        raise ConfigError(
            "give --polygons, --png or --from-drive (or --overlays to draw the log's masks)"
        )
    names = parse_camera_list(cameras)
    masks = ego_masks(
        log,
        names,
        polygons=polygons,
        png=png,
        drive=StaticMaskConfig(threshold=threshold) if from_drive else None,
        drive_frames=drive_frames,
    )
    for name, m in masks.items():
        print(f"  {name:<12} ego mask {m.mean():6.1%} of the image")
    if masks and not dry_run:
        apply_ego_masks(log, masks)
        print(f"OK   {log}: ego masks of {', '.join(masks)} written")
    if overlays is not None:
        for line in _write_overlays(log, names, overlays, masks, past_horizon_s):
            print(line)
    return 0


def footprint_caveat(source: Mapping[str, Any]) -> str | None:
    """What a projected footprint of a log rests on, in words (None: nothing assumed)."""
    held = source.get("held_first_pose")
    if isinstance(held, Mapping):
        return (
            f"poses start {float(held.get('seconds', 0)):.1f} s after the image: the footprint "
            f"assumes the robot stood at the first pose until then (the poses show it still for "
            f"{held.get('still_after_s')} s after it)"
        )
    if source.get("trajectory") == "none":
        return "no trajectory: stand-in poses, no footprint"
    return None


def _overlay(
    rgb: NDArray[np.uint8], ego: NDArray[np.bool_], fp: NDArray[np.bool_], lines: list[str]
) -> NDArray[np.uint8]:
    """The image with the ego mask (magenta), the footprint off it (green) and on it (red),
    and ``lines`` of text above, at most 800 pixels on its longer side."""
    import cv2

    out = rgb.astype(np.float32)
    for m, colour, a in ((ego, (255, 0, 255), 0.45), (fp & ~ego, (0, 255, 0), 0.55)):
        out[m] = (1 - a) * out[m] + a * np.array(colour, np.float32)
    out[fp & ego] = (255, 0, 0)
    img = out.astype(np.uint8)
    s = 800 / max(img.shape[:2])
    img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), cv2.INTER_AREA)
    bar = np.zeros((18 * len(lines) + 6, img.shape[1], 3), np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(bar, text, (4, 16 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1)
    return np.concatenate([bar, img])


def _write_overlays(
    log: Path,
    names: tuple[str, ...] | None,
    folder: Path,
    masks: Mapping[str, NDArray[np.bool_]],
    past_horizon_s: float,
) -> list[str]:
    """``<folder>/<camera>.png`` of each camera's first frame; one line each."""
    import textwrap

    from vstrong.labels.config import FootprintConfig, LabelConfig
    from vstrong.labels.errors import HorizonError, LabelError, SkipFrame
    from vstrong.labels.frame import frame_footprints
    from vstrong.logs.imageio import encode_png
    from vstrong.logs.rig import Rig
    from vstrong.utils.atomic import atomic_write_bytes

    folder.mkdir(parents=True, exist_ok=True)
    config = LabelConfig(footprint=FootprintConfig(past_horizon_s=past_horizon_s))
    lines = []
    for lg in Rig.open(log, names):
        name = lg.camera_name
        ego = masks.get(name, lg.ego_mask)
        try:
            fps = frame_footprints(lg, 0, config, apply_ego_mask=False)
            fp = fps.future.traj_mask | (fps.past.traj_mask if fps.past is not None else False)
        except (SkipFrame, HorizonError, LabelError):
            fp = np.zeros_like(ego)
        on = int((fp & ego).sum())
        caveat = footprint_caveat(lg.meta.source)
        head = (
            f"{lg.meta.name} {name}: ego mask {ego.mean():.1%}; footprint {int(fp.sum())} px, "
            f"{on} on the mask"
        )
        text = [head, *textwrap.wrap(f"caveat: {caveat}", 100)] if caveat else [head]
        path = folder / f"{name}.png"
        atomic_write_bytes(path, encode_png(_overlay(lg.load_image(0), ego, fp, text)))
        lines.append(f"  {name:<12} {head.split(': ', 1)[1]} -> {path}")
        if caveat:
            lines.append(f"  {'':<12} caveat: {caveat}")
    return lines
