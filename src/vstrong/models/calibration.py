"""Cost calibration: the monotone map from a model's score to the probability that a
pixel is *not* traversable.

A contrastive model ranks pixels well but its raw ``(1 - s) / 2`` has no absolute
meaning: InfoNCE stops pushing negatives once they are orthogonal to ``z``, so obstacles
end near 0.35-0.4 beside grass at 0.25 and nothing ever reads as lethal. The calibration
is fitted after training on pixels the drive itself labels (trajectory / mask positives,
ground and obstacles from depth; see ``vstrong.training.calibrate``) and stored with the
model, so every consumer (Predictor, ONNX export, costmaps, runtime, ROS node, planner)
reads one calibrated cost.

Form: a piecewise-linear, non-increasing function of the score, given by knots
``(score_k, cost_k)`` and flat beyond the end knots, blended with a small share
``slope`` of the old linear map so it is *strictly* decreasing: the calibrated cost
orders pixels exactly as the score does, so AUROC / AP are unchanged by it.

Why isotonic (pool-adjacent-violators on score bins) rather than a logistic (Platt) or
temperature fit: the score-to-probability curve of a contrastive model is not a sigmoid
(most pixels pile up near the two ends, with a long flat middle), isotonic regression
assumes nothing but monotonicity, and with tens of thousands of labelled pixels per
drive its variance is small. The piecewise-linear form also exports to ONNX as a sum of
clamped ramps.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import Tensor

from vstrong.utils.config import to_plain

MAX_KNOTS = 512
"""More knots than this in a stored calibration is refused (a corrupt file)."""

DEFAULT_SLOPE = 1e-3
"""Share of ``(1 - s) / 2`` blended into a fitted map: keeps it strictly decreasing (the
ranking, hence AUROC, untouched) while moving no cost by more than 0.001."""


class CalibrationError(ValueError):
    """A calibration that cannot be used (NaN, non-monotone, out of range)."""


@dataclass(frozen=True)
class Calibration:
    """Score -> calibrated cost, P(not traversable), as knots.

    Attributes:
        scores: (K,) strictly increasing knot scores in [-1, 1].
        costs: (K,) non-increasing knot costs in [0, 1].
        slope: weight of the linear ``(1 - s) / 2`` blended in (0: the knots alone).
        source: how it was made: ``"isotonic"`` (fitted), ``"legacy"`` (``(1 - s) / 2``,
            models written before calibration existed or fits without negatives).
        info: plain-data facts about the fit (frames, pixels, held out or not, ...).
    """

    scores: tuple[float, ...]
    costs: tuple[float, ...]
    slope: float = 0.0
    source: str = "isotonic"
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        problem = calibration_problem(self.scores, self.costs, self.slope)
        if problem is not None:
            raise CalibrationError(problem)

    @property
    def is_legacy(self) -> bool:
        """True for the old uncalibrated mapping ``(1 - s) / 2``."""
        return self.source == "legacy"

    def cost(self, score: ArrayLike) -> NDArray[np.float32]:
        """Calibrated cost of ``score`` (any shape; NaN stays NaN), float32."""
        s = np.asarray(score, dtype=np.float64)
        c = np.interp(s, self.scores, self.costs)
        if self.slope:
            c = (1.0 - self.slope) * c + self.slope * (1.0 - np.clip(s, -1.0, 1.0)) * 0.5
        return np.where(np.isnan(s), np.nan, np.clip(c, 0.0, 1.0)).astype(np.float32)

    def cost_torch(self, score: Tensor) -> Tensor:
        """The same map in torch, as a sum of clamped ramps (exports to ONNX; no
        bucketize / gather). ``score`` any shape, float."""
        xs, ys = self.scores, self.costs
        s = score.clamp(-1.0, 1.0)
        c = torch.full_like(s, ys[0])
        for k in range(1, len(xs)):
            width = xs[k] - xs[k - 1]
            rate = (ys[k] - ys[k - 1]) / width
            c = c + rate * (s - xs[k - 1]).clamp(0.0, width)
        if self.slope:
            c = (1.0 - self.slope) * c + self.slope * (1.0 - s) * 0.5
        return c.clamp(0.0, 1.0)

    def to_dict(self) -> dict[str, Any]:
        """Plain data, as stored under ``calibration:`` in ``model.yaml``."""
        return {
            "source": self.source,
            "scores": [float(x) for x in self.scores],
            "costs": [float(y) for y in self.costs],
            "slope": float(self.slope),
            "info": to_plain(dict(self.info)),
        }

    @classmethod
    def from_dict(cls, data: object, where: str = "calibration") -> Calibration:
        """Inverse of :meth:`to_dict`.

        Raises:
            CalibrationError: not a mapping, missing keys, NaN, non-monotone knots, costs
                out of [0, 1] (``where`` names the file / key in the message).
        """
        if not isinstance(data, Mapping):
            raise CalibrationError(f"{where}: must be a mapping, got {type(data).__name__}")
        unknown = set(data) - {"source", "scores", "costs", "slope", "info"}
        if unknown:
            raise CalibrationError(f"{where}: unknown key(s) {sorted(unknown)}")
        try:
            scores = tuple(float(x) for x in data["scores"])
            costs = tuple(float(y) for y in data["costs"])
            slope = float(data.get("slope", 0.0))
        except KeyError as e:
            raise CalibrationError(f"{where}: missing key {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{where}: knots must be lists of numbers ({e})") from None
        source = data.get("source", "isotonic")
        info = data.get("info") or {}
        if not isinstance(source, str) or not isinstance(info, Mapping):
            raise CalibrationError(f"{where}: 'source' must be a string and 'info' a mapping")
        problem = calibration_problem(scores, costs, slope)
        if problem is not None:
            raise CalibrationError(f"{where}: {problem}")
        return cls(scores, costs, slope, source, dict(info))


def calibration_problem(
    scores: Sequence[float], costs: Sequence[float], slope: float = 0.0
) -> str | None:
    """Why knots cannot be a calibration (a phrase), or None when they can."""
    if len(scores) != len(costs):
        return f"{len(scores)} knot scores but {len(costs)} knot costs"
    if not 2 <= len(scores) <= MAX_KNOTS:
        return f"needs 2 to {MAX_KNOTS} knots, got {len(scores)}"
    values = [*scores, *costs, slope]
    if not all(math.isfinite(v) for v in values):
        return "holds NaN / infinite values"
    if not all(-1.0 <= x <= 1.0 for x in scores):
        return "knot scores must lie in [-1, 1]"
    if any(b <= a for a, b in itertools.pairwise(scores)):
        return "knot scores must strictly increase"
    if not all(0.0 <= y <= 1.0 for y in costs):
        return "knot costs must lie in [0, 1]"
    if any(b > a for a, b in itertools.pairwise(costs)):
        return "knot costs must not increase with the score (non-monotone)"
    if not 0.0 <= slope <= 1.0:
        return f"slope must be in [0, 1], got {slope}"
    return None


LEGACY = Calibration((-1.0, 1.0), (1.0, 0.0), 0.0, "legacy")
"""The old mapping ``(1 - s) / 2``: what a checkpoint without a calibration keeps."""


def isotonic_decreasing(
    x: ArrayLike, y: ArrayLike, w: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Weighted isotonic regression of ``y`` on ``x``, non-increasing, by
    pool-adjacent-violators.

    Args:
        x: (N,) sorted, strictly increasing positions.
        y: (N,) values.
        w: (N,) positive weights (default 1).

    Returns:
        ``(x_block, y_block, w_block)``: per pooled block its weighted mean position,
        fitted value (non-increasing) and total weight.
    """
    xs = np.asarray(x, dtype=np.float64)
    ys = np.asarray(y, dtype=np.float64)
    ws = np.ones_like(ys) if w is None else np.asarray(w, dtype=np.float64)
    # A stack of blocks: weighted sums of x and y and the weight.
    bx: list[float] = []
    by: list[float] = []
    bw: list[float] = []
    for xi, yi, wi in zip(xs, ys, ws, strict=True):
        bx.append(xi * wi)
        by.append(yi * wi)
        bw.append(wi)
        # Non-increasing: a later block may not exceed the one before it.
        while len(bw) > 1 and by[-1] / bw[-1] > by[-2] / bw[-2]:
            sx, sy, sw = bx.pop(), by.pop(), bw.pop()
            bx[-1] += sx
            by[-1] += sy
            bw[-1] += sw
    W = np.asarray(bw)
    return np.asarray(bx) / W, np.asarray(by) / W, W


def fit_calibration(
    scores: ArrayLike,
    not_traversable: ArrayLike,
    weights: ArrayLike | None = None,
    bins: int = 200,
    slope: float = DEFAULT_SLOPE,
    info: Mapping[str, Any] | None = None,
) -> Calibration:
    """Fit the isotonic calibration to labelled pixels.

    The scores are first pooled into ``bins`` equal-count bins (the fit is then a few
    hundred points whatever the pixel count, and the stored knots stay few), then
    pool-adjacent-violators makes the bin means of ``not_traversable`` non-increasing in
    the score; each pooled block becomes a knot at its weighted mean score.

    Args:
        scores: (N,) scores in [-1, 1].
        not_traversable: (N,) 1 for a pixel known not traversable, 0 for traversable
            (fractions allowed).
        weights: (N,) non-negative weights (default 1).
        bins: equal-count score bins before the fit.
        slope: share of ``(1 - s) / 2`` blended in (see :data:`DEFAULT_SLOPE`).
        info: stored with the result.

    Raises:
        ValueError: no pixel, or the arrays differ in length.
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(not_traversable, dtype=np.float64).ravel()
    w = np.ones_like(s) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if not (len(s) == len(y) == len(w)):
        raise ValueError(f"scores {len(s)}, labels {len(y)} and weights {len(w)} differ in length")
    keep = np.isfinite(s) & np.isfinite(y) & np.isfinite(w) & (w > 0)
    s, y, w = np.clip(s[keep], -1.0, 1.0), y[keep], w[keep]
    if len(s) == 0:
        raise ValueError("no labelled pixel to fit a calibration to")
    order = np.argsort(s, kind="stable")
    s, y, w = s[order], y[order], w[order]
    # Equal-weight bins, each edge moved back to the start of its run of tied scores so
    # no score straddles two bins: the bin positions then strictly increase.
    edges = np.searchsorted(np.cumsum(w), np.linspace(0, w.sum(), bins + 1)[1:-1])
    edges = np.clip(edges, 0, len(s) - 1)
    edges = np.searchsorted(s, s[edges], side="left")
    edges = np.unique(np.concatenate([[0], edges, [len(s)]]))
    starts = edges[:-1]
    bw = np.add.reduceat(w, starts)
    bx = np.add.reduceat(w * s, starts) / bw
    by = np.add.reduceat(w * y, starts) / bw
    kx, ky, _ = isotonic_decreasing(bx, by, bw)
    if len(kx) == 1:
        # One block: every score maps to one probability; two knots keep the form.
        lo, hi = max(-1.0, kx[0] - 1e-3), min(1.0, kx[0] + 1e-3)
        kx, ky = np.array([lo, hi]), np.array([ky[0], ky[0]])
    ky = np.clip(ky, 0.0, 1.0)
    return Calibration(
        tuple(float(v) for v in kx),
        tuple(float(v) for v in ky),
        slope,
        "isotonic",
        dict(info or {}),
    )


def model_calibration(model: object) -> Calibration:
    """The calibration a model carries (its ``calibration`` attribute), else :data:`LEGACY`."""
    cal = getattr(model, "calibration", None)
    return cal if isinstance(cal, Calibration) else LEGACY
