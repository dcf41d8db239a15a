"""Image-to-cost speed: 640x480 uint8 RGB in, 640x480 float32 cost out.

    .venv/bin/python benchmarks/inference_speed.py [--threads 2] [--frames 20] [--compile]
        [--extra-threads 1] [--encoders efficientnet-lite1,efficientnet-lite0]
        [--sizes 320x240,256x192,640x480] [--scales 0,2] [--backends torch,openvino]

Every variant runs through ``vstrong.inference.Predictor`` (resize, normalise, encoder,
decoder, upsampling, score, cost, back to numpy) in one process, one after another, so
the figures are comparable; frames/s is 1 / median frame time. ``--scales`` compares
decoders over every encoder scale (0, the default: strides 8, 16, 32) and over the two
finest (2: the encoder then skips its stride-32 stage). A stage breakdown of the
default configuration follows. The decoder is random-initialised: its speed does not
depend on the weights. ``--encoders`` compares encoders (the first is the one the other
variants use; the others run at the first size and scale, default layout only).
``--backends`` adds the default configuration with its encoder compiled by each other
backend (``Predictor(backend=...)``; the decoder stays torch) to the same round-robin, then
prints torch against each of them side by side: frames/s, the ratio, the compile time of
the first use (or the cache read) and the parity (largest per-pixel cost and score
difference, and the AUROC difference on labels made from the torch cost) on the
astronaut image and synthetic 640x480 images.

On a shared machine where other processes compete for the 2 cores, OpenMP threads that
spin-wait slow each other down badly: compare ``--extra-threads 1`` and run with
``OMP_WAIT_POLICY=PASSIVE`` in the environment (it must be set before torch starts).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from skimage import data

from vstrong.inference import Predictor
from vstrong.models import ModelConfig, TraversabilityModel
from vstrong.models.backends import available_backends
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
from vstrong.models.uncertainty import FeatureMemory, UncertaintyConfig


def camera_image(width: int = 640, height: int = 480) -> np.ndarray:
    """A natural-looking RGB test image (skimage's astronaut photo, resized)."""
    return cv2.resize(data.astronaut(), (width, height), interpolation=cv2.INTER_AREA)


def median_time(fn, frames: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(frames):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def auroc(cost: np.ndarray, positive: np.ndarray) -> float:
    """Rank-based AUROC of ``cost`` ranking ``positive`` pixels above the others (ties
    count half)."""
    from scipy.stats import rankdata

    r = rankdata(cost.ravel())
    pos = positive.ravel()
    n_p, n_n = int(pos.sum()), int((~pos).sum())
    return float((r[pos].sum() - n_p * (n_p + 1) / 2) / (n_p * n_n))


def side_by_side(
    torch_pred: Predictor, others: list, times: dict[str, list[float]], frames: int
) -> None:
    """torch against each other backend: speed from the round-robin ``times``; parity on
    the astronaut image and three synthetic images (random colour blocks + noise)."""
    rng = np.random.default_rng(0)
    imgs = [camera_image()]
    for _ in range(3):
        blocks = rng.integers(0, 256, (12, 16, 3)).astype(np.uint8)
        big = cv2.resize(blocks, (640, 480), interpolation=cv2.INTER_CUBIC)
        imgs.append(np.clip(big + rng.normal(0, 12, big.shape), 0, 255).astype(np.uint8))
    ref = torch_pred(imgs)
    c_t = np.stack([p.cost for p in ref])
    s_t = np.stack([p.score for p in ref])
    # synthetic labels: the torch cost above its median, 15 % flipped
    labels = (c_t > np.median(c_t)) ^ (rng.random(c_t.shape) < 0.15)
    a_t = auroc(c_t, labels)
    print(
        f"\nbackends side by side, default configuration ({len(imgs)} parity images 640x480, "
        f"torch AUROC on synthetic labels {a_t:.4f}):"
    )
    print(
        f"{'backend':>9} {'torch fps':>9} {'fps':>6} {'ratio':>6} "
        f"{'max |dcost|':>11} {'max |dscore|':>12} {'|dAUROC|':>9}"
    )
    t_fps = 1 / statistics.median(times[others[0][1]])
    x = torch_pred.preprocess([imgs[0]])
    model = torch_pred.model
    encoders = {"torch": lambda: model.encode(x, levels=model.decoder.used)}
    for backend, _, blabel, bpred in others:
        fps = 1 / statistics.median(times[blabel])
        out = bpred(imgs)
        c_o = np.stack([p.cost for p in out])
        s_o = np.stack([p.score for p in out])
        print(
            f"{backend:>9} {t_fps:9.1f} {fps:6.1f} {fps / t_fps:6.2f} "
            f"{np.abs(c_o - c_t).max():11.2e} {np.abs(s_o - s_t).max():12.2e} "
            f"{abs(auroc(c_o, labels) - a_t):9.1e}"
        )
        xb = bpred.preprocess([imgs[0]])
        encoders[backend] = lambda bpred=bpred, xb=xb: bpred.encoder_backend(xb)
    # the encoder alone, round-robin too: the part the backend replaces
    enc_times: dict[str, list[float]] = {k: [] for k in encoders}
    for fn in encoders.values():
        fn()
    for _ in range(frames):
        for k, fn in encoders.items():
            t = time.perf_counter()
            fn()
            enc_times[k].append(time.perf_counter() - t)
    med = {k: statistics.median(v) * 1e3 for k, v in enc_times.items()}
    print(
        "encoder alone (median ms): "
        + ", ".join(f"{k} {v:.1f} (x{med['torch'] / v:.2f})" for k, v in med.items())
    )


def _with_memory(
    model: TraversabilityModel, backend: str, img: np.ndarray, label: str, size: int
) -> tuple[str, Predictor]:
    """A copy of ``model`` with a random feature memory of ``size`` entries (its speed
    does not depend on the values) behind ``backend``, warmed up, and its row label."""
    cfg = UncertaintyConfig()
    m = copy.deepcopy(model)
    g = torch.Generator().manual_seed(0)
    weights = [torch.randn(cfg.dim, c, generator=g) * 0.05 for c in m.encoder.meta.channels]
    bank = torch.randn(size, cfg.dim, generator=g)
    m.memory = FeatureMemory(weights, torch.zeros(cfg.dim), bank, 1.0, 2.0)
    pred = Predictor(m, backend=backend)
    for _ in range(3):
        pred(img)
    return label + f"  +uncertainty {size}", pred


def checkpoint_parity(run: str, log_path: str, backends: list[str], frames: int) -> None:
    """Every other backend against torch on a trained checkpoint and the labelled frames
    of a log (the demo's held-out drive): the largest per-pixel cost difference and the
    AUROC of each backend's cost for non-traversable pixels, over up to ``frames`` frames
    spread over the log."""
    from vstrong.evaluation.metrics import PixelMetricAccumulator
    from vstrong.logs import open_log

    log = open_log(log_path)
    ontology = log.meta.ontology
    labelled = [i for i in range(len(log)) if log.load_label(i) is not None]
    picked = [
        labelled[int(k)] for k in np.linspace(0, len(labelled) - 1, min(frames, len(labelled)))
    ]
    preds = {b: Predictor.from_checkpoint(Path(run), backend=b) for b in ["torch", *backends]}
    acc = {b: PixelMetricAccumulator(mode="exact") for b in preds}
    worst = {b: 0.0 for b in preds}
    for i in picked:
        img = log.load_image(i)
        trav = ontology.traversability(log.load_label(i))
        out = {b: p(img) for b, p in preds.items()}
        for b, o in out.items():
            # the accumulator scores "traversable" by a high score: 1 - cost
            acc[b].update((1.0 - o.cost)[None].reshape(1, -1), trav.reshape(1, -1))
            worst[b] = max(worst[b], float(np.nanmax(np.abs(o.cost - out["torch"].cost))))
    aurocs = {b: a.compute().auroc for b, a in acc.items()}
    print(f"\nparity on a trained model: {run} on {len(picked)} labelled frames of {log_path}")
    print(f"{'backend':>9} {'AUROC':>7} {'|dAUROC|':>9} {'max |dcost|':>11}")
    for b in preds:
        print(f"{b:>9} {aurocs[b]:7.4f} {abs(aurocs[b] - aurocs['torch']):9.1e} {worst[b]:11.2e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument(
        "--sizes",
        default="320x240,256x192,640x480",
        help="model input sizes WxH to compare (the image stays 640x480)",
    )
    ap.add_argument(
        "--scales",
        default="0,2",
        help="decoder scales to compare (0: every encoder scale, the default)",
    )
    ap.add_argument(
        "--encoders",
        default=f"{DEFAULT_ENCODER},efficientnet-lite0",
        help="encoders to compare (the first is used for every other variant)",
    )
    ap.add_argument("--compile", action="store_true", help="also measure torch.compile")
    ap.add_argument(
        "--extra-threads",
        type=int,
        default=0,
        help="also measure the default configuration with this many threads",
    )
    ap.add_argument(
        "--backends",
        default=",".join(n for n, ok, _ in available_backends() if ok and n != "auto"),
        help="encoder backends for the default configuration (default: those installed)",
    )
    ap.add_argument(
        "--run",
        default=None,
        help="also check the parity on this trained checkpoint (e.g. demo-out/run) ...",
    )
    ap.add_argument(
        "--log",
        default=None,
        help="... and the labelled frames of this log (e.g. demo-out/logs/val)",
    )
    ap.add_argument(
        "--parity-frames", type=int, default=20, help="frames of --log to check (spread)"
    )
    ap.add_argument(
        "--memory-sizes",
        default=f"{UncertaintyConfig().size},{UncertaintyConfig().size + 512}",
        help="feature-memory entries of the uncertainty rows (default: the trained size, "
        "and that plus the 512 the online learner may add)",
    )
    args = ap.parse_args()
    memory_sizes = [int(v) for v in args.memory_sizes.split(",") if v]
    torch.set_num_threads(args.threads)
    if (args.run is None) != (args.log is None):
        ap.error("--run and --log go together")
    torch.manual_seed(0)
    img = camera_image()
    names = [n for n in args.encoders.split(",") if n]
    encoders = {n: create_encoder(n) for n in dict.fromkeys(names)}
    encoder = encoders[names[0]]
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    print(
        f"image 640x480 uint8 -> cost 640x480 float32, {names[0]}, "
        f"torch {torch.__version__}, threads={torch.get_num_threads()}"
    )
    scales = [int(v) for v in args.scales.split(",")]
    print(
        f"{'encoder':>18} {'model input':>12} {'scales':>6} {'layout':>14} {'dtype':>6} "
        f"{'compile':>8} {'threads':>7} {'backend':>8} {'ms/frame':>9} {'fps':>6}"
    )
    variants = []  # (label, predictor)
    unc_pairs = []  # (backend, label without uncertainty, (label with, predictor with))
    others = []  # (backend, torch label, its label, predictor) of the default configuration
    default = None
    # The first encoder at every size / scale / layout; the others at the first size and
    # scale in the default layout (fp32 and bf16).
    grid = [(names[0], size, sc) for size in sizes for sc in scales]
    grid += [(n, sizes[0], scales[0]) for n in list(encoders)[1:]]
    for name, (W, H), sc in grid:
        encoder = encoders[name]
        cfg = ModelConfig(encoder=name, input_width=W, input_height=H)
        cfg = dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, scales=sc))
        model = TraversabilityModel(cfg, encoder=encoder)
        model.update_z(F.normalize(torch.randn(8, model.dim), dim=1))
        nt = args.threads
        combos = [(cl, ac, False, nt) for cl in (False, True) for ac in (False, True)]
        if sc != scales[0] or name != names[0]:  # the default layout only
            combos = [(True, False, False, nt), (True, True, False, nt)]
        first = sizes[0] == (W, H) and sc == scales[0] and name == names[0]
        if args.compile and first:
            combos += [(True, False, True, nt), (True, True, True, nt)]
        if args.extra_threads and first:
            combos += [
                (True, False, False, args.extra_threads),
                (True, True, False, args.extra_threads),
            ]
        for cl, ac, comp, threads in combos:
            # each predictor gets its own copy: the memory format is set on the module
            m = copy.deepcopy(model)
            # backend torch pinned: "auto" would compile these with OpenVINO too
            pred = Predictor(m, channels_last=cl, autocast=ac, compile=comp, backend="torch")
            label = (
                f"{name:>18} {f'{W}x{H}':>12} {sc:>6} "
                f"{'channels_last' if cl else 'contiguous':>14} "
                f"{'bf16' if ac else 'fp32':>6} {comp!s:>8} {threads:>7} {'torch':>8}"
            )
            torch.set_num_threads(threads)
            for _ in range(5 if comp else 3):  # warm-up (compile happens here)
                pred(img)
            variants.append((label, pred, threads))
            if (
                (W, H) == (320, 240)
                and name == names[0]
                and sc == scales[0]
                and cl
                and not ac
                and not comp
                and threads == nt
            ):
                default = (m, pred)
                for n in memory_sizes:
                    unc_pairs.append(("torch", label, _with_memory(m, "torch", img, label, n)))
                    variants.append((unc_pairs[-1][2][0], unc_pairs[-1][2][1], threads))
                for backend in [b for b in args.backends.split(",") if b and b != "torch"]:
                    t0 = time.perf_counter()
                    bpred = Predictor(m, backend=backend)
                    enc = bpred.encoder_backend
                    assert enc is not None
                    what = "cache read" if enc.from_cache else "first use: convert"
                    print(
                        f"  {backend}: {what} + compile {enc.compile_seconds:.1f} s "
                        f"(Predictor built in {time.perf_counter() - t0:.1f} s)"
                    )
                    for _ in range(3):
                        bpred(img)
                    blabel = label[:-9] + f" {backend:>8}"
                    variants.append((blabel, bpred, threads))
                    others.append((backend, label, blabel, bpred))
                    for n in memory_sizes:
                        unc_pairs.append(
                            (backend, blabel, _with_memory(m, backend, img, blabel, n))
                        )
                        variants.append((unc_pairs[-1][2][0], unc_pairs[-1][2][1], threads))
    # round-robin: one frame of each variant per round, so load from other processes on a
    # shared machine hits all variants alike; the median over rounds is reported
    times: dict[str, list[float]] = {label: [] for label, _, _ in variants}
    for _ in range(args.frames):
        for label, pred, threads in variants:
            torch.set_num_threads(threads)
            t = time.perf_counter()
            pred(img)
            times[label].append(time.perf_counter() - t)
    for label, _, _ in variants:
        t = statistics.median(times[label])
        print(f"{label} {t * 1e3:9.1f} {1 / t:6.1f}")
    torch.set_num_threads(args.threads)

    if unc_pairs:
        dim = UncertaintyConfig().dim
        print(f"\nuncertainty on (feature memory of N x {dim}) against off, same run:")
        for backend, off, (on, _) in unc_pairs:
            t_off, t_on = statistics.median(times[off]), statistics.median(times[on])
            n = on.rsplit(" ", 1)[-1]
            print(
                f"  {backend:>8} N={n:>5}: {t_off * 1e3:6.1f} -> {t_on * 1e3:6.1f} ms "
                f"(x{t_on / t_off:.3f})"
            )
    if default is not None and others:
        side_by_side(default[1], others, times, args.frames)
    if args.run is not None:
        checkpoint_parity(args.run, args.log, [b for b, *_ in others], args.parity_frames)
    if default is None:
        return
    model, pred = default
    print(f"\nstage breakdown, {names[0]}, 320x240 channels_last fp32 (median ms):")
    with torch.no_grad():
        x = pred.preprocess([img])
        feats = model.encode(x, levels=model.decoder.used)
        raw = model.decode(feats)
        score = model.score_raw(raw, (240, 320))
        stages = {
            "resize + normalise": lambda: pred.preprocess([img]),
            "encoder (the scales the decoder reads)": lambda: model.encode(
                x, levels=model.decoder.used
            ),
            "decoder": lambda: model.decode(feats),
            "score of the unit features at input": lambda: model.score_raw(raw, (240, 320)),
            "  (as 64-channel upsample, normalise, dot)": lambda: model.score(
                F.normalize(
                    F.interpolate(raw, size=(240, 320), mode="bilinear", align_corners=False),
                    dim=1,
                )
            ),
            "upsample score to image + cost + numpy": lambda: pred._to_image_size(
                score, [(480, 640)]
            ),
        }
        for name, fn in stages.items():
            print(f"  {name:<44}{median_time(fn, args.frames) * 1e3:8.1f}")


if __name__ == "__main__":
    main()
