"""The self-contained HTML report of an evaluation (images embedded as base64 PNG)."""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Any

import numpy as np

from vstrong.evaluation.pictures import (
    colorize,
    curves_png,
    png_bytes,
    traversability_rgb,
)
from vstrong.geometry import GridSpec
from vstrong.utils.atomic import atomic_write_text

CSS = """
body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1400px}
h1{font-size:22px} h2{font-size:18px;margin-top:28px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:8px 0}
td,th{border:1px solid #ccc;padding:4px 10px;text-align:right}
th{background:#f4f4f4} .grid{display:grid;grid-template-columns:repeat(4,1fr);gap:6px}
.grid img,.bev img{width:100%;image-rendering:pixelated}
.cap{font-size:12px;color:#555;text-align:center}
.bev{display:grid;grid-template-columns:repeat(4,1fr);gap:8px}
"""


def _img(data: bytes, alt: str) -> str:
    b64 = base64.b64encode(data).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4f}"
    return html.escape(str(v))


#: Headline metrics, in the order of the report's first table.
METRIC_KEYS = (
    "auroc",
    "ap",
    "f1",
    "precision",
    "recall",
    "fpr",
    "fnr",
    "threshold",
    "collision_rate",
    "success_rate",
    "path_length_ratio",
)
#: What the metrics were computed over, in the order of the second table.
COUNT_KEYS = (
    "n_pixels",
    "n_positive",
    "n_negative",
    "frames_evaluated",
    "planning_runs",
    "planning_successes",
    "planning_collisions",
)


def _table(metrics: dict[str, Any], keys: tuple[str, ...]) -> str:
    """One header row of ``keys`` over one row of their values."""
    return (
        "<table><tr>"
        + "".join(f"<th>{k}</th>" for k in keys)
        + "</tr><tr>"
        + "".join(f"<td>{_fmt(metrics.get(k))}</td>" for k in keys)
        + "</tr></table>"
    )


def _frame_cells(frames: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]) -> list[str]:
    """Per frame: RGB, ground truth, predicted cost and error pictures with captions."""
    cells = []
    for i, image, trav, cost in frames:
        gt_cost = np.where(trav == 1, 0.0, np.where(trav == 0, 1.0, np.nan))
        err = np.abs(cost - gt_cost)
        for name, pic in (
            ("RGB", image),
            ("ground truth", traversability_rgb(trav)),
            ("predicted cost", colorize(cost)),
            ("error", colorize(err, cmap=2)),
        ):
            cells.append(
                f"<div>{_img(png_bytes(pic), f'frame {i} {name}')}"
                f"<div class='cap'>frame {i}: {name}</div></div>"
            )
    return cells


def _bev_section(runs: list[Any], grid: GridSpec) -> list[str]:
    """The BEV costmap and plan picture of every planning run."""
    parts = [
        "<h2>BEV costmaps and plans</h2><p>Predicted costmap in the vehicle frame "
        "(x forward), ground-truth lethal cells outlined white, expert path blue, "
        "MPPI path red, goal star.</p><div class='bev'>"
    ]
    for r in runs:
        pic = r.picture(grid, title=f"frame {r.frame}: {r.verdict}")
        parts.append("<div>" + _img(pic, f"BEV frame {r.frame}") + "</div>")
    parts.append("</div>")
    return parts


def write_report(
    path: Path,
    metrics: dict[str, Any],
    pixel: Any,
    frames: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]],
    runs: list[Any],
    log: Any,
    grid: GridSpec | None = None,
) -> None:
    """Write report.html: headline table, ROC / PR curves, a frame grid, BEV plans."""
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>vstrong report: "
        f"{html.escape(log.root.name)}</title><style>{CSS}</style></head><body>",
        f"<h1>vstrong evaluation — {html.escape(log.root.name)}</h1>",
        f"<p>checkpoint <code>{html.escape(str(metrics.get('checkpoint')))}</code>, "
        f"log <code>{html.escape(str(log.root))}</code>. Traversable is the positive class; "
        "scores rank by s = F·z; collision rate = collisions / successful runs.</p>",
        "<h2>Metrics</h2>" + _table(metrics, METRIC_KEYS),
        _table(metrics, COUNT_KEYS),
        "<h2>ROC and precision-recall</h2>",
        _img(
            curves_png(
                pixel.roc_fpr,
                pixel.roc_tpr,
                pixel.pr_recall,
                pixel.pr_precision,
                pixel.auroc,
                pixel.ap,
            ),
            "ROC and PR curves",
        ),
        "<h2>Frames</h2><p>RGB · ground-truth traversability (green traversable, red not, "
        "grey ignored) · predicted cost (blue low, red high) · error (|cost − GT cost|, "
        "ignored pixels black)</p><div class='grid'>",
        *_frame_cells(frames),
        "</div>",
    ]
    if runs and grid is not None:
        parts += _bev_section(runs, grid)
    parts.append("</body></html>")
    atomic_write_text(path, "\n".join(parts))
