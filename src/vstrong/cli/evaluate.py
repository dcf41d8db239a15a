"""``vstrong evaluate``, ``vstrong plan`` and ``vstrong demo``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from vstrong.evaluation.demo import DemoConfig, run_demo
from vstrong.evaluation.evaluate import EvalConfig
from vstrong.evaluation.evaluate import evaluate as evaluate_run
from vstrong.logs.rig import parse_camera_list


def _headline(m: dict) -> str:
    def f(key: str) -> str:
        v = m.get(key)
        return "n/a" if v is None else f"{v:.3f}"

    return (
        f"AUROC {f('auroc')}  AP {f('ap')}  F1 {f('f1')}  ECE {f('ece')}  "
        f"lethal recall {f('lethal_recall')} (cost >= {m['lethal_probability']:g})  "
        f"collision rate {f('collision_rate')}  success rate {f('success_rate')}"
    )


def _truth_lines(m: dict) -> list[str]:
    """What the headline leaves out: the row reference, the geometric truth's frames and
    ignored share, and why the collision protocol did not run."""

    def f(key: str) -> str:
        v = m.get(key)
        return "n/a" if v is None else f"{v:.3f}"

    lines = [
        "row reference (lower in the image = more drivable): "
        f"AUROC {f('row_reference_auroc')}  AP {f('row_reference_ap')}"
    ]
    if m.get("truth") == "geometric":
        skipped = m.get("frames_skipped") or {}
        why = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in skipped.items() if n)
        lines.append(
            f"truth geometric: {m.get('frames_with_truth')} of {m.get('frames_evaluated')} "
            f"frames with truth{f' (skipped: {why})' if why else ''}, "
            f"ignored share {f('truth_ignored_share')}"
        )
    if "uncertainty_error_auroc" in m:
        novel = m.get("novel_classes")
        line = f"uncertainty: errors AUROC {f('uncertainty_error_auroc')}"
        if novel:
            line += f"  novel objects ({', '.join(novel)}) AUROC {f('uncertainty_novel_auroc')}"
        share = f("uncertainty_high_traversable_share")
        lines.append(f"{line}  traversable with uncertainty >= 0.5: {share}")
    if m.get("planning_skipped"):
        lines.append(f"collision protocol skipped: {m['planning_skipped']}")
    return lines


def evaluate(
    checkpoint: Path,
    log: Path,
    out: Path,
    config: EvalConfig = EvalConfig(),  # noqa: B008 - tyro reads the default as flags
    truth: Literal["labels", "geometric"] | None = None,
    backend: Literal["auto", "torch", "openvino"] | None = None,
    cameras: str | None = None,
    quiet: bool = False,
) -> int:
    """Evaluate a trained model on a log, against its ground-truth labels or (--truth
    geometric) against the geometric truth of its depth, for a drive without labels.

    Writes metrics.json (auroc, ap, f1, fpr, fnr, precision, recall, threshold; the
    calibration of the cost read as P(not traversable): ece, lethal_recall,
    false_lethal_rate at --config.costmap.lethal-probability, the level the costmap makes
    lethal and MPPI avoids, reliability bins, mean cost per class; collision_rate,
    success_rate and counts) and report.html (ROC / PR curves, reliability
    diagram, a frame grid, BEV costmaps with the expert path in blue and the MPPI path in
    red) into --out. Beside the model, the row reference (lower in the image = more
    drivable) is scored on the same pixels.

    With --truth geometric each frame's depth (or projected LiDAR) gives the truth: ground
    is traversable, obstacles are not, the band between them (--config.geometry.*
    thresholds), pixels without depth and the ego mask are left out; frames without a
    pose or depth are skipped and counted. Without a BEV map in the log the collision
    protocol is skipped (metrics.json says why).

    Args:
        checkpoint: run folder of the trained model.
        log: log folder with ground-truth labels, or with depth for --truth geometric
            (and a BEV map for the planning protocol).
        out: folder for metrics.json and report.html.
        config: evaluation settings.
        truth: labels (the log's label images) or geometric (each frame's depth);
            overrides --config.truth (default labels).
        backend: who runs the frozen encoder: auto (openvino for a V-STRONG model on the
            CPU when it is installed, else torch; VSTRONG_ENCODER_BACKEND pins it), torch,
            or openvino (compiled once for this CPU and cached; pip install
            'vstrong[openvino]'); overrides --config.backend (default auto).
        cameras: a rig log's cameras to evaluate, separated by commas (default all): the
            pixel figures pool them, metrics.json's "cameras" has each one's, and the
            planner plans on their fused costmap from the first one's frames.
        quiet: no progress bars.
    """
    if truth is not None:
        config = dataclasses.replace(config, truth=truth)
    if backend is not None:
        config = dataclasses.replace(config, backend=backend)
    from vstrong.inference.files import compiled_line

    m = evaluate_run(
        checkpoint,
        log,
        out,
        config,
        progress=not quiet,
        on_compiled=lambda enc: print(compiled_line(enc)),
        cameras=parse_camera_list(cameras),
    )
    print(_headline(m))
    for line in _truth_lines(m):
        print(line)
    for name, cm in (m.get("cameras") or {}).items():
        auroc = "n/a" if cm.get("auroc") is None else f"{cm['auroc']:.3f}"
        print(f"camera {name}: AUROC {auroc}  frames {cm['frames_evaluated']}")
    print(f"report: {out / 'report.html'}")
    return 0


def demo(
    out: Path = Path("demo-out"),
    config: DemoConfig = DemoConfig(),  # noqa: B008 - tyro reads the default as flags
    quiet: bool = False,
) -> int:
    """The main job: synthesise train and validation logs, label, train, evaluate, report.

    Every stage is cached in --out, so an interrupted demo resumes where it stopped.

    Args:
        out: output folder (logs/, run/, eval/report.html).
        config: sizes of the demo.
        quiet: no progress output.
    """
    config.eval.validate("--config.eval")  # before minutes of synthesis and training
    m = run_demo(out, config, progress=not quiet)
    print(_headline(m))
    print(f"report: {out / 'eval' / 'report.html'}   ({m['demo_seconds']:.0f} s)")
    return 0


def plan(
    checkpoint: Path,
    log: Path,
    frame: int,
    out: Path | None = None,
    config: EvalConfig = EvalConfig(),  # noqa: B008 - tyro reads the default as flags
    camera: str | None = None,
) -> int:
    """Predict one frame's BEV costmap and plan over it with MPPI; save a picture.

    The goal is the expert's position --config.planning.goal-distance metres ahead; the
    picture shows the predicted costmap (vehicle frame), ground-truth lethal cells (white),
    the expert path (blue) and the MPPI path (red). Without a ground-truth BEV map in the
    log, whether the path collides is reported as unknown.

    Args:
        checkpoint: run folder of the trained model.
        log: log folder.
        frame: frame position in the log (0 .. frames - 1).
        out: PNG to write (default: plan_<frame>.png in the current folder).
        config: costmap and planner settings.
        camera: for a rig log, the camera whose frame position --frame is (default its
            first); the costmap fuses every camera's frame of that frame group.
    """
    from vstrong.costmap import vehicle_grid
    from vstrong.evaluation.evaluate import EvaluationError, group_views, plan_frame
    from vstrong.inference import Predictor
    from vstrong.logs import Rig
    from vstrong.utils.atomic import atomic_write_bytes

    rig = Rig.open(log)
    lg = rig[camera or rig.names[0]]
    if not 0 <= frame < len(lg):  # before loading the model: a typo should fail at once
        raise EvaluationError(
            f"--frame {frame} is out of range: {lg.root} has {len(lg)} frames, "
            f"valid --frame values are 0..{len(lg) - 1}"
        )
    predictor = Predictor.from_checkpoint(
        checkpoint, autocast=config.autocast, backend=config.backend
    )
    others = group_views(rig, lg.camera_name).get(frame, []) if len(rig) > 1 else []
    r = plan_frame(lg, predictor, frame, config, others=others)
    png = r.picture(
        vehicle_grid(config.costmap), title=f"{lg.root.name} frame {frame}: {r.verdict}"
    )
    out = out or Path(f"plan_{frame}.png")
    atomic_write_bytes(out, png)
    print(
        f"{r.verdict}; path {r.path_length:.1f} m (expert {r.expert_length:.1f} m); picture: {out}"
    )
    return 0
