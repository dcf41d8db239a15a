"""Lethal recall and false-lethal rate at candidate ``lethal_probability`` values, read
from ``vstrong evaluate`` outputs (their 10-bin reliability table, whose edges are the
candidates), so the default is chosen on every evaluated log at once.

    python scripts/lethal_threshold_study.py EVAL_DIR [EVAL_DIR ...]

Each EVAL_DIR is an ``evaluate`` output folder (``metrics.json``), against human labels,
the simulator's labels or geometric truth (``--truth geometric``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

CANDIDATES = (0.3, 0.4, 0.5, 0.6, 0.7)


def rates(metrics: dict, threshold: float) -> tuple[float, float]:
    """(lethal recall, false-lethal rate) at ``threshold`` from the reliability bins."""
    non = trav = non_hi = trav_hi = 0.0
    for b in metrics["reliability"]:
        n = b["count"]
        f = b["nontraversable_fraction"] or 0.0
        non += n * f
        trav += n * (1 - f)
        if b["lo"] >= threshold - 1e-9:
            non_hi += n * f
            trav_hi += n * (1 - f)
    return (non_hi / non if non else float("nan"), trav_hi / trav if trav else float("nan"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", type=Path)
    a = ap.parse_args()
    head = " | ".join(f"{t:g}" for t in CANDIDATES)
    print(f"| evaluation | truth | ECE | recall / false-lethal at {head} |")
    print("|---|---|---|" + "---|" * len(CANDIDATES))
    for folder in a.folders:
        m = json.loads((folder / "metrics.json").read_text())
        cells = " | ".join("{:.3f} / {:.3f}".format(*rates(m, t)) for t in CANDIDATES)
        print(f"| {folder.name} | {m.get('truth', 'labels')} | {m['ece']:.3f} | {cells} |")


if __name__ == "__main__":
    main()
