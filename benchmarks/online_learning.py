"""Cost of online learning beside inference, at 640x480, default model.

    .venv/bin/python benchmarks/online_learning.py [--frames 100] [--threads 2]
        [--backends torch,openvino]

Rows (one process, the default V-STRONG model with a random decoder: speed does not depend
on the weights), medians over the frames of a synthetic forest-trail drive:

- ``inference``: the runtime's predictor on one frame (resize, encoder, decoder, cost).
- ``labelling``: the learner's labels of one frame (footprint, occlusion, classical mask
  proposal, samples: ``vstrong.labels.compute_frame_labels``).
- ``encoder features``: the learner's frozen-encoder pass of one labelled frame (cached as
  float16): the served predictor's compiled encoder where it has one.
- ``decoder step``: one Adam step of the decoder on a batch of 2 labelled frames.
- ``inference while learning``: processed frames/s of the runtime while the background
  learner labels and steps (thread mode, one intra-op thread at lower priority), the
  drive fed in real time at 10 Hz (``RealTimePacer``), from a start model with a (random)
  z so the model runs from the first frame. The label horizon is 100 pose samples (2 s) so
  that learning starts early in a short drive.

Inference, encoder features and inference while learning run once per encoder backend
of ``--backends`` (default: torch, plus openvino when it is installed; ``OnlineConfig.
backend``), the first two round-robin frame by frame, the real-time drive one backend
after the other; labelling and the decoder step do not depend on it.

Target on 2 cores: inference while learning >= 5 processed frames/s.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

# As the CLI does: idle OpenMP threads sleep instead of spinning, so the learner's thread
# and inference do not burn each other's cores while waiting.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch


def _learner(model, log, labels, mode: str, backend: str):
    """An online learner of ``model`` on the drive's camera, its encoder on ``backend``."""
    from vstrong.runtime.online import OnlineConfig, OnlineLearner

    extra = {"label_stride": 1} if mode == "sync" else {}
    cfg = OnlineConfig(mode=mode, holdout_every=0, labels=labels, backend=backend, **extra)
    return OnlineLearner(model, log.meta.T_vehicle_camera, cfg, log.meta.vehicle, log.ego_mask)


def _round_robin(fns: dict[str, object], frames: list) -> dict[str, float]:
    """Median seconds of ``fn(image)`` per frame for each backend, one frame of every
    backend per round (load from other processes hits them alike)."""
    for fn in fns.values():
        fn(frames[0].image)  # warm-up
    times: dict[str, list[float]] = {b: [] for b in fns}
    for f in frames:
        for b, fn in fns.items():
            t0 = time.perf_counter()
            fn(f.image)
            times[b].append(time.perf_counter() - t0)
    return {b: statistics.median(t) for b, t in times.items()}


def _while_learning(src, log, labels, backend: str) -> str:
    """The drive in real time with the background learner: the runtime's processed rate."""
    from vstrong.models.model import TraversabilityModel
    from vstrong.runtime import Runtime
    from vstrong.runtime.replay import RealTimePacer, merged_events, run_loop

    # A start model with a z, so the runtime runs the model from the first frame (a model
    # without one is served as unknown, which costs nothing, until its first publish).
    model = TraversabilityModel()
    model.update_z(torch.nn.functional.normalize(torch.randn(4, model.dim), dim=1))
    bg = _learner(model, log, labels, "thread", backend)
    rt = Runtime(bg.predictor, src.T_base_camera)
    bg.start()
    try:
        summary = run_loop(
            rt,
            merged_events(src, 0.25),
            on_frame=bg.add_frame,
            on_pose=bg.add_pose,
            pace=RealTimePacer(),
        )
    finally:
        bg.close()
    fps = summary.stats.processed / summary.wall_s
    st = summary.stats
    return (
        f"{fps:8.1f} frames/s  (predict median {summary.percentile('predict', 50) * 1000:.0f} "
        f"ms; {st.processed} of {st.frames_in} frames processed, {st.replaced} replaced; "
        f"{bg.stats.labelled} labelled, {bg.stats.label_dropped} dropped, "
        f"{bg.stats.steps} steps in the background)"
    )


def main() -> None:
    from vstrong.models.backends import available_backends

    installed = [n for n, ok, _ in available_backends() if ok and n != "auto"]
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--backends",
        default=",".join(installed),
        help="encoder backends, side by side (default: torch and those installed)",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    backends = list(dict.fromkeys(b for b in args.backends.split(",") if b))

    from vstrong.inference.files import compiled_line
    from vstrong.labels import FootprintConfig, LabelConfig
    from vstrong.logs import Log
    from vstrong.models.model import TraversabilityModel
    from vstrong.runtime import Runtime
    from vstrong.runtime.replay import log_source, merged_events, run_loop
    from vstrong.sim import SimConfig, synthesize

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "drive"
        synthesize(SimConfig(frames=args.frames, width=640, height=480), path, progress=False)
        log = Log.open(path)
        torch.manual_seed(0)
        model = TraversabilityModel()
        labels = LabelConfig(footprint=FootprintConfig(horizon=100))
        learners = {b: _learner(model, log, labels, "sync", b) for b in backends}
        for lr in learners.values():
            if lr.predictor.encoder_backend is not None:
                print(compiled_line(lr.predictor.encoder_backend))
        src = log_source(path)
        frames = list(src.frames())
        # The served Predictor itself: the OnlinePredictor answers "unknown" without running
        # the model while z is unset (this model's, before its first publish).
        infer = _round_robin({b: lr.predictor.current()[0] for b, lr in learners.items()}, frames)
        encode = _round_robin({b: lr.encoder_features for b, lr in learners.items()}, frames)
        # Sync learner over the drive: labelling and steps (no encoder) timed by its stats.
        learner = learners[backends[0]]
        rt = Runtime(learner.predictor, src.T_base_camera)
        run_loop(
            rt,
            merged_events(src, 0.25),
            on_frame=learner.add_frame,
            on_pose=learner.add_pose,
        )
        learner.work()
        s = learner.stats
        # The same drive with the background learner, once per backend.
        bg = {b: _while_learning(src, log, labels, b) for b in backends}
    ms = lambda total, n: f"{1000 * total / n:8.1f} ms" if n else "     n/a"  # noqa: E731

    def ratio(d: dict[str, float], b: str) -> str:
        return (
            f"  ({d['torch'] / d[b]:.2f}x torch's speed)" if "torch" in d and b != "torch" else ""
        )

    print(f"{'row':<28}{'backend':>9}")
    for b in backends:
        print(f"{'inference':<28}{b:>9}{1000 * infer[b]:8.1f} ms  (median){ratio(infer, b)}")
    print(f"{'labelling':<28}{'':>9}{ms(s.label_s, s.labelled + sum(s.label_skipped.values()))}")
    for b in backends:
        print(f"{'encoder features':<28}{b:>9}{1000 * encode[b]:8.1f} ms{ratio(encode, b)}")
    print(f"{'decoder step (batch 2)':<28}{'':>9}{ms(s.step_s, s.steps)}")
    for b in backends:
        print(f"{'inference while learning':<28}{b:>9}{bg[b]}")


if __name__ == "__main__":
    main()
