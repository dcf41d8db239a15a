import json
import math

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, precision_recall_curve, roc_auc_score

from vstrong.evaluation import PixelMetricAccumulator, pixel_metrics


def _frames(seed: int, n_frames: int = 3, shape=(20, 30), ties: bool = False):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_frames):
        trav = rng.choice([1, 0, -1], size=shape, p=[0.5, 0.4, 0.1]).astype(np.int8)
        score = np.clip(rng.normal(0.3 * (trav == 1) - 0.1, 0.4, size=shape), -1, 1)
        if ties:
            score = np.round(score, 1)
        valid = rng.random(shape) > 0.05
        out.append((score, trav, valid))
    return out


def _flat(frames):
    s = np.concatenate([f[0][(f[1] >= 0) & f[2]] for f in frames])
    y = np.concatenate([f[1][(f[1] >= 0) & f[2]] for f in frames]) == 1
    return s, y


def _naive_best_f1(s, y):
    best = (-1.0, None)
    for t in np.unique(s)[::-1]:
        pred = s >= t
        tp = np.sum(pred & y)
        fp = np.sum(pred & ~y)
        fn = np.sum(~pred & y)
        f1 = 2 * tp / (2 * tp + fp + fn)
        if f1 > best[0]:
            best = (f1, t, tp / (tp + fp), tp / (tp + fn), fp / np.sum(~y), fn / np.sum(y))
    return best


@pytest.mark.parametrize("ties", [False, True])
def test_exact_mode_matches_sklearn(ties):
    frames = _frames(0, ties=ties)
    acc = PixelMetricAccumulator(mode="exact")
    for f in frames:
        acc.update(*f)
    m = acc.compute()
    s, y = _flat(frames)
    assert m.n_pixels == s.size and m.n_positive == y.sum() and m.n_negative == (~y).sum()
    assert abs(m.auroc - roc_auc_score(y, s)) < 1e-9
    assert abs(m.ap - average_precision_score(y, s)) < 1e-9
    f1, t, prec, rec, fpr, fnr = _naive_best_f1(s, y)
    assert abs(m.f1 - f1) < 1e-9 and m.threshold == t
    assert abs(m.precision - prec) < 1e-9 and abs(m.recall - rec) < 1e-9
    assert abs(m.fpr - fpr) < 1e-9 and abs(m.fnr - fnr) < 1e-9
    # Best F1 from scikit-learn's PR curve too.
    p, r, _ = precision_recall_curve(y, s)
    with np.errstate(invalid="ignore"):
        assert abs(np.nanmax(2 * p * r / (p + r)) - m.f1) < 1e-9


def test_histogram_mode_equals_sklearn_on_quantised_scores_and_is_within_bound():
    frames = _frames(1, n_frames=4)
    bins = 4096
    acc = PixelMetricAccumulator(mode="histogram", bins=bins)
    for f in frames:
        acc.update(*f)
    m = acc.compute()
    s, y = _flat(frames)
    q = np.clip(np.floor((s + 1) * bins / 2), 0, bins - 1)  # bin index: same order as edges
    assert abs(m.auroc - roc_auc_score(y, q)) < 1e-9
    assert abs(m.ap - average_precision_score(y, q)) < 1e-9
    exact_auc, exact_ap = roc_auc_score(y, s), average_precision_score(y, s)
    assert 0 < m.auroc_error_bound < 1e-3 and 0 < m.ap_error_bound < 0.05
    assert abs(m.auroc - exact_auc) <= m.auroc_error_bound + 1e-12
    assert abs(m.ap - exact_ap) <= m.ap_error_bound + 1e-12
    f1, t, *_ = _naive_best_f1(q, y)
    assert abs(m.f1 - f1) < 1e-9
    assert abs(m.threshold - (-1 + t * 2 / bins)) < 1e-12


def test_histogram_bound_is_tight_for_coarse_bins():
    # With 2 bins every pixel in [0, 1) ties: the bound must still hold.
    frames = _frames(2)
    acc = PixelMetricAccumulator(mode="histogram", bins=2)
    for f in frames:
        acc.update(*f)
    m = acc.compute()
    s, y = _flat(frames)
    assert abs(m.auroc - roc_auc_score(y, s)) <= m.auroc_error_bound + 1e-12
    assert abs(m.ap - average_precision_score(y, s)) <= m.ap_error_bound + 1e-12


def test_known_answer_and_perfect_ranking():
    # Scores 0.9, 0.8 positive, 0.1 negative, 0.5 positive, -0.5 negative.
    s = np.array([0.9, 0.8, 0.1, 0.5, -0.5])
    t = np.array([1, 1, 0, 1, 0], dtype=np.int8)
    m = pixel_metrics(s, t)
    assert m.auroc == 1.0 and m.ap == 1.0 and m.f1 == 1.0
    assert m.threshold == 0.5 and m.fpr == 0.0 and m.fnr == 0.0
    t2 = np.array([1, 0, 1, 0, 0], dtype=np.int8)  # pos at 0.9 and 0.1
    m2 = pixel_metrics(s, t2)
    # pairs (pos, neg): 0.9 beats 3; 0.1 beats only -0.5 -> 4/6.
    assert abs(m2.auroc - 4 / 6) < 1e-12
    assert abs(m2.ap - (0.5 * 1 + 0.5 * 2 / 4)) < 1e-12


def test_ignored_and_invalid_pixels_are_excluded():
    s = np.array([[0.9, -0.9, 0.3]])
    t = np.array([[1, 0, -1]], dtype=np.int8)
    valid = np.array([[True, True, True]])
    base = pixel_metrics(s, t, valid)
    assert base.n_pixels == 2
    flipped = pixel_metrics(
        np.array([[0.9, -0.9, -1.0]]), np.array([[1, 0, 1]]), np.array([[True, True, False]])
    )
    assert flipped.n_pixels == 2 and flipped.auroc == 1.0
    acc = PixelMetricAccumulator()
    acc.update(np.array([[np.nan, 0.5, -0.5]]), np.array([[1, 1, 0]]))
    assert acc.n_skipped_nonfinite == 1 and acc.compute().n_pixels == 2
    with pytest.raises(ValueError):
        acc.update(np.zeros((1, 3)), np.array([[2, 0, 1]]))


def test_degenerate_cases():
    s = np.array([0.1, 0.2])
    m = pixel_metrics(s, np.array([1, 1]))
    assert m.degenerate and math.isnan(m.auroc) and math.isnan(m.f1)
    assert m.n_positive == 2 and m.n_negative == 0
    d = m.to_dict()
    assert d["auroc"] is None
    json.dumps(d, allow_nan=False)
    acc = PixelMetricAccumulator()
    acc.update(s, np.array([0, 0]))
    with pytest.raises(ValueError, match="positive"):
        acc.compute(strict=True)
    empty = PixelMetricAccumulator()
    empty.update(s, np.array([-1, -1]))
    with pytest.raises(ValueError, match="no evaluated pixels"):
        empty.compute()


def test_streaming_equals_one_shot_and_merge():
    frames = _frames(3, n_frames=5)
    a = PixelMetricAccumulator()
    for f in frames:
        a.update(*f)
    b1, b2 = PixelMetricAccumulator(), PixelMetricAccumulator()
    for f in frames[:2]:
        b1.update(*f)
    for f in frames[2:]:
        b2.update(*f)
    b1.merge(b2)
    assert a.compute().to_dict() == b1.compute().to_dict()


def test_curves_and_to_dict():
    frames = _frames(4, n_frames=2, shape=(100, 100))
    acc = PixelMetricAccumulator(mode="exact", max_curve_points=300)
    for f in frames:
        acc.update(*f)
    m = acc.compute()
    assert m.roc_fpr.size <= 300 and m.pr_recall.size <= 300
    assert m.roc_fpr[0] == 0 and m.roc_tpr[0] == 0 and m.roc_fpr[-1] == 1 and m.roc_tpr[-1] == 1
    assert np.all(np.diff(m.roc_fpr) >= 0) and np.all(np.diff(m.pr_recall) >= 0)
    assert m.pr_precision[0] == 1.0 and m.pr_recall[-1] == 1.0
    d = m.to_dict()
    assert set(d) >= {
        "auroc",
        "ap",
        "f1",
        "fpr",
        "fnr",
        "precision",
        "recall",
        "threshold",
        "n_pixels",
        "n_positive",
        "n_negative",
    }
    assert "roc_fpr" not in d
    json.dumps(d, allow_nan=False)


def test_histogram_error_bounds_shrink_on_a_large_log():
    rng = np.random.default_rng(5)
    acc = PixelMetricAccumulator(bins=8192)
    exact = PixelMetricAccumulator(mode="exact")
    for _ in range(4):
        trav = (rng.random((240, 320)) < 0.6).astype(np.int8)
        score = np.tanh(rng.normal(0.8 * trav - 0.4, 0.5))
        acc.update(score, trav)
        exact.update(score, trav)
    m, e = acc.compute(), exact.compute()
    assert m.auroc_error_bound < 1e-4 and m.ap_error_bound < 1e-3
    assert abs(m.auroc - e.auroc) <= m.auroc_error_bound
    assert abs(m.ap - e.ap) <= m.ap_error_bound
    assert abs(m.f1 - e.f1) < 1e-3
