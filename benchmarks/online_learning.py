"""Cost of online learning beside inference, at 640x480, default model.

    .venv/bin/python benchmarks/online_learning.py [--frames 100] [--threads 2]

Rows (one process, the default V-STRONG model with a random decoder: speed does not depend
on the weights), medians over the frames of a synthetic forest-trail drive:

- ``inference``: the runtime's predictor on one frame (resize, encoder, decoder, cost).
- ``labelling``: the learner's labels of one frame (footprint, occlusion, classical mask
  proposal, samples: ``vstrong.labels.compute_frame_labels``).
- ``encoder features``: the frozen encoder once per labelled frame (cached as float16).
- ``decoder step``: one Adam step of the decoder on a batch of 2 labelled frames.
- ``inference while learning``: processed frames/s of the runtime while the background
  learner labels and steps (thread mode, one intra-op thread at lower priority), the
  drive fed in real time at 10 Hz (``RealTimePacer``). The label horizon is 100 pose
  samples (2 s) so that learning starts early in a short drive.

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from vstrong.labels import FootprintConfig, LabelConfig
    from vstrong.logs import Log
    from vstrong.models.model import TraversabilityModel
    from vstrong.runtime import Runtime
    from vstrong.runtime.online import OnlineConfig, OnlineLearner
    from vstrong.runtime.replay import RealTimePacer, log_source, merged_events, run_loop
    from vstrong.sim import SimConfig, synthesize

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "drive"
        synthesize(SimConfig(frames=args.frames, width=640, height=480), path, progress=False)
        log = Log.open(path)
        torch.manual_seed(0)
        model = TraversabilityModel()
        labels = LabelConfig(footprint=FootprintConfig(horizon=100))
        learner = OnlineLearner(
            model,
            log.meta.T_vehicle_camera,
            OnlineConfig(mode="sync", holdout_every=0, labels=labels, label_stride=1),
            log.meta.vehicle,
            log.ego_mask,
        )
        src = log_source(path)
        frames = list(src.frames())
        pred = learner.predictor
        pred(frames[0].image)  # warm-up
        infer = []
        for f in frames:
            t0 = time.perf_counter()
            pred(f.image)
            infer.append(time.perf_counter() - t0)
        # Sync learner over the drive: labelling, features and steps timed by its stats.
        rt = Runtime(pred, src.T_base_camera)
        run_loop(
            rt,
            merged_events(src, 0.25),
            on_frame=learner.add_frame,
            on_pose=learner.add_pose,
        )
        learner.work()
        s = learner.stats
        # The same drive with the background learner: the runtime's processed rate.
        bg = OnlineLearner(
            TraversabilityModel(),
            log.meta.T_vehicle_camera,
            OnlineConfig(mode="thread", holdout_every=0, labels=labels),
            log.meta.vehicle,
            log.ego_mask,
        )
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
    ms = lambda total, n: f"{1000 * total / n:8.1f} ms" if n else "     n/a"  # noqa: E731
    print(f"{'inference':<28}{1000 * statistics.median(infer):8.1f} ms  (median per frame)")
    print(f"{'labelling':<28}{ms(s.label_s, s.labelled + sum(s.label_skipped.values()))}")
    print(f"{'encoder features':<28}{ms(s.encode_s, s.labelled)}")
    print(f"{'decoder step (batch 2)':<28}{ms(s.step_s, s.steps)}")
    fps = summary.stats.processed / summary.wall_s
    st = summary.stats
    print(
        f"{'inference while learning':<28}{fps:8.1f} frames/s  "
        f"(predict median {summary.percentile('predict', 50) * 1000:.0f} ms; "
        f"{st.processed} of {st.frames_in} frames processed, {st.replaced} replaced; "
        f"{bg.stats.labelled} labelled, {bg.stats.label_dropped} dropped, "
        f"{bg.stats.steps} steps in the background)"
    )


if __name__ == "__main__":
    main()
