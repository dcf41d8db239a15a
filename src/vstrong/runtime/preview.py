"""A picture of a replay: camera, cost image and fused costmap at a few moments of a drive.

The sheet keeps a bounded, evenly spaced selection of processed frames while the drive
is streamed (its length need not be known in advance): every ``stride``-th output is
kept, and when more than ``2 * max_rows`` are held the stride doubles and every other
kept row is dropped, so memory stays bounded and the kept rows stay evenly spread; the
drawing picks ``max_rows`` of them, spread from the first to the last.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.runtime.types import RuntimeOutput

UNKNOWN_GREY = (110, 110, 110)


def cost_rgb(cost: NDArray[np.floating]) -> NDArray[np.uint8]:
    """(H, W) cost in [0, 1] -> (H, W, 3) RGB: green (0, drivable) through yellow (0.5)
    to red (1); NaN grey."""
    c = np.asarray(cost, dtype=np.float32)
    finite = np.isfinite(c)
    v = np.clip(np.where(finite, c, 0.0), 0.0, 1.0)
    rgb = np.empty((*c.shape, 3), np.uint8)
    rgb[..., 0] = (40 + 190 * np.minimum(2 * v, 1)).astype(np.uint8)
    rgb[..., 1] = (40 + 170 * np.minimum(2 * (1 - v), 1)).astype(np.uint8)
    rgb[..., 2] = 40
    rgb[~finite] = UNKNOWN_GREY
    return rgb


@dataclass(frozen=True)
class _Row:
    stamp: float
    image: NDArray[np.uint8]  # (H, W, 3) RGB
    output: RuntimeOutput


class PreviewSheet:
    """Evenly spaced moments of a stream, drawn as rows of camera | cost | costmap.

    Args:
        max_rows: rows kept (and drawn) at most.
        row_height: pixel height of each drawn row.
    """

    def __init__(self, max_rows: int = 4, row_height: int = 240) -> None:
        if max_rows < 1 or row_height < 16:
            raise ValueError("max_rows must be >= 1 and row_height >= 16")
        self.max_rows = max_rows
        self.row_height = row_height
        self.stride = 1
        self._seen = 0
        self._rows: list[_Row] = []

    def add(self, image: NDArray[np.uint8], output: RuntimeOutput) -> None:
        """Offer one processed frame: its (H, W, 3) RGB input image and the output."""
        keep = self._seen % self.stride == 0
        self._seen += 1
        if not keep:
            return
        self._rows.append(_Row(output.stamp, np.asarray(image, np.uint8).copy(), output))
        if len(self._rows) > 2 * self.max_rows:
            self._rows = self._rows[::2]
            self.stride *= 2

    @property
    def kept(self) -> list[float]:
        """Stamps of the rows held in memory (at most ``2 * max_rows``)."""
        return [r.stamp for r in self._rows]

    @property
    def stamps(self) -> list[float]:
        """Stamps of the rows :meth:`render` draws: ``max_rows`` (or fewer) of the kept
        ones, first and last included."""
        n = len(self._rows)
        pick = np.unique(np.linspace(0, n - 1, min(n, self.max_rows)).round().astype(int))
        return [self._rows[i].stamp for i in pick] if n else []

    def render(self) -> NDArray[np.uint8] | None:
        """(rows * row_height, W, 3) RGB sheet, or None when nothing was added."""
        if not self._rows:
            return None
        chosen = set(self.stamps)
        rows = [r for r in self._rows if r.stamp in chosen]
        return np.concatenate([self._draw(r) for r in rows], axis=0)

    def _draw(self, row: _Row) -> NDArray[np.uint8]:
        h = self.row_height
        img = _fit(row.image, h)
        cost = _fit(_blend(row.image, row.output.cost_image), h)
        grid = _costmap_rgb(row.output, h)
        tiles = [img, cost, grid]
        labels = [f"t = {row.stamp:.1f} s", "cost (green 0 .. red 1, grey unknown)", "costmap"]
        for tile, text in zip(tiles, labels, strict=True):
            cv2.putText(tile, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        gap = np.full((h, 4, 3), 255, np.uint8)
        return np.concatenate([tiles[0], gap, tiles[1], gap, tiles[2]], axis=1)


def _fit(rgb: NDArray[np.uint8], height: int) -> NDArray[np.uint8]:
    """Resize to ``height`` keeping the aspect ratio."""
    h, w = rgb.shape[:2]
    width = max(1, round(w * height / h))
    return np.ascontiguousarray(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA))


def _blend(image: NDArray[np.uint8], cost: NDArray[np.floating]) -> NDArray[np.uint8]:
    """The cost colours over a dimmed camera image (unknown pixels keep the image)."""
    c = np.asarray(cost)
    if c.shape != image.shape[:2]:
        c = cv2.resize(c.astype(np.float32), image.shape[1::-1], interpolation=cv2.INTER_NEAREST)
    out = (0.3 * image + 0.7 * cost_rgb(c)).astype(np.uint8)
    unknown = ~np.isfinite(c)
    out[unknown] = image[unknown]
    return out


def _costmap_rgb(out: RuntimeOutput, size: int) -> NDArray[np.uint8]:
    """The fused grid drawn ``size`` x ``size`` pixels, +y up, with the robot's position
    and heading (a blue arrow)."""
    rgb = cost_rgb(out.cost)[::-1]  # row 0 is the origin row (lowest y): flip for display
    rgb = np.ascontiguousarray(cv2.resize(rgb, (size, size), interpolation=cv2.INTER_NEAREST))
    sx, sy = size / out.width, size / out.height
    x, y = out.T_odom_base[0, 3], out.T_odom_base[1, 3]
    col = (x - out.origin_xy[0]) / out.resolution * sx
    row = size - (y - out.origin_xy[1]) / out.resolution * sy
    heading = np.arctan2(out.T_odom_base[1, 0], out.T_odom_base[0, 0])
    length = 0.06 * size
    p0 = (round(col), round(row))
    p1 = (round(col + length * np.cos(heading)), round(row - length * np.sin(heading)))
    cv2.arrowedLine(rgb, p0, p1, (40, 90, 255), 2, tipLength=0.4)
    return rgb
