"""How well the feature memory's uncertainty finds unfamiliar things and the model's errors.

    .venv/bin/python scripts/uncertainty_study.py --run demo-out/run \
        --train demo-out/logs/train --familiar demo-out/logs/val --novel /tmp/novel \
        [--sizes 1024,4096] [--dims 32,64] [--weights 0,0.5,1]

``--novel`` (optional) is a log of a world with object kinds the training log never shows
(e.g. ``vstrong synth --biome forest-novel``); its novel pixels are those of classes
absent from the training log's labels. For every memory variant (size x dim, fitted on the training
log's frames, scaled on every 10th frame left out of it) and ambiguity weight it prints:
the AUROC of the uncertainty for novel-object pixels against every other labelled pixel
(all ranges, and within ``--range`` metres, the costmap's reach), the AUROC for the
calibrated cost's errors (the cost on the wrong side of 0.5) on both worlds, and the share
of trail pixels of the familiar world with uncertainty >= 0.5.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
import torch

from vstrong.inference import Predictor
from vstrong.logs import Log, open_log
from vstrong.methods import load_checkpoint
from vstrong.models.uncertainty import UncertaintyConfig, fit_memory


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    from scipy.stats import rankdata

    r = rankdata(score)
    n1, n0 = int(positive.sum()), int((~positive).sum())
    return float((r[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--run", required=True)
    ap.add_argument("--train", required=True)
    ap.add_argument("--familiar", required=True)
    ap.add_argument("--novel", default=None, help="a world with unseen object kinds (optional)")
    ap.add_argument("--sizes", default="1024")
    ap.add_argument("--dims", default="64")
    ap.add_argument("--weights", default="0,0.5,1")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--eval-frames", type=int, default=20)
    ap.add_argument("--range", type=float, default=20.0)
    args = ap.parse_args()
    torch.manual_seed(0)
    model = load_checkpoint(args.run).eval()
    pred = Predictor(model)
    levels = model.decoder.used
    train = open_log(args.train)
    ontology = train.meta.ontology
    held = list(range(5, len(train), 10))
    trained = [i for i in range(len(train)) if i not in held]
    pick = [
        trained[int(k)] for k in np.linspace(0, len(trained) - 1, min(args.frames, len(trained)))
    ]

    def feats(log: Log, i: int) -> list[torch.Tensor]:
        x = pred.preprocess([log.load_image(i)])
        return [f[0] for f in pred._encode(x)]

    train_feats = [feats(train, i) for i in pick]
    ref_feats = [feats(train, i) for i in held]
    seen = set(np.unique(np.concatenate([np.unique(train.load_label(i)) for i in pick])).tolist())

    def frames(path: str) -> tuple[Log, list[int]]:
        log = open_log(path)
        idx = np.linspace(0, len(log) - 1, min(args.eval_frames, len(log))).astype(int)
        return log, list(idx)

    worlds = {"familiar": frames(args.familiar)}
    if args.novel is not None:
        worlds["novel"] = frames(args.novel)
    print(
        f"training classes seen: {sorted(seen)}; memory from {len(pick)} frames, "
        f"scale from {len(held)}"
    )
    for size, dim in itertools.product(
        [int(v) for v in args.sizes.split(",")], [int(v) for v in args.dims.split(",")]
    ):
        cfg = UncertaintyConfig(size=size, dim=dim, candidates=max(20000, size))
        model.memory = fit_memory(train_feats, ref_feats, cfg, levels)
        maps = {}
        for name, (log, idx) in worlds.items():
            out = [pred(log.load_image(i)) for i in idx]
            labels = np.stack([log.load_label(i) for i in idx])
            depth = np.stack([log.load_depth(i) for i in idx])
            cost = np.stack([o.cost for o in out])
            # novelty alone: the uncertainty with no ambiguity term
            model.memory.ambiguity_weight = 0.0
            nov = np.stack([pred(log.load_image(i)).uncertainty for i in idx])
            maps[name] = (labels, depth, cost, nov)
        for w in [float(v) for v in args.weights.split(",")]:
            row = [f"size {size:5d} dim {dim:3d} w {w:.2f}"]
            for name, (labels, depth, cost, nov) in maps.items():
                u = 1 - (1 - nov) * (1 - w * (1 - np.abs(2 * cost - 1)))
                trav = ontology.traversability(labels)
                valid = trav >= 0
                err = valid & (((cost >= 0.5) & (trav == 1)) | ((cost < 0.5) & (trav == 0)))
                row.append(f"{name}: err AUROC {auroc(u[valid], err[valid]):.3f}")
                if name == "familiar":
                    trail = labels == ontology.id_of("trail")
                    row.append(f"trail u>=.5 {np.mean(u[trail] >= 0.5):.3f}")
                else:
                    novel = valid & ~np.isin(labels, list(seen))
                    near = valid & (depth <= args.range)
                    row.append(f"novel AUROC {auroc(u[valid], novel[valid]):.3f}")
                    row.append(f"<= {args.range:g} m {auroc(u[near], novel[near]):.3f}")
            print("  ".join(row))


if __name__ == "__main__":
    main()
