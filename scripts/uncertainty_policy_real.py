"""The costmap uncertainty policies on the real frames, pixel by pixel.

Usage::

    .venv/bin/python scripts/uncertainty_policy_real.py --real build/real --run demo-out/run

``--real`` is the output folder of ``vstrong experiment real``. The script reads each
imported one-frame log it holds (``<frame>/log`` or ``<frame>/<camera>/log``), predicts it
with ``--run`` (and with the run trained on that frame, ``run-w0.05-s0``, where there is
one) and scores the cost against the frame's geometric truth (its LiDAR). It does this
once as the model gives it (``ignore``) and once after each costmap uncertainty policy,
applied per pixel as the costmap applies it per cell. It prints, per frame and policy:

- lethal recall: the share of obstacle pixels at cost >= lethal_probability;
- false-lethal rate: the share of ground pixels there;
- the mean cost on the ground.

The policy's question on real data is what it takes from the drivable ground.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vstrong.costmap import CostmapConfig
from vstrong.costmap.levels import UNCERTAINTY_POLICIES, apply_uncertainty
from vstrong.inference import Predictor
from vstrong.labels.geometric import GROUND, OBSTACLE, frame_geometric_truth
from vstrong.logs import Log


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", required=True, help="vstrong experiment real's --out")
    ap.add_argument("--run", required=True, help="a checkpoint with a feature memory")
    args = ap.parse_args()
    cfg = CostmapConfig()
    lp = cfg.lethal_probability
    demo = Predictor.from_checkpoint(args.run, backend="torch")
    totals: dict[tuple[str, str], np.ndarray] = {}
    print(f"lethal at cost >= {lp}; cells: lethal recall / false-lethal rate / ground mean cost")
    for log_dir in sorted(Path(args.real).glob("**/log")):
        if not (log_dir / "log.yaml").is_file():
            continue
        frame = log_dir.parent.relative_to(args.real)
        log = Log.open(log_dir)
        try:
            truth = frame_geometric_truth(log, 0).label
        except Exception as e:  # a frame without depth (the sky camera) has no truth
            print(f"{frame}: no geometric truth ({type(e).__name__})")
            continue
        ground, obstacle = truth == GROUND, truth == OBSTACLE
        if not ground.any() or not obstacle.any():
            continue
        models = {"demo": demo}
        own = log_dir.parent / "run-w0.05-s0"
        if (own / "model.yaml").is_file():
            models["this drive"] = Predictor.from_checkpoint(own, backend="torch")
        image = log.load_image(0)
        for name, pred in models.items():
            p = pred(image)
            if p.uncertainty is None:
                continue
            cells = []
            for policy in UNCERTAINTY_POLICIES:
                c = apply_uncertainty(p.cost, p.uncertainty, policy, lp, cfg.uncertainty_threshold)
                # unknown (NaN) counts as not lethal: the planner fills it from around
                lethal = np.nan_to_num(c, nan=0.0) >= lp
                fig = np.array(
                    [lethal[obstacle].mean(), lethal[ground].mean(), np.nanmean(c[ground])]
                )
                totals.setdefault((name, policy), []).append(fig)  # type: ignore[attr-defined]
                cells.append(f"{policy} {fig[0]:.3f} / {fig[1]:.3f} / {fig[2]:.3f}")
            print(f"{frame} [{name}]: " + "; ".join(cells))
    print("mean over frames:")
    for (name, policy), figs in totals.items():
        m = np.mean(figs, axis=0)
        print(
            f"  {name:>10} {policy:>8}: {m[0]:.3f} / {m[1]:.3f} / {m[2]:.3f} ({len(figs)} frames)"
        )


if __name__ == "__main__":
    main()
