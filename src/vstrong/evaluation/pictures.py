"""Pictures for reports: colour maps, overlays, curves and BEV plots as PNG bytes."""

from __future__ import annotations

import io

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import GridSpec


def colorize(
    values: NDArray[np.floating],
    vmin: float = 0.0,
    vmax: float = 1.0,
    cmap: int = cv2.COLORMAP_TURBO,
) -> NDArray[np.uint8]:
    """(H, W) floats -> (H, W, 3) RGB via an OpenCV colour map; NaN drawn black."""
    v = np.asarray(values, dtype=np.float32)
    scaled = np.clip((v - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    u8 = np.nan_to_num(scaled * 255, nan=0).astype(np.uint8)
    rgb = cv2.applyColorMap(u8, cmap)[..., ::-1].copy()
    rgb[~np.isfinite(v)] = 0
    return rgb


def traversability_rgb(trav: NDArray[np.integer]) -> NDArray[np.uint8]:
    """1 traversable green, 0 non-traversable red, -1 ignored grey."""
    out = np.full((*trav.shape, 3), 90, np.uint8)
    out[trav == 1] = (60, 200, 80)
    out[trav == 0] = (220, 50, 40)
    return out


def panels_rgb(
    panels: list[NDArray[np.uint8]],
    max_width: int | None = 480,
    gap: int = 4,
    nearest: tuple[bool, ...] = (),
) -> NDArray[np.uint8]:
    """Pictures of one frame side by side: (H, W, 3) panels of one size -> one
    (h, n w + (n - 1) gap, 3) RGB with white gaps.

    Args:
        panels: (H, W, 3) uint8 each, all the same size.
        max_width: each panel is shrunk (area averaging) to at most this width, keeping
            its aspect; None keeps the size. A full-HD camera frame makes megabyte PNGs.
        gap: white columns between panels.
        nearest: per panel, True to shrink it by nearest neighbour instead (label
            pictures: no blended colours that mean no class).
    """
    h, w = panels[0].shape[:2]
    if any(p.shape[:2] != (h, w) for p in panels):
        raise ValueError(f"panels differ in size: {[p.shape[:2] for p in panels]}")
    scale = 1.0 if max_width is None or w <= max_width else max_width / w
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    out = []
    for k, p in enumerate(panels):
        flat = k < len(nearest) and nearest[k]
        if scale < 1.0:
            p = cv2.resize(p, size, interpolation=cv2.INTER_NEAREST if flat else cv2.INTER_AREA)
        out.append(p)
        if k < len(panels) - 1:
            out.append(np.full((size[1], gap, 3), 255, np.uint8))
    return np.concatenate(out, axis=1)


def png_bytes(rgb: NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def _figure_png(fig) -> bytes:  # noqa: ANN001 - a matplotlib Figure
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def curves_png(
    roc_fpr: np.ndarray,
    roc_tpr: np.ndarray,
    pr_recall: np.ndarray,
    pr_precision: np.ndarray,
    auroc: float,
    ap: float,
    title: str = "",
) -> bytes:
    """ROC and precision-recall curves side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 4))
    a.plot(roc_fpr, roc_tpr, color="tab:blue", lw=2)
    a.plot([0, 1], [0, 1], color="grey", lw=1, ls="--")
    a.set(
        xlabel="false positive rate",
        ylabel="true positive rate",
        title=f"ROC (AUROC {auroc:.3f})",
        xlim=(0, 1),
        ylim=(0, 1.01),
    )
    b.plot(pr_recall, pr_precision, color="tab:orange", lw=2)
    b.set(
        xlabel="recall", ylabel="precision", title=f"PR (AP {ap:.3f})", xlim=(0, 1), ylim=(0, 1.01)
    )
    for ax in (a, b):
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return _figure_png(fig)


def reliability_png(
    bin_edges: np.ndarray,
    bin_mean_cost: np.ndarray,
    bin_nontraversable: np.ndarray,
    bin_count: np.ndarray,
    hist_traversable: np.ndarray,
    hist_nontraversable: np.ndarray,
    ece: float,
    lethal_probability: float,
    title: str = "",
) -> bytes:
    """Reliability diagram of the cost read as P(not traversable), beside the cost
    distribution of each ground-truth class.

    Args:
        bin_edges: (B + 1,) reliability bin edges over [0, 1].
        bin_mean_cost: (B,) mean cost per bin (NaN: empty bin, not drawn).
        bin_nontraversable: (B,) observed non-traversable fraction per bin.
        bin_count: (B,) pixels per bin (bar shading).
        hist_traversable: (F,) fine cost histogram of traversable pixels over [0, 1].
        hist_nontraversable: (F,) the same for non-traversable pixels.
        ece: shown in the title.
        lethal_probability: drawn as a vertical line on the distribution.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 4))
    _draw_reliability(a, bin_edges, bin_mean_cost, bin_nontraversable, bin_count, ece)
    _draw_cost_by_class(b, hist_traversable, hist_nontraversable, lethal_probability)
    for ax in (a, b):
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return _figure_png(fig)


def _draw_reliability(
    ax,  # noqa: ANN001 - a matplotlib Axes
    bin_edges: np.ndarray,
    bin_mean_cost: np.ndarray,
    bin_nontraversable: np.ndarray,
    bin_count: np.ndarray,
    ece: float,
) -> None:
    """The reliability panel of :func:`reliability_png` (arrays (B + 1,) edges, (B,) the
    rest): bars of the observed non-traversable fraction per bin, darker where more
    pixels fall, and the line of that fraction against the bin's mean cost (on the
    diagonal = calibrated). Empty bins are not drawn."""
    edges = np.asarray(bin_edges, dtype=np.float64)
    count = np.asarray(bin_count, dtype=np.float64)
    observed = np.asarray(bin_nontraversable, dtype=np.float64)
    used = count > 0
    shade = 0.2 + 0.6 * np.sqrt(count / max(count.max(), 1.0))
    ax.bar(
        edges[:-1][used],
        observed[used],
        width=np.diff(edges)[used],
        align="edge",
        color=[(0.84, 0.15, 0.16, float(x)) for x in shade[used]],
        edgecolor="white",
    )
    ax.plot(
        np.asarray(bin_mean_cost)[used],
        observed[used],
        "o-",
        color="black",
        lw=1.5,
        ms=4,
        label="observed",
    )
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="calibrated")
    ax.set(
        xlabel="predicted cost (P not traversable)",
        ylabel="observed non-traversable fraction",
        title=f"Reliability (ECE {ece:.3f})",
        xlim=(0, 1),
        ylim=(0, 1.01),
    )
    ax.legend(loc="upper left", fontsize=8)


def _draw_cost_by_class(
    ax,  # noqa: ANN001 - a matplotlib Axes
    hist_traversable: np.ndarray,
    hist_nontraversable: np.ndarray,
    lethal_probability: float,
) -> None:
    """The distribution panel of :func:`reliability_png`: the (F,) fine cost histograms
    of each ground-truth class regrouped into 50 bars (each fine bin by its centre), as
    shares of the class, with the lethal probability as a dotted line."""
    F = len(hist_traversable)
    fine_centres = (np.arange(F) + 0.5) / F
    for hist, colour, name in (
        (hist_traversable, "tab:green", "traversable"),
        (hist_nontraversable, "tab:red", "non-traversable"),
    ):
        h, coarse = np.histogram(
            fine_centres, bins=50, range=(0.0, 1.0), weights=np.asarray(hist, np.float64)
        )
        if h.sum() > 0:
            ax.stairs(h / h.sum(), coarse, color=colour, lw=1.6, label=name)
    ax.axvline(
        lethal_probability,
        color="black",
        lw=1,
        ls=":",
        label=f"lethal probability {lethal_probability:g}",
    )
    ax.set(xlabel="predicted cost", ylabel="share of the class", title="Cost by ground truth")
    ax.set_xlim(0, 1)
    ax.legend(loc="best", fontsize=8)


def bev_png(
    costmap: np.ndarray,
    grid: GridSpec,
    lethal: np.ndarray | None,
    lethal_grid: GridSpec | None,
    paths: dict[str, tuple[np.ndarray, str]],
    goal: np.ndarray | None = None,
    title: str = "",
) -> bytes:
    """A costmap (vehicle frame) with paths drawn on it, like the paper's Fig. 6.

    Args:
        costmap: (rows, cols) cost in [0, 1] on ``grid``.
        lethal: optional ground-truth lethal cells (on ``lethal_grid``, same frame as grid),
            outlined in white.
        paths: label -> ((N, 2) xy in the grid's frame, matplotlib colour).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 4.6))
    x0, x1, y0, y1 = grid.extent
    ax.imshow(costmap, origin="lower", extent=(x0, x1, y0, y1), cmap="turbo", vmin=0, vmax=1)
    if lethal is not None and lethal_grid is not None and lethal.any():
        lx0, lx1, ly0, ly1 = lethal_grid.extent
        ax.contour(
            lethal.astype(float),
            levels=[0.5],
            colors="white",
            linewidths=0.8,
            origin="lower",
            extent=(lx0, lx1, ly0, ly1),
        )
    for label, (xy, color) in paths.items():
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=2.2, label=label)
    if goal is not None:
        ax.plot(goal[0], goal[1], marker="*", color="yellow", ms=12, mec="black")
    ax.set(xlim=(x0, x1), ylim=(y0, y1), xlabel="x (m)", ylabel="y (m)")
    ax.legend(loc="upper left", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return _figure_png(fig)
