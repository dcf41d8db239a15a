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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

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
