import json
import math

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, precision_recall_curve, roc_auc_score

from vstrong.evaluation import (
    CalibrationAccumulator,
    PixelMetricAccumulator,
    calibration_metrics,
    expected_calibration_error,
    pixel_metrics,
)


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


# --- Calibration --------------------------------------------------------------------------


def _cal_frames(seed: int, n_frames: int = 4, shape=(30, 40)):
    """Frames of (cost, traversability, valid, class ids) with NaN costs, ignored and
    masked pixels; class ids 2, 3 traversable, 10, 11 non-traversable, 0 ignored."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_frames):
        ids = rng.choice([0, 2, 3, 10, 11], size=shape, p=[0.1, 0.3, 0.2, 0.25, 0.15])
        trav = np.where(ids == 0, -1, np.where(ids < 10, 1, 0)).astype(np.int8)
        cost = np.clip(rng.normal(0.3 + 0.4 * (trav == 0), 0.25, size=shape), 0, 1)
        cost[rng.random(shape) < 0.03] = np.nan
        cost[0, :3] = (0.0, 1.0, 0.5)  # the end bins and a threshold exactly
        valid = rng.random(shape) > 0.05
        out.append((cost, trav, valid, ids.astype(np.uint16)))
    return out


def _naive_calibration(frames, lethal_probability: float = 0.5, bins: int = 10) -> dict:
    """The definitions in plain numpy over every pixel at once (no histograms)."""
    keep = [(t >= 0) & v & np.isfinite(c) for c, t, v, _ in frames]
    c = np.concatenate([f[0][k] for f, k in zip(frames, keep, strict=True)])
    non = np.concatenate([f[1][k] for f, k in zip(frames, keep, strict=True)]) == 0
    ids = np.concatenate([f[3][k] for f, k in zip(frames, keep, strict=True)])
    b = np.minimum(np.floor(c * bins).astype(int), bins - 1)
    ece = 0.0
    rel = []
    for j in range(bins):
        m = b == j
        if m.any():
            ece += m.sum() / c.size * abs(c[m].mean() - non[m].mean())
            rel.append((int(m.sum()), c[m].mean(), non[m].mean()))
        else:
            rel.append((0, None, None))
    tr = ~non
    return {
        "ece": ece,
        "reliability": rel,
        "lethal_recall": np.mean(c[non] >= lethal_probability),
        "false_lethal_rate": np.mean(c[tr] >= lethal_probability),
        "traversable_cost_le_0p2": np.mean(c[tr] <= 0.2),
        "traversable_cost_ge_0p5": np.mean(c[tr] >= 0.5),
        "nontraversable_cost_ge_0p5": np.mean(c[non] >= 0.5),
        "class_mean_cost": {int(i): c[ids == i].mean() for i in np.unique(ids)},
        "class_lethal": {
            int(i): np.mean(c[ids == i] >= lethal_probability) for i in np.unique(ids)
        },
        "n": c.size,
    }


@pytest.mark.parametrize(("lethal_probability", "bins"), [(0.5, 10), (0.37, 7), (0.8, 20)])
def test_calibration_streaming_equals_naive_reference(lethal_probability, bins):
    frames = _cal_frames(7)
    acc = CalibrationAccumulator(lethal_probability, bins, {2: "trail", 10: "bush"})
    for f in frames:
        acc.update(*f[:3], class_ids=f[3])
    m = acc.compute()
    ref = _naive_calibration(frames, lethal_probability, bins)
    assert m.n_pixels == ref["n"] and acc.fine_bins % bins == 0 and acc.fine_bins >= 1000
    assert acc.n_skipped_nonfinite > 0
    assert abs(m.ece - ref["ece"]) < 1e-12
    for name in (
        "lethal_recall",
        "false_lethal_rate",
        "traversable_cost_le_0p2",
        "traversable_cost_ge_0p5",
        "nontraversable_cost_ge_0p5",
    ):
        assert getattr(m, name) == pytest.approx(ref[name], abs=1e-15), name
    d = m.to_dict()
    assert len(d["reliability"]) == bins
    for got, (n, mean, frac) in zip(d["reliability"], ref["reliability"], strict=True):
        assert got["count"] == n
        if n:
            assert abs(got["mean_cost"] - mean) < 1e-12
            assert abs(got["nontraversable_fraction"] - frac) < 1e-12
        else:
            assert got["mean_cost"] is None and got["nontraversable_fraction"] is None
    assert d["reliability"][0]["lo"] == 0.0 and d["reliability"][-1]["hi"] == 1.0
    # Per class: the ids present (0 is ignored, so absent), named where a name is known.
    assert [c.id for c in m.classes] == [2, 3, 10, 11]
    assert set(d["class_mean_cost"]) == {"trail", "3", "bush", "11"}
    for c in m.classes:
        assert abs(c.mean_cost - ref["class_mean_cost"][c.id]) < 1e-12
        assert abs(c.lethal_share - ref["class_lethal"][c.id]) < 1e-15
        assert c.ground_truth == ("traversable" if c.id < 10 else "non_traversable")
    assert sum(c.pixels for c in m.classes) == m.n_pixels
    json.dumps(d, allow_nan=False)


def _assert_close(a, b, path="") -> None:
    """Nested JSON-like values equal, floats to 1e-12."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _assert_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert b == pytest.approx(a, abs=1e-12), path
    else:
        assert a == b, path


def test_calibration_streaming_equals_one_shot_and_merge():
    frames = _cal_frames(8, n_frames=5)
    a = CalibrationAccumulator()
    for f in frames:
        a.update(*f[:3], class_ids=f[3])
    b1, b2 = CalibrationAccumulator(), CalibrationAccumulator()
    for f in frames[:2]:
        b1.update(*f[:3], class_ids=f[3])
    for f in frames[2:]:
        b2.update(*f[:3], class_ids=f[3])
    b1.merge(b2)
    # Equal up to the order of float additions in the cost sums.
    _assert_close(a.compute().to_dict(), b1.compute().to_dict())
    one = calibration_metrics(
        np.stack([f[0] for f in frames]),
        np.stack([f[1] for f in frames]),
        np.stack([f[2] for f in frames]),
        np.stack([f[3] for f in frames]),
    )
    _assert_close(one.to_dict(), a.compute().to_dict())
    with pytest.raises(ValueError, match="same settings"):
        a.merge(CalibrationAccumulator(ece_bins=5))


def test_ece_known_answers():
    # A constant cost 0.5 on ground that is 30 % non-traversable: |0.5 - 0.3| = 0.2.
    trav = np.array([0] * 30 + [1] * 70, dtype=np.int8)
    m = calibration_metrics(np.full(100, 0.5), trav)
    assert abs(m.ece - 0.2) < 1e-12
    assert m.lethal_recall == 1.0 and m.false_lethal_rate == 1.0
    assert m.traversable_cost_le_0p2 == 0.0 and m.nontraversable_cost_ge_0p5 == 1.0
    # Perfectly calibrated: in each bin a fraction c of the pixels given cost c is
    # non-traversable.
    costs, labels = [], []
    for c in np.arange(0.05, 1.0, 0.1):
        n_non = round(c * 200)
        costs += [c] * 200
        labels += [0] * n_non + [1] * (200 - n_non)
    m = calibration_metrics(np.array(costs), np.array(labels, dtype=np.int8))
    assert m.ece < 1e-12
    assert np.allclose(m.bin_mean_cost, m.bin_nontraversable)
    assert m.bin_count.tolist() == [200] * 10
    # Calibrated in distribution: non-traversable with probability equal to the cost.
    rng = np.random.default_rng(0)
    c = rng.random(400_000)
    t = (rng.random(c.size) >= c).astype(np.int8)  # traversable with probability 1 - c
    assert calibration_metrics(c, t).ece < 0.01
    # A perfect ranking is not calibration: cost 0.9 on non-traversable and 0.1 on
    # traversable pixels is 0.1 away from the observed 100 % / 0 % in both bins.
    m = calibration_metrics(np.array([0.9, 0.9, 0.1, 0.1]), np.array([0, 0, 1, 1]))
    assert abs(m.ece - 0.1) < 1e-12
    assert math.isnan(expected_calibration_error(np.zeros(2), np.full(2, np.nan), np.zeros(2)))


def test_calibration_thresholds_known_answer():
    cost = np.array([0.0, 0.2, 0.3, 0.5, 0.7, 0.49, 0.5, 1.0])
    trav = np.array([1, 1, 1, 1, 1, 0, 0, 0], dtype=np.int8)
    m = calibration_metrics(cost, trav, lethal_probability=0.7)
    assert m.traversable_cost_le_0p2 == 2 / 5  # <= is inclusive
    assert m.traversable_cost_ge_0p5 == 2 / 5  # >= is inclusive
    assert m.nontraversable_cost_ge_0p5 == 2 / 3
    assert m.lethal_recall == 1 / 3 and m.false_lethal_rate == 1 / 5


def test_calibration_excludes_nan_ignored_and_masked_pixels():
    cost = np.array([[0.1, 0.9, 0.4]])
    trav = np.array([[1, 0, 1]], dtype=np.int8)
    base = calibration_metrics(cost, trav).to_dict()
    # The same pixels plus a NaN cost, an ignored pixel and a masked one, each with a
    # cost that would change every figure if it were counted.
    acc = CalibrationAccumulator()
    acc.update(
        np.array([[0.1, 0.9, 0.4, np.nan, 0.99, 0.99]]),
        np.array([[1, 0, 1, 1, -1, 1]], dtype=np.int8),
        valid=np.array([[True, True, True, True, True, False]]),
        class_ids=np.array([[2, 10, 2, 2, 0, 2]]),
    )
    got = acc.compute().to_dict()
    assert acc.n_skipped_nonfinite == 1
    for k in ("ece", "lethal_recall", "false_lethal_rate", "traversable_cost_ge_0p5"):
        assert got[k] == base[k], k
    assert got["calibration_n_pixels"] == 3
    assert got["class_mean_cost"] == pytest.approx({"2": 0.25, "10": 0.9})


def test_calibration_degenerate_and_bad_input():
    only_trav = calibration_metrics(np.array([0.1, 0.3]), np.array([1, 1])).to_dict()
    assert only_trav["lethal_recall"] is None and only_trav["nontraversable_cost_ge_0p5"] is None
    assert only_trav["false_lethal_rate"] == 0.0 and only_trav["ece"] == pytest.approx(0.2)
    json.dumps(only_trav, allow_nan=False)
    with pytest.raises(ValueError, match="no evaluated pixels"):
        calibration_metrics(np.array([0.1]), np.array([-1]))
    # The costmap's own check (vstrong.costmap.levels): a bool or a string is no number.
    for bad in (0.0, 1.5, float("nan"), -0.2, True, "0.5"):
        with pytest.raises(ValueError, match=r"lethal_probability must be a number in \(0, 1\]"):
            CalibrationAccumulator(lethal_probability=bad)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="ece_bins"):
            CalibrationAccumulator(ece_bins=bad)
    acc = CalibrationAccumulator()
    with pytest.raises(ValueError, match="traversability"):
        acc.update(np.zeros((1, 2)), np.array([[2, 1]]))
    with pytest.raises(ValueError, match="class ids"):
        acc.update(np.zeros((1, 2)), np.array([[1, 1]]), class_ids=np.array([[1, -1]]))


def test_calibration_clips_costs_and_duplicate_names_stay_apart():
    m = calibration_metrics(
        np.array([-0.5, 1.5, 0.5, 0.5]),
        np.array([1, 0, 1, 0]),
        class_ids=np.array([3, 4, 3, 4]),
        class_names={3: "rock", 4: "rock"},
    )
    assert m.bin_count[0] == 1 and m.bin_count[-1] == 1  # clipped into the end bins
    assert m.to_dict()["class_mean_cost"] == {"rock#3": 0.25, "rock#4": 0.75}


def test_calibration_memory_does_not_grow_with_pixels():
    acc = CalibrationAccumulator()
    frame = _cal_frames(9, n_frames=1)[0]
    acc.update(*frame[:3], class_ids=frame[3])
    sizes = [a.nbytes for a in vars(acc).values() if isinstance(a, np.ndarray)]
    for _ in range(5):
        acc.update(*frame[:3], class_ids=frame[3])
    assert [a.nbytes for a in vars(acc).values() if isinstance(a, np.ndarray)] == sizes
