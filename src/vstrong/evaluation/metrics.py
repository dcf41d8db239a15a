"""Streamed pixel metrics for traversability scores (AUROC, AP, best-F1 operating point).

Positive class = traversable; pixels are ranked by the traversability score ``s``
(higher = more traversable, the cosine ``F . z`` in [-1, 1]); a pixel is predicted
traversable when ``s >= threshold``.

Two modes:

* ``"histogram"`` (default, streaming): every update adds the scores of positives and of
  negatives to two fixed-bin histograms over [-1, 1] (``bins`` bins, default 8192, i.e. a
  bin width of 2/8192 = 2.4e-4). Memory is O(bins) whatever the length of the log. All
  metrics are the *exact* metrics of the bin-quantised scores (each score replaced by
  its bin's lower edge), so they equal scikit-learn run on those quantised scores to
  float rounding. Against the unquantised scores the error is bounded, and both bounds
  are computed from the histograms and returned (``auroc_error_bound``,
  ``ap_error_bound``): quantisation only changes the order of pixels that share a bin.
  Scores outside [-1, 1] are clipped into the end bins.
* ``"exact"``: every (score, label) is kept and the metrics are computed on the raw
  scores; memory grows with the number of pixels, so use it for small evaluations
  (tests, a handful of frames). It matches scikit-learn to 1e-9.

Degenerate rule: when the evaluated pixels contain no positives or no negatives, the
ranking metrics are undefined; ``compute()`` then returns NaN for auroc, ap, f1,
precision, recall, fpr, fnr and threshold (counts stay exact) and ``PixelMetrics.
degenerate`` is True; ``compute(strict=True)`` raises ``ValueError`` instead. With no
pixels at all ``compute()`` always raises. ``to_dict()`` writes NaN as ``None`` so the
result is valid JSON.

Calibration (:class:`CalibrationAccumulator`, :class:`CalibrationMetrics`) reads the
*cost* c in [0, 1] as the probability that a pixel is **not** traversable and measures
how well that absolute value holds (ECE, reliability bins, lethal recall at a
probability, shares of each class above / below fixed costs, mean cost per class id). It
streams too: per ground-truth class (traversable, non-traversable) a fixed-width
histogram of the cost over [0, 1] (pixel counts and the sum of the costs in each bin),
exact counters at the fixed thresholds, and per class id a pixel count and cost sum.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from vstrong.costmap.levels import DEFAULT_LETHAL_PROBABILITY, lethal_probability_problem

FloatArray = NDArray[np.floating]

SCORE_MIN = -1.0
SCORE_MAX = 1.0


@dataclass(frozen=True, eq=False)  # eq=False: array fields make == ambiguous
class PixelMetrics:
    """Pixel metrics of one evaluation (traversable = positive)."""

    auroc: float
    """Area under the ROC curve (trapezoidal, ties counted as one half)."""
    ap: float
    """Average precision, sum_n (R_n - R_{n-1}) P_n as in scikit-learn (no interpolation)."""
    f1: float
    """Best F1 over all thresholds."""
    precision: float
    """TP / (TP + FP) at ``threshold``."""
    recall: float
    """TP / P at ``threshold`` (= 1 - fnr)."""
    fpr: float
    """FP / N at ``threshold``."""
    fnr: float
    """FN / P at ``threshold``."""
    threshold: float
    """Score threshold of best F1: pixels with ``score >= threshold`` are predicted
    traversable (histogram mode: a bin's lower edge)."""
    n_pixels: int
    n_positive: int
    n_negative: int
    mode: str = "exact"
    """``"exact"`` or ``"histogram"``."""
    auroc_error_bound: float = 0.0
    """Upper bound on |auroc - exact auroc| from quantisation (0 in exact mode)."""
    ap_error_bound: float = 0.0
    """Upper bound on |ap - exact ap| from quantisation (0 in exact mode)."""
    degenerate: bool = False
    """True when there are no positives or no negatives (metrics are NaN)."""
    roc_fpr: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    """(M,) ROC x, from 0 to 1, downsampled to at most ``max_curve_points``."""
    roc_tpr: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    """(M,) ROC y."""
    pr_precision: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    """(M,) PR y; the first point is (recall 0, precision 1) as in scikit-learn."""
    pr_recall: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    """(M,) PR x, increasing."""

    def to_dict(self) -> dict[str, float | int | str | bool | None]:
        """JSON-friendly scalars (no curves); NaN becomes ``None``."""
        out: dict[str, float | int | str | bool | None] = {}
        for name in (
            "auroc",
            "ap",
            "f1",
            "fpr",
            "fnr",
            "precision",
            "recall",
            "threshold",
            "auroc_error_bound",
            "ap_error_bound",
        ):
            v = float(getattr(self, name))
            out[name] = None if math.isnan(v) else v
        out.update(
            n_pixels=int(self.n_pixels),
            n_positive=int(self.n_positive),
            n_negative=int(self.n_negative),
            mode=self.mode,
            degenerate=bool(self.degenerate),
        )
        return out


def _downsample(n: int, max_points: int) -> NDArray[np.intp]:
    """Indices of at most ``max_points`` evenly spaced points of an n-point curve,
    always keeping the first and the last."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.intp))


def _one_class_metrics(P: int, N: int, mode: str, strict: bool) -> PixelMetrics:
    """Metrics of pixels that are all positive or all negative: every rate is undefined
    (NaN, marked degenerate), or an error when ``strict``."""
    what = "positive (traversable)" if P == 0 else "negative (non-traversable)"
    if strict:
        raise ValueError(f"no {what} pixels: AUROC / AP / F1 are undefined")
    nan = float("nan")
    return PixelMetrics(
        nan,
        nan,
        nan,
        nan,
        nan,
        nan,
        nan,
        nan,
        P + N,
        P,
        N,
        mode=mode,
        auroc_error_bound=nan,
        ap_error_bound=nan,
        degenerate=True,
    )


def metrics_from_counts(
    thresholds: FloatArray,
    pos: NDArray[np.integer],
    neg: NDArray[np.integer],
    *,
    mode: str = "exact",
    max_curve_points: int = 512,
    strict: bool = False,
) -> PixelMetrics:
    """Pixel metrics from per-threshold counts.

    Args:
        thresholds: (M,) distinct candidate thresholds, strictly decreasing.
        pos: (M,) number of positives whose score equals (bin mode: falls in the bin of)
            ``thresholds[m]``.
        neg: (M,) the same for negatives.
        mode: recorded in the result.
        max_curve_points: the curves are downsampled to this many points.
        strict: raise instead of returning NaN when there are no positives or negatives.

    Returns:
        PixelMetrics (error bounds zero; the histogram accumulator fills them in).
    """
    pos = np.asarray(pos, dtype=np.int64)
    neg = np.asarray(neg, dtype=np.int64)
    P, N = int(pos.sum()), int(neg.sum())
    if P + N == 0:
        raise ValueError("no evaluated pixels: every pixel was ignored or invalid")
    if P == 0 or N == 0:
        return _one_class_metrics(P, N, mode, strict)
    tp = np.cumsum(pos).astype(np.float64)
    fp = np.cumsum(neg).astype(np.float64)
    tpr, fpr = tp / P, fp / N
    precision = tp / (tp + fp)  # tp + fp >= 1 at every threshold: each holds a pixel
    recall = tpr
    # AUROC: trapezoid from (0, 0); ties inside one threshold become a straight segment,
    # which is exactly the one-half credit of tied pairs.
    roc_x = np.concatenate([[0.0], fpr])
    roc_y = np.concatenate([[0.0], tpr])
    auroc = float(np.sum(np.diff(roc_x) * (roc_y[1:] + roc_y[:-1])) * 0.5)
    ap = float(np.sum(np.diff(np.concatenate([[0.0], recall])) * precision))
    with np.errstate(invalid="ignore", divide="ignore"):
        f1_all = np.where(tp > 0, 2 * precision * recall / (precision + recall), 0.0)
    best = int(np.argmax(f1_all))  # first maximum = highest threshold among ties
    pr_r = np.concatenate([[0.0], recall])
    pr_p = np.concatenate([[1.0], precision])
    ir = _downsample(roc_x.size, max_curve_points)
    ip = _downsample(pr_r.size, max_curve_points)
    return PixelMetrics(
        auroc=auroc,
        ap=ap,
        f1=float(f1_all[best]),
        precision=float(precision[best]),
        recall=float(recall[best]),
        fpr=float(fpr[best]),
        fnr=float(1.0 - recall[best]),
        threshold=float(thresholds[best]),
        n_pixels=P + N,
        n_positive=P,
        n_negative=N,
        mode=mode,
        roc_fpr=roc_x[ir],
        roc_tpr=roc_y[ir],
        pr_precision=pr_p[ip],
        pr_recall=pr_r[ip],
    )


class PixelMetricAccumulator:
    """Accumulates (score, traversability) pixels frame by frame; see the module doc.

    Args:
        mode: ``"histogram"`` (streaming, O(bins) memory) or ``"exact"`` (keeps pixels).
        bins: histogram bins over [-1, 1] (>= 2); resolution 2 / bins.
        max_curve_points: points kept in each returned curve.
    """

    def __init__(
        self,
        mode: Literal["histogram", "exact"] = "histogram",
        bins: int = 8192,
        max_curve_points: int = 512,
    ) -> None:
        if mode not in ("histogram", "exact"):
            raise ValueError(f"mode must be 'histogram' or 'exact', got {mode!r}")
        if bins < 2:
            raise ValueError(f"bins must be >= 2, got {bins}")
        self.mode = mode
        self.bins = int(bins)
        self.max_curve_points = int(max_curve_points)
        self._pos_hist = np.zeros(self.bins, dtype=np.int64)
        self._neg_hist = np.zeros(self.bins, dtype=np.int64)
        self._scores: list[NDArray[np.float64]] = []
        self._labels: list[NDArray[np.bool_]] = []
        self.n_skipped_nonfinite = 0
        """Pixels with a usable label but a NaN / inf score (excluded, counted here)."""

    @property
    def n_pixels(self) -> int:
        if self.mode == "histogram":
            return int(self._pos_hist.sum() + self._neg_hist.sum())
        return int(sum(s.size for s in self._scores))

    def update(
        self, score: np.ndarray, traversability: np.ndarray, valid: np.ndarray | None = None
    ) -> None:
        """Add one frame.

        Args:
            score: (H, W) float traversability score, higher = more traversable.
            traversability: (H, W) int labels: 1 traversable, 0 non-traversable,
                -1 ignored (excluded). Other values are an error.
            valid: optional (H, W) bool; False pixels are excluded (e.g. the ego mask).
        """
        score = np.asarray(score)
        trav = np.asarray(traversability)
        if score.shape != trav.shape:
            raise ValueError(f"score {score.shape} and traversability {trav.shape} differ")
        keep = trav >= 0
        if valid is not None:
            valid = np.asarray(valid, dtype=bool)
            if valid.shape != score.shape:
                raise ValueError(f"valid {valid.shape} and score {score.shape} differ")
            keep &= valid
        if np.any(trav > 1) or np.any(trav < -1):
            raise ValueError("traversability must be 1, 0 or -1")
        s = score[keep].astype(np.float64, copy=False)
        y = trav[keep] == 1
        finite = np.isfinite(s)
        if not finite.all():
            self.n_skipped_nonfinite += int((~finite).sum())
            s, y = s[finite], y[finite]
        if self.mode == "exact":
            self._scores.append(s.copy())
            self._labels.append(y.copy())
            return
        idx = self._bin_index(s)
        self._pos_hist += np.bincount(idx[y], minlength=self.bins)
        self._neg_hist += np.bincount(idx[~y], minlength=self.bins)

    def _bin_index(self, s: NDArray[np.float64]) -> NDArray[np.intp]:
        b = np.floor((s - SCORE_MIN) * (self.bins / (SCORE_MAX - SCORE_MIN)))
        return np.clip(b, 0, self.bins - 1).astype(np.intp)

    def merge(self, other: PixelMetricAccumulator) -> None:
        """Add another accumulator's pixels (same mode and bins), e.g. from a worker."""
        if other.mode != self.mode or other.bins != self.bins:
            raise ValueError("can only merge accumulators with the same mode and bins")
        self._pos_hist += other._pos_hist
        self._neg_hist += other._neg_hist
        self._scores += other._scores
        self._labels += other._labels
        self.n_skipped_nonfinite += other.n_skipped_nonfinite

    def compute(self, strict: bool = False) -> PixelMetrics:
        """The metrics of everything added so far (see the module doc for NaN rules)."""
        if self.mode == "exact":
            s = np.concatenate(self._scores) if self._scores else np.zeros(0)
            y = np.concatenate(self._labels) if self._labels else np.zeros(0, dtype=bool)
            order = np.argsort(-s, kind="stable")
            s, y = s[order], y[order]
            # Group equal scores: one threshold per distinct value.
            starts = (
                np.flatnonzero(np.concatenate([[True], s[1:] != s[:-1]]))
                if s.size
                else np.zeros(0, dtype=np.intp)
            )
            pos = np.add.reduceat(y.astype(np.int64), starts) if s.size else np.zeros(0)
            cnt = np.diff(np.concatenate([starts, [s.size]]))
            return metrics_from_counts(
                s[starts],
                pos,
                cnt - pos,
                mode="exact",
                max_curve_points=self.max_curve_points,
                strict=strict,
            )
        # Histogram: thresholds are bin lower edges, from the top bin down; empty bins
        # are dropped (they add no threshold that changes any count).
        pos_h, neg_h = self._pos_hist[::-1], self._neg_hist[::-1]
        edges = (SCORE_MIN + np.arange(self.bins) * (SCORE_MAX - SCORE_MIN) / self.bins)[::-1]
        used = (pos_h + neg_h) > 0
        m = metrics_from_counts(
            edges[used],
            pos_h[used],
            neg_h[used],
            mode="histogram",
            max_curve_points=self.max_curve_points,
            strict=strict,
        )
        if m.degenerate:
            return m
        auroc_bound, ap_bound = self._error_bounds(pos_h[used], neg_h[used])
        return replace(m, auroc_error_bound=auroc_bound, ap_error_bound=ap_bound)

    @staticmethod
    def _error_bounds(pos: NDArray[np.int64], neg: NDArray[np.int64]) -> tuple[float, float]:
        """Bounds on the quantisation error of AUROC and AP (bins in descending order).

        AUROC counts a (positive, negative) pair as 1 when the positive scores higher and
        1/2 on a tie. Quantisation only turns pairs that share a bin into ties, so the
        error is at most 1/2 * sum_b P_b N_b / (P N).

        AP: within bin b the exact curve visits precisions between
        lo_b = (TP0 + 1) / (TP0 + 1 + FP0 + N_b) and hi_b = (TP0 + P_b) / (TP0 + P_b + FP0)
        (TP0, FP0 = counts above the bin), and the binned value lies in between, so the
        error is at most sum_b (P_b / P) (hi_b - lo_b).
        """
        P, N = float(pos.sum()), float(neg.sum())
        posf, negf = pos.astype(np.float64), neg.astype(np.float64)
        auroc_bound = 0.5 * float(np.sum(posf * negf)) / (P * N)
        tp0 = np.cumsum(posf) - posf
        fp0 = np.cumsum(negf) - negf
        has = posf > 0
        lo = (tp0 + 1) / (tp0 + 1 + fp0 + negf)
        hi = (tp0 + posf) / np.maximum(tp0 + posf + fp0, 1.0)
        ap_bound = float(np.sum(np.where(has, posf / P * (hi - lo), 0.0)))
        return auroc_bound, ap_bound


def pixel_metrics(
    score: np.ndarray,
    traversability: np.ndarray,
    valid: np.ndarray | None = None,
    mode: Literal["histogram", "exact"] = "exact",
) -> PixelMetrics:
    """One-shot metrics of a single array (any shape); see :class:`PixelMetricAccumulator`."""
    acc = PixelMetricAccumulator(mode=mode)
    acc.update(
        np.asarray(score).reshape(1, -1),
        np.asarray(traversability).reshape(1, -1),
        None if valid is None else np.asarray(valid).reshape(1, -1),
    )
    return acc.compute()


# --- Calibration of the cost read as P(not traversable) --------------------------------

COST_BINS = 1000
"""Fine bins of the per-class cost histograms over [0, 1] (width 1e-3); raised to the
next multiple of ``ece_bins`` so every reliability bin is a whole number of fine bins."""
DRIVABLE_COST = 0.2
"""Traversable ground at or below this cost counts as clearly drivable."""
HIGH_COST = 0.5
"""A cost at or above this says "more likely not traversable than traversable"."""


def fine_bins_for(ece_bins: int, at_least: int = COST_BINS) -> int:
    """The smallest multiple of ``ece_bins`` that is >= ``at_least``."""
    return ece_bins * max(1, -(-at_least // ece_bins))


def cost_bin_index(cost: NDArray[np.float64], bins: int) -> NDArray[np.intp]:
    """(N,) costs -> (N,) bin of ``bins`` equal-width bins over [0, 1]: floor(c * bins),
    cost 1 (and anything outside [0, 1]) in the end bins."""
    return np.clip(np.floor(cost * bins), 0, bins - 1).astype(np.intp)


def reliability_bins(
    count_trav: NDArray[np.integer],
    sum_trav: NDArray[np.floating],
    count_non: NDArray[np.integer],
    sum_non: NDArray[np.floating],
    bins: int,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Reliability-diagram data from fine per-class cost histograms.

    Args:
        count_trav: (F,) traversable pixels per fine bin (F a multiple of ``bins``).
        sum_trav: (F,) sum of their costs per fine bin.
        count_non: (F,) non-traversable pixels per fine bin.
        sum_non: (F,) sum of their costs per fine bin.
        bins: reliability bins (equal width over [0, 1]).

    Returns:
        count (B,) pixels per bin, mean_cost (B,) their mean cost and nontraversable (B,)
        the fraction of them that is non-traversable; NaN for an empty bin.
    """
    F = len(count_trav)
    if bins < 1 or F % bins:
        raise ValueError(f"{F} fine bins cannot be grouped into {bins} reliability bins")
    k = F // bins
    n_t = np.asarray(count_trav, np.int64).reshape(bins, k).sum(axis=1)
    n_n = np.asarray(count_non, np.int64).reshape(bins, k).sum(axis=1)
    s = (np.asarray(sum_trav, np.float64) + np.asarray(sum_non, np.float64)).reshape(bins, k)
    count = n_t + n_n
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_cost = np.where(count > 0, s.sum(axis=1) / count, np.nan)
        nontraversable = np.where(count > 0, n_n / count, np.nan)
    return count, mean_cost, nontraversable


def expected_calibration_error(
    count: NDArray[np.integer],
    mean_cost: NDArray[np.floating],
    nontraversable: NDArray[np.floating],
) -> float:
    """ECE = sum_b (n_b / N) |mean cost in b - fraction non-traversable in b|.

    Args:
        count: (B,) pixels per bin; empty bins contribute nothing.
        mean_cost: (B,) mean cost of each bin's pixels.
        nontraversable: (B,) fraction of each bin's pixels that is non-traversable.

    Returns:
        The ECE in [0, 1]; NaN when every bin is empty.
    """
    n = np.asarray(count, np.float64)
    total = n.sum()
    if total == 0:
        return float("nan")
    used = n > 0
    gap = np.abs(np.asarray(mean_cost)[used] - np.asarray(nontraversable)[used])
    return float(np.sum(n[used] / total * gap))


def _ratio(num: int, den: int) -> float:
    return num / den if den else float("nan")


@dataclass(frozen=True)
class ClassCost:
    """The cost the model gives one ground-truth class id."""

    id: int
    name: str
    pixels: int
    """Evaluated pixels of the class (ignored, masked and NaN-cost pixels excluded)."""
    traversable_pixels: int
    """Of those, how many the ground truth calls traversable (all or none for a class of
    an ontology)."""
    mean_cost: float
    lethal_share: float
    """Share of the class's pixels with cost >= ``lethal_probability``."""
    low_share: float = float("nan")
    """Share of the class's pixels with cost <= 0.2 (:data:`DRIVABLE_COST`): how much of
    a trail reads as plainly drivable."""

    @property
    def ground_truth(self) -> str:
        """``traversable``, ``non_traversable`` or ``mixed``."""
        if self.traversable_pixels == self.pixels:
            return "traversable"
        return "non_traversable" if self.traversable_pixels == 0 else "mixed"


@dataclass(frozen=True, eq=False)  # eq=False: array fields make == ambiguous
class CalibrationMetrics:
    """How well the cost reads as P(not traversable); see the module doc. Rates over no
    pixels (no traversable, no non-traversable pixel) are NaN."""

    ece: float
    """Expected calibration error over ``len(bin_count)`` equal-width bins."""
    lethal_probability: float
    lethal_recall: float
    """Share of non-traversable pixels with cost >= ``lethal_probability``."""
    false_lethal_rate: float
    """Share of traversable pixels with cost >= ``lethal_probability``."""
    traversable_cost_le_0p2: float
    """Share of traversable pixels with cost <= 0.2 (:data:`DRIVABLE_COST`)."""
    traversable_cost_ge_0p5: float
    """Share of traversable pixels with cost >= 0.5 (:data:`HIGH_COST`)."""
    nontraversable_cost_ge_0p5: float
    """Share of non-traversable pixels with cost >= 0.5."""
    n_pixels: int
    n_traversable: int
    n_nontraversable: int
    bin_edges: FloatArray = field(repr=False)
    """(B + 1,) reliability bin edges, 0 to 1."""
    bin_count: NDArray[np.int64] = field(repr=False)
    """(B,) pixels per reliability bin."""
    bin_mean_cost: FloatArray = field(repr=False)
    """(B,) mean cost per bin (NaN when empty)."""
    bin_nontraversable: FloatArray = field(repr=False)
    """(B,) observed non-traversable fraction per bin (NaN when empty)."""
    hist_traversable: NDArray[np.int64] = field(repr=False)
    """(F,) fine cost histogram of the traversable pixels over [0, 1]."""
    hist_nontraversable: NDArray[np.int64] = field(repr=False)
    """(F,) the same for the non-traversable pixels."""
    classes: tuple[ClassCost, ...] = ()
    """Per class id present, in id order."""

    def class_key(self, c: ClassCost) -> str:
        """The class's name, or ``name#id`` when two present ids share a name."""
        if sum(o.name == c.name for o in self.classes) > 1:
            return f"{c.name}#{c.id}"
        return c.name

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly values (fine histograms left out); NaN becomes ``None``."""

        def num(v: float) -> float | None:
            return None if math.isnan(v) else float(v)

        out: dict[str, Any] = {
            name: num(getattr(self, name))
            for name in (
                "ece",
                "lethal_probability",
                "lethal_recall",
                "false_lethal_rate",
                "traversable_cost_le_0p2",
                "traversable_cost_ge_0p5",
                "nontraversable_cost_ge_0p5",
            )
        }
        out["ece_bins"] = len(self.bin_count)
        out["calibration_n_pixels"] = int(self.n_pixels)
        out["reliability"] = [
            {
                "lo": float(self.bin_edges[b]),
                "hi": float(self.bin_edges[b + 1]),
                "count": int(self.bin_count[b]),
                "mean_cost": num(self.bin_mean_cost[b]),
                "nontraversable_fraction": num(self.bin_nontraversable[b]),
            }
            for b in range(len(self.bin_count))
        ]
        out["class_mean_cost"] = {self.class_key(c): num(c.mean_cost) for c in self.classes}
        out["class_costs"] = [
            {
                "id": c.id,
                "name": c.name,
                "ground_truth": c.ground_truth,
                "pixels": c.pixels,
                "mean_cost": num(c.mean_cost),
                "lethal_share": num(c.lethal_share),
                "low_share": num(c.low_share),
            }
            for c in self.classes
        ]
        return out


MAX_CLASS_ID = 65535
"""Label images are 16-bit: class ids 0..65535 (also what an ontology allows)."""


class CalibrationAccumulator:
    """Accumulates (cost, traversability[, class id]) pixels frame by frame; memory is
    O(fine bins + largest class id) whatever the number of pixels.

    Costs are clipped into [0, 1]; NaN / inf costs, ignored pixels (traversability -1)
    and pixels outside ``valid`` are excluded (the non-finite ones counted in
    ``n_skipped_nonfinite``).

    Args:
        lethal_probability: cost at or above which a pixel is called lethal, in (0, 1]
            (``vstrong evaluate`` passes the costmap's, the level the planner avoids).
        ece_bins: equal-width reliability bins over [0, 1], >= 1.
        class_names: class id -> name for the per-class table (default: the id).
        fine_bins: at least this many fine histogram bins (see :func:`fine_bins_for`).
    """

    def __init__(
        self,
        lethal_probability: float = DEFAULT_LETHAL_PROBABILITY,
        ece_bins: int = 10,
        class_names: Mapping[int, str] | None = None,
        fine_bins: int = COST_BINS,
    ) -> None:
        problem = lethal_probability_problem(lethal_probability)
        if problem is not None:
            raise ValueError(f"lethal_probability {problem}")
        if isinstance(ece_bins, bool) or not isinstance(ece_bins, int) or ece_bins < 1:
            raise ValueError(f"ece_bins must be a positive integer, got {ece_bins!r}")
        self.lethal_probability = float(lethal_probability)
        self.ece_bins = ece_bins
        self.fine_bins = fine_bins_for(ece_bins, fine_bins)
        self.class_names = dict(class_names or {})
        # Row 0 traversable, row 1 non-traversable.
        self._count = np.zeros((2, self.fine_bins), dtype=np.int64)
        self._sum = np.zeros((2, self.fine_bins), dtype=np.float64)
        # Exact counts at the fixed thresholds (a fine bin edge need not fall on them):
        # rows as above, columns cost >= lethal_probability, cost >= 0.5, cost <= 0.2.
        self._at = np.zeros((2, 3), dtype=np.int64)
        self._cls_n = np.zeros(0, dtype=np.int64)
        self._cls_trav = np.zeros(0, dtype=np.int64)
        self._cls_sum = np.zeros(0, dtype=np.float64)
        self._cls_lethal = np.zeros(0, dtype=np.int64)
        self._cls_low = np.zeros(0, dtype=np.int64)
        self.n_skipped_nonfinite = 0
        """Pixels with a usable label but a NaN / inf cost (excluded, counted here)."""

    @property
    def n_pixels(self) -> int:
        return int(self._count.sum())

    def update(
        self,
        cost: np.ndarray,
        traversability: np.ndarray,
        valid: np.ndarray | None = None,
        class_ids: np.ndarray | None = None,
    ) -> None:
        """Add one frame.

        Args:
            cost: (H, W) float cost in [0, 1], read as P(not traversable); NaN unknown.
            traversability: (H, W) int labels: 1 traversable, 0 non-traversable,
                -1 ignored (excluded). Other values are an error.
            valid: optional (H, W) bool; False pixels are excluded (e.g. the ego mask).
            class_ids: optional (H, W) int class-id label image for the per-class costs.
        """
        cost = np.asarray(cost)
        trav = np.asarray(traversability)
        if cost.shape != trav.shape:
            raise ValueError(f"cost {cost.shape} and traversability {trav.shape} differ")
        if np.any(trav > 1) or np.any(trav < -1):
            raise ValueError("traversability must be 1, 0 or -1")
        keep = trav >= 0
        if valid is not None:
            valid = np.asarray(valid, dtype=bool)
            if valid.shape != cost.shape:
                raise ValueError(f"valid {valid.shape} and cost {cost.shape} differ")
            keep &= valid
        finite = np.isfinite(cost)
        self.n_skipped_nonfinite += int(np.count_nonzero(keep & ~finite))
        keep &= finite
        c = np.clip(cost[keep].astype(np.float64, copy=False), 0.0, 1.0)
        non = trav[keep] == 0
        idx = cost_bin_index(c, self.fine_bins)
        for row, sel in ((0, ~non), (1, non)):
            self._count[row] += np.bincount(idx[sel], minlength=self.fine_bins)
            self._sum[row] += np.bincount(idx[sel], weights=c[sel], minlength=self.fine_bins)
            cs = c[sel]
            self._at[row] += (
                np.count_nonzero(cs >= self.lethal_probability),
                np.count_nonzero(cs >= HIGH_COST),
                np.count_nonzero(cs <= DRIVABLE_COST),
            )
        if class_ids is not None:
            self._add_classes(np.asarray(class_ids), keep, c, non)

    def _add_classes(
        self, class_ids: np.ndarray, keep: NDArray[np.bool_], c: FloatArray, non: NDArray
    ) -> None:
        if class_ids.shape != keep.shape:
            raise ValueError(f"class_ids {class_ids.shape} and cost {keep.shape} differ")
        ids = class_ids[keep]
        if ids.size == 0:
            return
        if not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0 or ids.max() > MAX_CLASS_ID:
            raise ValueError(f"class ids must be integers in 0..{MAX_CLASS_ID}")
        ids = ids.astype(np.intp, copy=False)
        size = max(len(self._cls_n), int(ids.max()) + 1)
        for name in ("_cls_n", "_cls_trav", "_cls_sum", "_cls_lethal", "_cls_low"):
            a = getattr(self, name)
            if len(a) < size:
                setattr(self, name, np.concatenate([a, np.zeros(size - len(a), a.dtype)]))
        self._cls_n += np.bincount(ids, minlength=size)
        self._cls_trav += np.bincount(ids[~non], minlength=size)
        self._cls_sum += np.bincount(ids, weights=c, minlength=size)
        self._cls_lethal += np.bincount(ids[c >= self.lethal_probability], minlength=size)
        self._cls_low += np.bincount(ids[c <= DRIVABLE_COST], minlength=size)

    def merge(self, other: CalibrationAccumulator) -> None:
        """Add another accumulator's pixels (same settings), e.g. from a worker."""
        if (other.lethal_probability, other.ece_bins, other.fine_bins) != (
            self.lethal_probability,
            self.ece_bins,
            self.fine_bins,
        ):
            raise ValueError("can only merge calibration accumulators with the same settings")
        self._count += other._count
        self._sum += other._sum
        self._at += other._at
        size = max(len(self._cls_n), len(other._cls_n))
        for name in ("_cls_n", "_cls_trav", "_cls_sum", "_cls_lethal", "_cls_low"):
            a, b = getattr(self, name), getattr(other, name)
            merged = np.zeros(size, a.dtype)
            merged[: len(a)] += a
            merged[: len(b)] += b
            setattr(self, name, merged)
        self.n_skipped_nonfinite += other.n_skipped_nonfinite

    def compute(self) -> CalibrationMetrics:
        """The calibration metrics of everything added so far.

        Raises:
            ValueError: when no pixel was evaluated.
        """
        n_t, n_n = int(self._count[0].sum()), int(self._count[1].sum())
        if n_t + n_n == 0:
            raise ValueError("no evaluated pixels: every pixel was ignored or invalid")
        count, mean_cost, frac = reliability_bins(
            self._count[0], self._sum[0], self._count[1], self._sum[1], self.ece_bins
        )
        (t_lethal, t_high, t_low), (n_lethal, n_high, _) = self._at.tolist()
        classes = tuple(
            ClassCost(
                id=i,
                name=self.class_names.get(i, str(i)),
                pixels=int(self._cls_n[i]),
                traversable_pixels=int(self._cls_trav[i]),
                mean_cost=float(self._cls_sum[i] / self._cls_n[i]),
                lethal_share=float(self._cls_lethal[i] / self._cls_n[i]),
                low_share=float(self._cls_low[i] / self._cls_n[i]),
            )
            for i in np.flatnonzero(self._cls_n).tolist()
        )
        return CalibrationMetrics(
            ece=expected_calibration_error(count, mean_cost, frac),
            lethal_probability=self.lethal_probability,
            lethal_recall=_ratio(n_lethal, n_n),
            false_lethal_rate=_ratio(t_lethal, n_t),
            traversable_cost_le_0p2=_ratio(t_low, n_t),
            traversable_cost_ge_0p5=_ratio(t_high, n_t),
            nontraversable_cost_ge_0p5=_ratio(n_high, n_n),
            n_pixels=n_t + n_n,
            n_traversable=n_t,
            n_nontraversable=n_n,
            bin_edges=np.linspace(0.0, 1.0, self.ece_bins + 1),
            bin_count=count,
            bin_mean_cost=mean_cost,
            bin_nontraversable=frac,
            hist_traversable=self._count[0].copy(),
            hist_nontraversable=self._count[1].copy(),
            classes=classes,
        )


def calibration_metrics(
    cost: np.ndarray,
    traversability: np.ndarray,
    valid: np.ndarray | None = None,
    class_ids: np.ndarray | None = None,
    lethal_probability: float = DEFAULT_LETHAL_PROBABILITY,
    ece_bins: int = 10,
    class_names: Mapping[int, str] | None = None,
) -> CalibrationMetrics:
    """One-shot calibration metrics of a single array (any shape); see
    :class:`CalibrationAccumulator`."""
    acc = CalibrationAccumulator(lethal_probability, ece_bins, class_names)
    acc.update(
        np.asarray(cost).reshape(1, -1),
        np.asarray(traversability).reshape(1, -1),
        None if valid is None else np.asarray(valid).reshape(1, -1),
        None if class_ids is None else np.asarray(class_ids).reshape(1, -1),
    )
    return acc.compute()
