"""Geometric truth against human labels: the figures of docs/labels.md, "Geometric truth".

Imports the real RELLIS-3D frame (or any real-frame folder with labels) as
``vstrong experiment real`` does, computes the geometric truth of its frame
(``vstrong.labels.frame_geometric_truth``, default thresholds unless ``--set`` changes
them) and prints, on the pixels the human labels judge (traversable or not; sky and void
are not judged):

- agreement: the share of the truth's ground + obstacle pixels whose label agrees
  (ground -> traversable, obstacle -> non-traversable), and each class's own share;
- ignored: the share of the judged pixels the truth leaves out;
- the per-class table (pixels, % ground, % obstacle, % ignored) in Markdown.

With ``--sim BIOME`` it scores small synthetic logs against the simulator's own labels the
same way (12 frames at 96x72, the test fixture's size), with ``--log DIR`` any labelled log.

    python scripts/geometric_truth_check.py
    python scripts/geometric_truth_check.py --sim forest-trail desert grass-hills
    python scripts/geometric_truth_check.py --set ground_tol=0.15 --set percentile=10
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from vstrong.labels import (
    GROUND,
    IGNORED,
    OBSTACLE,
    GeometricTruthConfig,
    TruthAgreement,
    frame_geometric_truth,
    truth_agreement,
)
from vstrong.logs import Log

DATA = Path("/work/shared/data")


def parse_config(items: list[str]) -> GeometricTruthConfig:
    """``key=value`` overrides of the defaults, typed by the default's type."""
    base = GeometricTruthConfig()
    kinds = {f.name: type(getattr(base, f.name)) for f in dataclasses.fields(base)}
    changes: dict[str, object] = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in kinds:
            raise SystemExit(f"--set {item}: no such field (fields: {', '.join(kinds)})")
        kind = kinds[key]
        changes[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    cfg = dataclasses.replace(base, **changes)
    cfg.validate("--set")
    return cfg


def score_log(log: Log, cfg: GeometricTruthConfig) -> tuple[TruthAgreement, dict, float]:
    """Agreement over every frame, per-class counts and the last frame's seconds."""
    total = None
    per_class: dict[int, np.ndarray] = {}
    seconds = 0.0
    for i in range(len(log)):
        t0 = time.perf_counter()
        truth = frame_geometric_truth(log, i, cfg)
        seconds = time.perf_counter() - t0
        label_ids = log.load_label(i)
        a = truth_agreement(truth.label, log.meta.ontology.traversability(label_ids))
        total = a if total is None else total + a
        for cid in np.unique(label_ids):
            m = label_ids == cid
            counts = [(truth.label[m] == v).sum() for v in (GROUND, OBSTACLE, IGNORED)]
            per_class[int(cid)] = per_class.get(int(cid), 0) + np.array(counts)
    assert total is not None
    return total, per_class, seconds


def summary(name: str, a: TruthAgreement) -> str:
    return (
        f"{name}: agreement {a.agreement:.4f} of {a.ground + a.obstacle} non-ignored pixels "
        f"(ground -> traversable {a.ground_precision:.4f} of {a.ground}, obstacle -> "
        f"non-traversable {a.obstacle_precision:.4f} of {a.obstacle}); ignores "
        f"{a.ignored_share:.4f} of the {a.judged} labelled ground + obstacle pixels"
    )


def class_table(log: Log, per_class: dict[int, np.ndarray]) -> str:
    names = {c.id: (c.name, c.traversability) for c in log.meta.ontology.classes}
    lines = [
        "| class | human label | pixels | % ground | % obstacle | % ignored |",
        "|---|---|---|---|---|---|",
    ]
    for cid, c in sorted(per_class.items(), key=lambda kv: -int(kv[1].sum())):
        name, trav = names.get(cid, (f"id {cid}", "ignored"))
        n = int(c.sum())
        pct = " | ".join(f"{100 * v / n:.1f}" for v in c)
        lines.append(f"| {name} | {trav.replace('_', '-')} | {n} | {pct} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DATA, help="real-frame data folder")
    ap.add_argument("--frame", default="rellis3d-example", help="real frame folder ('' none)")
    ap.add_argument("--resize", type=int, nargs=2, default=(640, 400), metavar=("W", "H"))
    ap.add_argument("--sim", nargs="*", default=[], metavar="BIOME", help="synthetic logs")
    ap.add_argument("--log", nargs="*", type=Path, default=[], help="labelled vstrong logs")
    ap.add_argument("--work", type=Path, default=None, help="folder for imported logs")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    cfg = parse_config(args.set)
    work = args.work or Path(tempfile.mkdtemp(prefix="geometric-truth-"))
    logs: list[tuple[str, Log]] = []
    if args.frame:
        from vstrong.experiments.real import find_frames, import_frame

        files = find_frames(args.data, args.frame)[0]
        log, _ = import_frame(files, work / files.name.replace("/", "_"), tuple(args.resize))
        logs.append((files.name, log))
    for biome in args.sim:
        from vstrong.sim import SimConfig, synthesize

        out = work / f"sim-{biome}"
        if not out.exists():
            sim = SimConfig(biome=biome, frames=12, seed=0, width=96, height=72)
            synthesize(sim, out, progress=False)
        logs.append((f"sim {biome} (12 frames, 96x72)", Log.open(out)))
    logs += [(str(p), Log.open(p)) for p in args.log]
    for name, log in logs:
        if not log.has_labels:
            print(f"{name}: no labels, skipped")
            continue
        a, per_class, seconds = score_log(log, cfg)
        t0 = time.perf_counter()
        frame_geometric_truth(log, 0, cfg)  # again: the camera's rays are cached now
        again = time.perf_counter() - t0
        w, h = log.meta.camera.size
        print(summary(name, a))
        print(f"  time per frame at {w}x{h}: {again:.3f} s (the last frame scored {seconds:.3f} s)")
        print(class_table(log, per_class))
        print()


if __name__ == "__main__":
    main()
