"""``vstrong experiment paper``, ``online``, ``real`` and ``rig``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from vstrong.experiments import PaperConfig, run_paper
from vstrong.experiments.online import OnlineExperimentConfig
from vstrong.experiments.real import RealConfig, run_real
from vstrong.experiments.rig import RigExperimentConfig


def _print_tables(out: Path, result: dict) -> int:
    """Print an experiment's tables.md and where its pages are; the command's exit code."""
    print((out / "tables.md").read_text())
    print(f"tables: {out / 'tables.md'}  page: {out / 'index.html'}  ({result['seconds']:.0f} s)")
    return 0


def paper(
    out: Path,
    quick: bool = False,
    config: PaperConfig = PaperConfig(),  # noqa: B008 - tyro reads the default as flags
    quiet: bool = False,
) -> int:
    """Run the V-STRONG paper's experiments on the synthetic biomes.

    Table I (pixel metrics per method and biome), Table II (collision rate), Table III
    (in-domain vs zero-shot vs few-shot from forest-trail), Table IV (mask ablation), the
    spread of V-STRONG's AUROC over training seeds, V-STRONG's in-domain uncertainty per
    biome and the novel-obstacle table (the forest-trail model on --config.novel-biomes:
    its uncertainty's AUROC for the obstacle kinds it never saw, and MPPI with each
    costmap uncertainty policy), written as tables.md, tables.json and index.html
    (linking every evaluation report) into --out. About 40 minutes on 2 cores; --quick
    takes a few minutes. Interrupted runs resume from what is cached in --out; a stage
    whose settings changed (a --quick run followed by a full one) is recomputed.

    Args:
        out: output folder.
        quick: small logs and few planning runs (a few minutes): sets
            --config.train-frames 40, --config.test-frames 20, --config.planning-runs 3,
            --config.novel-planning-runs 4 and --config.seeds 0, overriding those five;
            every other --config field is used.
        config: sizes of the experiment.
        quiet: no progress output.
    """
    cfg = PaperConfig.quick(config) if quick else config
    result = run_paper(out, cfg, progress=not quiet)
    return _print_tables(out, result)


def online(
    out: Path,
    quick: bool = False,
    config: OnlineExperimentConfig = OnlineExperimentConfig(),  # noqa: B008 - tyro flags
    backend: Literal["auto", "torch", "openvino"] | None = None,
    quiet: bool = False,
) -> int:
    """Learn online on synthetic drives: held-out AUROC against seconds of driving.

    Curves for the forest-trail model driving desert and grass-hills and for a model from
    nothing driving forest-trail, each scored every --config.score-every-s seconds on a
    held-out world of the same biome, beside the offline zero-shot, few-shot and in-domain
    numbers; tables.md, tables.json and index.html (with the plot) in --out. The default
    run drives in real time (about 15 minutes on a quiet 2-core machine, docs/online.md);
    --quick processes every frame of tiny drives in well under a minute.

    Args:
        out: output folder.
        quick: tiny images and drives, every frame processed (for tests); sets only the
            --config fields left at their defaults (any --config value given is kept).
        config: sizes of the experiment.
        backend: who runs the frozen encoder of the drives and of the scoring: auto
            (openvino for a V-STRONG model on the CPU when it is installed, else torch;
            VSTRONG_ENCODER_BACKEND pins it), torch, or openvino (compiled once for this
            CPU and cached; pip install 'vstrong[openvino]'); overrides
            --config.online.backend (default auto).
        quiet: no progress output.
    """
    from vstrong.experiments.online import run_online

    cfg = OnlineExperimentConfig.quick(config) if quick else config
    if backend is not None:
        cfg = dataclasses.replace(cfg, online=dataclasses.replace(cfg.online, backend=backend))
    result = run_online(out, cfg, progress=not quiet)
    return _print_tables(out, result)


def real(
    data: Path,
    out: Path,
    config: RealConfig = RealConfig(),  # noqa: B008 - tyro reads the default as flags
    quiet: bool = False,
) -> int:
    """Measure labels and models on real frames, with human labels or with LiDAR only.

    Every frame folder under DATA (default: every one that has LiDAR) in the RELLIS-3D
    example layout (frameNNNNNN-S_MS.jpg, its label-id .png, the scan NNNNNN.bin,
    camera_info.txt, transforms.yaml, a KITTI pose file with a future path) or the
    monoforce layout (images/<sec>_<nsec>_<camera>.png, calibration/, clouds/, poses/;
    each camera one frame; FOLDER/CAMERA picks one) is imported as a one-frame log. On
    labelled frames: trajectory and proposer mask quality against the human labels, the
    AUROC / AP and calibrated-cost figures (ECE, lethal rates, per-class shares at cost >=
    0.5) of V-STRONG trained on that frame for each mask weight, of any
    --config.checkpoints (models trained elsewhere, e.g. demo-out/run) and of the
    row-index reference. On every frame: the same models scored against the geometric
    truth of its LiDAR (frames without labels train V-STRONG on their own drive where the
    future path is in view), and on labelled frames how far that truth agrees with the
    human labels. For models with an uncertainty (a feature memory): its mean and share
    >= 0.5, its AUROC for the cost's errors, and its mean per class and per group (ground,
    person, bush, other obstacles; geometric ground and obstacles). Writes tables.md,
    results.json and per labelled frame scores.png (each model's score and uncertainty)
    to OUT. About 4 minutes per trained frame on 2 cores; reruns reuse a frame's log and
    trained models while what makes them (the frame's files, the import size, the
    training settings) is the same.

    Args:
        data: folder holding the frame folders.
        out: output folder.
        config: frames, import size, horizon, epochs, mask weights, extra checkpoints.
        quiet: no progress output.
    """
    result = run_real(data, out, config, progress=not quiet)
    print((out / "tables.md").read_text())
    print(f"results: {out / 'results.json'}  ({result['seconds']:.0f} s)")
    return 0


def rig(
    out: Path,
    quick: bool = False,
    config: RigExperimentConfig = RigExperimentConfig(),  # noqa: B008 - tyro reads the default as flags
    quiet: bool = False,
) -> int:
    """What a camera rig buys over the front camera alone, on a synthetic off-trail drive.

    A rig log (--config.cameras, default ring4: front, left, right, rear) of
    --config.biome is synthesised for training and, on another world, for testing. One
    V-STRONG model is trained on every camera (and one on the front camera alone) and
    evaluated per camera on the test world; the BEV coverage within
    --config.coverage-radius-m of the robot after one frame group is measured for each
    camera and for the rig; MPPI plans from the same start frames on the front camera's
    costmap and on the rig's fused costmap. Writes tables.md, tables.json and index.html
    (linking every evaluation report) into --out; stages are cached there like
    experiment paper's. About 20 minutes on 2 cores; --quick takes a few minutes.

    Args:
        out: output folder.
        quick: tiny drives and images, two planning runs (for tests and a first look).
        config: sizes of the experiment.
        quiet: no progress output.
    """
    from vstrong.experiments.rig import run_rig

    cfg = RigExperimentConfig.quick(config) if quick else config
    result = run_rig(out, cfg, progress=not quiet)
    return _print_tables(out, result)
