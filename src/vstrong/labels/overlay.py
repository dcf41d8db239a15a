"""Fig. 2-style overlay pictures of a frame's labels."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.labels.cache import LabelSet
from vstrong.labels.footprint import OCCLUDED, VISIBLE
from vstrong.labels.frame import FrameLabels
from vstrong.labels.geometric import GROUND, IGNORED, OBSTACLE
from vstrong.logs import Log
from vstrong.logs.imageio import encode_png
from vstrong.utils.atomic import atomic_write_bytes

RGB = NDArray[np.uint8]
GREEN, RED, YELLOW = (40, 220, 40), (230, 30, 30), (255, 230, 0)
BLUE, MAGENTA, CYAN = (40, 120, 255), (230, 0, 230), (0, 230, 230)


def _tint(image: RGB, mask: NDArray[np.bool_], color: tuple[int, int, int], alpha: float) -> RGB:
    out = image.astype(np.float32)
    out[mask] = (1 - alpha) * out[mask] + alpha * np.asarray(color, np.float32)
    return out.astype(np.uint8)


def _dots(image: RGB, uv: NDArray[np.floating], color: tuple[int, int, int], r: int = 1) -> RGB:
    """Squares of side 2r+1 at each point (vectorised; no per-point drawing calls)."""
    if len(uv) == 0:
        return image
    h, w = image.shape[:2]
    c = np.rint(uv[:, 0]).astype(int)
    rr = np.rint(uv[:, 1]).astype(int)
    d = np.arange(-r, r + 1)
    R = np.clip(rr[:, None, None] + d[None, :, None], 0, h - 1)
    C = np.clip(c[:, None, None] + d[None, None, :], 0, w - 1)
    image[R, C] = color
    return image


def _trace(
    image: RGB, uv: NDArray[np.floating], keep: NDArray[np.bool_], color: tuple[int, int, int]
) -> RGB:
    ok = keep[:-1] & keep[1:]
    a, b = uv[:-1][ok], uv[1:][ok]
    lines = np.stack([a, b], axis=1).round().astype(np.int32)
    cv2.polylines(image, list(lines), False, color, 1, cv2.LINE_AA)
    return image


def _traces(
    image: RGB,
    uv: NDArray[np.floating],
    state: NDArray[np.uint8],
    colour: tuple[int, int, int],
    r: int,
) -> None:
    """Draw (2, T, 2) traces in place: red before occlusion filtering, ``colour`` after,
    red dots on the occluded points."""
    for s in range(state.shape[0]):
        st, pts = state[s], uv[s]
        _trace(image, pts, (st == VISIBLE) | (st == OCCLUDED), RED)
        _trace(image, pts, st == VISIBLE, colour)
        _dots(image, pts[st == OCCLUDED], RED, r)


def overlay_panels(image: RGB, labels: FrameLabels) -> RGB:
    """Three panels side by side, as in the paper's Fig. 2:

    (a) the projected traces before occlusion filtering (red: occluded points) and after
        (yellow; the past track's cyan); (b) the trajectory mask (green; where only the
        past track covers it, cyan) with its positive (green) and negative (red) samples;
        (c) the selected mask (blue) with its samples (or the image with the reason
        there is none).

    Args:
        image: (H, W, 3) uint8 RGB.
        labels: the frame's labels.

    Returns:
        (H, 3W, 3) uint8 RGB.
    """
    r = 0 if image.shape[1] < 240 else 1  # dot half-size: small images would drown in dots
    a = image.copy()
    _traces(a, labels.trace_uv, labels.trace_state, YELLOW, r)
    _traces(a, labels.past_trace_uv, labels.past_trace_state, CYAN, r)
    b = _tint(image, labels.traj_mask, GREEN, 0.45)
    if labels.past_mask is not None:
        only_past = labels.past_mask & ~labels.future_footprint
        b[only_past] = _tint(image, only_past, CYAN, 0.45)[only_past]
    _dots(b, labels.traj_neg, RED, r)
    _dots(b, labels.traj_pos, GREEN, r)
    if labels.mask is not None:
        c = _tint(image, labels.mask, BLUE, 0.45)
        _dots(c, labels.mask_neg, RED, r)
        _dots(c, labels.mask_pos, MAGENTA, r)
        caption = f"mask score {labels.mask_score:.2f}"
    else:
        c = (image * 0.5).astype(np.uint8)
        caption = f"no mask: {labels.mask_reason}"
    scale = max(0.25, min(0.6, image.shape[1] / 800))  # legible from 160 to 1920 px wide
    y = int(10 + 25 * scale)
    for panel, text in (
        (a, "traces (red: occluded)"),
        (b, "trajectory mask + samples"),
        (c, caption),
    ):
        cv2.putText(panel, text, (4, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 2)
        cv2.putText(panel, text, (4, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1)
    return np.concatenate([a, b, c], axis=1)


def write_overlays(log: Log, result: LabelSet, folder: Path, count: int) -> list[Path]:
    """Write ``count`` overlay pictures (evenly spread over the labelled frames) as PNGs
    named by frame position into ``folder``; returns their paths."""
    if count <= 0 or not result.labelled:
        return []
    pick = np.unique(np.linspace(0, len(result.labelled) - 1, count).round().astype(int))
    written = []
    for k in pick:
        i = result.labelled[int(k)]
        fl = result.get(i)
        if fl is None:
            continue
        path = folder / f"{i:06d}.png"
        atomic_write_bytes(path, encode_png(overlay_panels(log.load_image(i), fl)))
        written.append(path)
    return written


#: Colours of the geometric truth overlay: ground, obstacle, ignored.
TRUTH_COLOURS = {GROUND: GREEN, OBSTACLE: RED, IGNORED: (128, 128, 128)}
#: Tint strength per class: ignored is greyed more, so what the truth judges stands out.
TRUTH_ALPHA = {GROUND: 0.45, OBSTACLE: 0.45, IGNORED: 0.6}
TRUTH_NAMES = {GROUND: "ground", OBSTACLE: "obstacle", IGNORED: "ignored"}


def geometric_truth_panels(
    image: RGB, label: NDArray[np.uint8], shares: tuple[float, float, float] | None = None
) -> RGB:
    """The image beside its geometric truth (ground green, obstacle red, ignored grey,
    tinted over the image), with a legend strip below both.

    Args:
        image: (H, W, 3) uint8 RGB.
        label: (H, W) :data:`GROUND` / :data:`OBSTACLE` / :data:`IGNORED`.
        shares: ground, obstacle and ignored shares written into the legend (None: names
            only).

    Returns:
        (H + L, 2W, 3) uint8 RGB; L, the legend strip's height, grows with the text
        size (15 px up to 200 px wide, 24 px from 480 px).
    """
    if label.shape != image.shape[:2]:
        raise ValueError(f"label {label.shape} does not match the image {image.shape[:2]}")
    truth = image.copy()
    for value, colour in TRUTH_COLOURS.items():
        truth = _tint(truth, label == value, colour, TRUTH_ALPHA[value])
    scale = max(0.25, min(0.6, image.shape[1] / 800))  # as overlay_panels
    y = int(10 + 25 * scale)
    a = image.copy()
    for panel, text in ((a, "image"), (truth, "geometric truth")):
        cv2.putText(panel, text, (4, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 2)
        cv2.putText(panel, text, (4, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1)
    names = [TRUTH_NAMES[v] for v in TRUTH_COLOURS]
    if shares is not None:
        names = [f"{n} {s:.0%}" for n, s in zip(names, shares, strict=True)]
    legend = _legend(
        2 * image.shape[1], scale, list(zip(TRUTH_COLOURS.values(), names, strict=True))
    )
    return np.concatenate([np.concatenate([a, truth], axis=1), legend], axis=0)


def _legend(width: int, scale: float, items: list[tuple[tuple[int, int, int], str]]) -> RGB:
    """A white (L, width, 3) strip with a colour swatch and a name per item, in one row;
    the text is shrunk (to no less than 0.2) when the row would not fit."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    height = int(8 + 28 * scale)
    pad = 4

    def row_width(s: float) -> int:
        th = cv2.getTextSize("Hg", font, s, 1)[0][1]
        return sum(th + 3 + cv2.getTextSize(t, font, s, 1)[0][0] + 2 * pad for _, t in items)

    s = max(0.2, min(scale, scale * (width - pad) / max(row_width(scale), 1)))
    strip = np.full((height, width, 3), 255, np.uint8)
    side = cv2.getTextSize("Hg", font, s, 1)[0][1]
    x, top = pad, (height - side) // 2
    for colour, text in items:
        strip[top : top + side, x : x + side] = colour
        x += side + 3
        cv2.putText(strip, text, (x, top + side), font, s, (0, 0, 0), 1, cv2.LINE_AA)
        x += cv2.getTextSize(text, font, s, 1)[0][0] + 2 * pad
    return strip
