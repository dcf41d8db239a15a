"""The self-contained HTML report of an evaluation (images embedded as base64 PNG)."""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Any

import numpy as np

from vstrong.evaluation.metrics import CalibrationMetrics
from vstrong.evaluation.pictures import (
    colorize,
    curves_png,
    panels_rgb,
    png_bytes,
    reliability_png,
    traversability_rgb,
)
from vstrong.geometry import GridSpec
from vstrong.inference.files import uncertainty_overlay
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
.wide{display:grid;grid-template-columns:repeat(2,1fr);gap:6px} .wide img{width:100%}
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
    "ece",
    "lethal_recall",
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


#: What the geometric truth judged, after COUNT_KEYS (truth = "geometric").
GEOMETRIC_COUNT_KEYS = ("frames_with_truth", "truth_ignored_share")


#: The calibration figures of the report's calibration table: key -> what it means.
CALIBRATION_KEYS = {
    "lethal_probability": "cost at or above which a pixel counts as lethal",
    "ece": "expected calibration error: sum over the bins of (share of the pixels in the bin) × "
    "|mean cost − non-traversable fraction|",
    "lethal_recall": "share of non-traversable pixels with cost ≥ lethal probability",
    "false_lethal_rate": "share of traversable pixels with cost ≥ lethal probability",
    "traversable_cost_le_0p2": "share of traversable pixels with cost ≤ 0.2",
    "traversable_cost_ge_0p5": "share of traversable pixels with cost ≥ 0.5",
    "nontraversable_cost_ge_0p5": "share of non-traversable pixels with cost ≥ 0.5",
}


def _table(metrics: dict[str, Any], keys: tuple[str, ...]) -> str:
    """One header row of ``keys`` over one row of their values."""
    return (
        "<table><tr>"
        + "".join(f"<th>{k}</th>" for k in keys)
        + "</tr><tr>"
        + "".join(f"<td>{_fmt(metrics.get(k))}</td>" for k in keys)
        + "</tr></table>"
    )


def _frame_cells(frames: list[Any]) -> list[str]:
    """Per frame: RGB, ground truth, predicted cost, error and (for a model with one)
    uncertainty pictures with captions."""
    cells = []
    for i, image, trav, cost, unc in frames:
        gt_cost = np.where(trav == 1, 0.0, np.where(trav == 0, 1.0, np.nan))
        err = np.abs(cost - gt_cost)
        pics = [
            ("RGB", image),
            ("ground truth", traversability_rgb(trav)),
            ("predicted cost", colorize(cost)),
            ("error", colorize(err, cmap=2)),
        ]
        if unc is not None:
            pics.append(("uncertainty", uncertainty_overlay(image, unc)))
        for name, pic in pics:
            cells.append(
                f"<div>{_img(png_bytes(pic), f'frame {i} {name}')}"
                f"<div class='cap'>frame {i}: {name}</div></div>"
            )
    return cells


def _geometric_frame_cells(frames: list[Any]) -> list[str]:
    """Per frame one picture: image | geometric truth | predicted cost (| uncertainty),
    with a caption."""
    cells = []
    for i, image, trav, cost, unc in frames:
        panels = [image, traversability_rgb(trav), colorize(cost)]
        alt, what = "image, geometric truth, cost", "image · geometric truth · predicted cost"
        if unc is not None:
            panels.append(uncertainty_overlay(image, unc))
            alt, what = alt + ", uncertainty", what + " · uncertainty"
        pic = panels_rgb(panels, nearest=(False, True, False, False)[: len(panels)])
        cells.append(
            f"<div>{_img(png_bytes(pic), f'frame {i} {alt}')}"
            f"<div class='cap'>frame {i}: {what}</div></div>"
        )
    return cells


def _frames_section(metrics: dict[str, Any], frames: list[Any]) -> list[str]:
    """The frame grid: four pictures per frame against labels, one wide picture per
    frame against the geometric truth."""
    if metrics.get("truth") == "geometric":
        return [
            "<h2>Frames</h2><p>Image · geometric truth of the depth (green ground, red "
            "obstacle, grey ignored: the band between the thresholds, no depth, unknown "
            "ground) · predicted cost (blue low, red high)</p><div class='wide'>",
            *_geometric_frame_cells(frames),
            "</div>",
        ]
    return [
        "<h2>Frames</h2><p>RGB · ground-truth traversability (green traversable, red not, "
        "grey ignored) · predicted cost (blue low, red high) · error (|cost − GT cost|, "
        "ignored pixels black) · uncertainty, for a model with a feature memory (dark "
        "familiar, bright unfamiliar or doubtful)</p><div class='grid'>",
        *_frame_cells(frames),
        "</div>",
    ]


def _reference_table(metrics: dict[str, Any]) -> str:
    """The model's AUROC / AP beside the row reference's on the same pixels."""
    rows = (
        ("model", metrics.get("auroc"), metrics.get("ap")),
        (
            "row reference (lower in the image = more drivable)",
            metrics.get("row_reference_auroc"),
            metrics.get("row_reference_ap"),
        ),
    )
    body = "".join(
        f"<tr><td style='text-align:left'>{html.escape(name)}</td><td>{_fmt(a)}</td>"
        f"<td>{_fmt(b)}</td></tr>"
        for name, a, b in rows
    )
    return (
        "<h2>Against the row reference</h2><p>The trivial prior of a forward camera, "
        "scored on the same pixels: a model that does not beat it has learnt little "
        "more than where the ground usually is in the image.</p>"
        f"<table><tr><th>score</th><th>auroc</th><th>ap</th></tr>{body}</table>"
    )


CAMERA_COLUMNS = ("auroc", "ap", "f1", "ece", "lethal_recall", "row_reference_auroc")
"""The per-camera table of a rig's report, in ``metrics.json``'s names."""


def _camera_table(metrics: dict[str, Any]) -> str:
    """A rig's figures per camera (the headline table pools them), and the cameras left
    out of the scoring with why."""
    cams: dict[str, dict[str, Any]] = metrics["cameras"]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in ("camera", *CAMERA_COLUMNS, "frames"))
    body = "".join(
        f"<tr><td style='text-align:left'>{html.escape(name)}</td>"
        + "".join(f"<td>{_fmt(m.get(k))}</td>" for k in CAMERA_COLUMNS)
        + f"<td>{m.get('frames_evaluated')}</td></tr>"
        for name, m in cams.items()
    )
    skipped = metrics.get("cameras_skipped") or {}
    note = "".join(
        f"<p>camera {html.escape(c)} not scored: {html.escape(why)}</p>"
        for c, why in skipped.items()
    )
    planned = ", ".join(metrics.get("planning_cameras") or [])
    return (
        "<h2>Per camera</h2><p>The metrics above pool the cameras' pixels; the planner plans "
        f"on the fused costmap of {html.escape(planned)}.</p>"
        f"<table><tr>{head}</tr>{body}</table>{note}"
    )


def _truth_note(metrics: dict[str, Any]) -> str:
    """What the metrics are measured against, for the report's first paragraph."""
    if metrics.get("truth") != "geometric":
        return "Truth: the log's ground-truth labels. "
    g = metrics.get("geometric_truth") or {}
    skipped = metrics.get("frames_skipped") or {}
    why = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in skipped.items() if n)
    return (
        "Truth: the geometric truth of each frame's depth (no human labels): ground (at "
        f"most {_fmt(g.get('ground_tol'))} m above the local ground) is traversable, "
        f"obstacles ({_fmt(g.get('obstacle_height'))} m or more above it) are not; the "
        "band between, pixels without depth or ground and the ego mask are left out. "
        f"{metrics.get('frames_with_truth')} of {metrics.get('frames_evaluated')} frames "
        f"had truth{f' (skipped: {html.escape(why)})' if why else ''}. "
    )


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


def _calibration_section(metrics: dict[str, Any], cal: CalibrationMetrics) -> list[str]:
    """Reliability diagram, the calibration figures and the mean cost per class."""
    rows = "".join(
        f"<tr><th>{k}</th><td>{_fmt(metrics.get(k))}</td>"
        f"<td style='text-align:left'>{html.escape(meaning)}</td></tr>"
        for k, meaning in CALIBRATION_KEYS.items()
    )
    classes = "".join(
        f"<tr><td style='text-align:left'>{html.escape(cal.class_key(c))}</td><td>{c.id}</td>"
        f"<td style='text-align:left'>{c.ground_truth.replace('_', '-')}</td>"
        f"<td>{c.pixels}</td><td>{_fmt(c.mean_cost)}</td><td>{_fmt(c.lethal_share)}</td>"
        f"<td>{_fmt(c.low_share)}</td></tr>"
        for c in cal.classes
    )
    parts = [
        "<h2>Calibration</h2><p>The cost read as the probability that a pixel is not "
        f"traversable, over {len(cal.bin_count)} equal-width cost bins: a calibrated cost "
        "lies on the diagonal (of the pixels given cost 0.3, 30 % are non-traversable).</p>",
        _img(
            reliability_png(
                cal.bin_edges,
                cal.bin_mean_cost,
                cal.bin_nontraversable,
                cal.bin_count,
                cal.hist_traversable,
                cal.hist_nontraversable,
                cal.ece,
                cal.lethal_probability,
            ),
            "reliability diagram",
        ),
        f"<table><tr><th>figure</th><th>value</th><th>meaning</th></tr>{rows}</table>",
    ]
    if classes:
        parts.append(
            "<h2>Mean cost per class</h2><table><tr><th>class</th><th>id</th>"
            "<th>ground truth</th><th>pixels</th><th>mean cost</th>"
            f"<th>cost ≥ {cal.lethal_probability:g}</th><th>cost ≤ 0.2</th></tr>"
            f"{classes}</table>"
        )
    return parts


UNCERTAINTY_KEYS = (
    "uncertainty_error_auroc",
    "uncertainty_novel_auroc",
    "uncertainty_mean",
    "uncertainty_high_traversable_share",
    "novel_pixels",
)


def _uncertainty_section(metrics: dict[str, Any]) -> list[str]:
    """The uncertainty's table: how well it finds the cost's errors and novel objects."""
    novel = metrics.get("novel_classes")
    which = f"novel classes: {html.escape(', '.join(novel))}" if novel else "no novel classes known"
    return [
        "<h2>Uncertainty</h2><p>AUROC of the uncertainty for the pixels whose calibrated "
        "cost is on the wrong side of 0.5, and for novel-object pixels against every other "
        f"judged pixel ({which}); the share of traversable truth with uncertainty &ge; "
        "0.5.</p>",
        _table(metrics, UNCERTAINTY_KEYS),
    ]


def write_report(
    path: Path,
    metrics: dict[str, Any],
    pixel: Any,
    frames: list[Any],
    runs: list[Any],
    log: Any,
    grid: GridSpec | None = None,
    calibration: CalibrationMetrics | None = None,
) -> None:
    """Write report.html: headline table, the row reference beside the model (when
    metrics has it), ROC / PR curves, the calibration section (when ``calibration`` is
    given), a frame grid (``metrics["truth"]`` picks its layout), BEV plans or why the
    collision protocol was skipped."""
    counts = COUNT_KEYS + (GEOMETRIC_COUNT_KEYS if metrics.get("truth") == "geometric" else ())
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>vstrong report: "
        f"{html.escape(log.root.name)}</title><style>{CSS}</style></head><body>",
        f"<h1>vstrong evaluation — {html.escape(log.root.name)}</h1>",
        f"<p>checkpoint <code>{html.escape(str(metrics.get('checkpoint')))}</code>, "
        f"log <code>{html.escape(str(log.root))}</code>. {_truth_note(metrics)}"
        "Traversable is the positive class; "
        "scores rank by s = F·z; collision rate = collisions / successful runs.</p>",
        "<h2>Metrics</h2>" + _table(metrics, METRIC_KEYS),
        _table(metrics, counts),
        *([_reference_table(metrics)] if "row_reference_auroc" in metrics else []),
        *([_camera_table(metrics)] if metrics.get("cameras") else []),
        *(_uncertainty_section(metrics) if "uncertainty_error_auroc" in metrics else []),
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
        *(_calibration_section(metrics, calibration) if calibration is not None else []),
        *_frames_section(metrics, frames),
    ]
    if runs and grid is not None:
        parts += _bev_section(runs, grid)
    elif metrics.get("planning_skipped"):
        parts.append(
            "<h2>Collision protocol</h2><p>skipped: "
            f"{html.escape(str(metrics['planning_skipped']))}.</p>"
        )
    parts.append("</body></html>")
    atomic_write_text(path, "\n".join(parts))
