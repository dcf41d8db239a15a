"""``vstrong experiment rig``: what a camera rig buys over the front camera alone.

On a synthetic off-trail drive seen by a rig (``ring4``: front, left, right, rear):

- **per camera**: the rig model's pixel metrics on an unseen world, in every camera, beside
  a model trained on the front camera alone and evaluated in every camera (what the side
  and rear cameras' own training frames add), and the labels each camera gets (the share
  of frames with trajectory positives from the future footprint and from the past one);
- **coverage**: the share of the cells within ``coverage_radius_m`` of the robot that one
  frame group makes known (a projected pixel lands in them), front camera alone against
  the whole rig;
- **planning**: MPPI from the same start frames on the costmap of the front camera alone
  and on the rig's fused costmap, judged on the ground-truth map (success and collision
  rates).

Every stage is cached in the output folder like ``experiment paper``'s.
"""

from __future__ import annotations

import dataclasses
import html
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vstrong.costmap import CostmapConfig
from vstrong.evaluation.evaluate import (
    EvalConfig,
    PlanningEvalConfig,
    PlanningView,
    evaluate,
    project_view,
)
from vstrong.evaluation.stages import eval_stage, log_stage, train_stage
from vstrong.geometry import GridSpec
from vstrong.logs import Log, Rig
from vstrong.training import TrainConfig
from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.config import to_plain
from vstrong.utils.progress import progress as progress_bar
from vstrong.utils.stages import Stage

if TYPE_CHECKING:
    from vstrong.sim import SimConfig


@dataclass
class RigExperimentConfig:
    """Sizes of the rig experiment (defaults: about 20 minutes on 2 cores)."""

    biome: str = "grass-hills"
    """An off-trail biome: the driver weaves between obstacles, so the planner meets them
    beside and behind the robot as well as ahead."""
    cameras: str = "ring4"
    """The rig (``vstrong synth --cameras``); its first camera is the front one."""
    train_frames: int = 400
    """Frame groups of the training drive (every camera has a frame in each)."""
    test_frames: int = 60
    width: int = 320
    height: int = 240
    seed: int = 0
    """The training world uses seed, the test world seed + 100."""
    planning_runs: int = 16
    """MPPI runs per costmap (front only, rig), from the same start frames."""
    coverage_radius_m: float = 10.0
    past_horizon_s: float = 4.0
    """The past-footprint variant: a second rig model whose labels also hold the wheel
    track driven in the last this many seconds (``labels.footprint.past_horizon_s``;
    0 skips the variant). The default labels have no past track."""
    front_model: bool = True
    """Also train on the front camera alone and evaluate it in every camera."""
    train: TrainConfig = field(default_factory=TrainConfig)

    @staticmethod
    def quick(base: RigExperimentConfig | None = None) -> RigExperimentConfig:
        """Tiny drives for tests (well under a few minutes)."""
        return dataclasses.replace(base or RigExperimentConfig(), **QUICK_SIZES)


QUICK_SIZES: dict[str, Any] = {
    "train_frames": 16,
    "test_frames": 10,
    "width": 96,
    "height": 72,
    "planning_runs": 2,
}


def coverage_grid(radius_m: float, resolution: float) -> tuple[GridSpec, np.ndarray]:
    """A vehicle-frame grid of ``2 radius`` square centred on the robot and its (rows,
    cols) mask of the cells whose centre lies within ``radius_m``."""
    n = int(np.ceil(2 * radius_m / resolution))
    grid = GridSpec(
        origin=(-n * resolution / 2, -n * resolution / 2), resolution=resolution, shape=(n, n)
    )
    c = grid.cell_centres()
    return grid, np.hypot(c[..., 0], c[..., 1]) <= radius_m


def known_cells(
    views: list[tuple[Log, int]], t: float, grid: GridSpec, config: CostmapConfig
) -> np.ndarray:
    """(rows, cols) bool: the cells of ``grid`` (vehicle frame at time ``t``) that some
    pixel with depth of the ``views`` (camera log, frame position) lands in, through the
    costmap's height band and range; the own vehicle's pixels (ego masks) are left out."""
    known = np.zeros(grid.shape, dtype=bool)
    for lg, j in views:
        T_ref_inv = np.linalg.inv(lg.pose_at(t))
        ones = np.ones(lg.meta.camera.size[::-1], np.float32)
        _, n = project_view(PlanningView(lg, j), [ones], grid, config, T_ref_inv)
        known |= n > 0
    return known


def coverage(rig: Rig, radius_m: float, config: CostmapConfig, progress: bool) -> dict[str, Any]:
    """Mean share of the cells within ``radius_m`` known after one frame group, for the
    first camera alone and for every camera (and each camera alone)."""
    grid, disk = coverage_grid(radius_m, config.resolution)
    first = rig.names[0]
    shares: dict[str, list[float]] = {"rig": [], **{n: [] for n in rig.names}}
    groups = [g for g in rig.groups() if first in g.members]
    for g in progress_bar(groups, desc="coverage", unit="group", enabled=progress, leave=False):
        t = rig[first].records[g.members[first]].timestamp
        per = {c: known_cells([(rig[c], j)], t, grid, config) for c, j in g.members.items()}
        union = np.logical_or.reduce(list(per.values()))
        shares["rig"].append(float(union[disk].mean()))
        for c, k in per.items():
            shares[c].append(float(k[disk].mean()))
    out = {k: float(np.mean(v)) if v else None for k, v in shares.items()}
    front = out[first]
    out["ratio"] = out["rig"] / front if front else None
    out["groups"] = len(groups)
    out["radius_m"] = radius_m
    return out


class _Runner:
    def __init__(self, out: Path, cfg: RigExperimentConfig, progress: bool) -> None:
        self.out, self.cfg, self.progress = out, cfg, progress
        self._logs: dict[str, tuple[Stage, SimConfig]] = {}
        self._runs: dict[Path, Stage] = {}

    def say(self, text: str) -> None:
        if self.progress:
            print(f"[rig] {text}", flush=True)

    def _log_stage(self, split: str) -> tuple[Stage, SimConfig]:
        from vstrong.sim import SimConfig

        if split not in self._logs:
            c = self.cfg
            sim = SimConfig(
                biome=c.biome,
                frames=c.train_frames if split == "train" else c.test_frames,
                seed=c.seed + (0 if split == "train" else 100),
                width=c.width,
                height=c.height,
                cameras=c.cameras,
            )
            self._logs[split] = (log_stage(self.out / "logs" / f"{c.biome}-{split}", sim), sim)
        return self._logs[split]

    def log(self, split: str) -> Path:
        from vstrong.sim import synthesize

        stage, sim = self._log_stage(split)
        if not stage.done():
            self.say(f"synthesising the {split} drive ({sim.frames} groups, {sim.cameras})")
            stage.begin()
            synthesize(sim, stage.folder, overwrite=True, progress=self.progress)
            stage.finish()
        return stage.folder

    def train_config(self, past_s: float = 0.0) -> TrainConfig:
        tc = self.cfg.train
        if past_s <= 0:
            return tc
        fp = dataclasses.replace(tc.labels.footprint, past_horizon_s=past_s)
        return dataclasses.replace(tc, labels=dataclasses.replace(tc.labels, footprint=fp))

    def trained(self, cameras: tuple[str, ...] | None, past_s: float = 0.0) -> Path:
        from vstrong.logs import open_cameras
        from vstrong.methods import train_method

        tag = "rig" if cameras is None else "-".join(cameras)
        tag += f"-past{past_s:g}" if past_s > 0 else ""
        run = self.out / "runs" / f"vstrong-{tag}"
        extra = {"cameras": list(cameras) if cameras else "all"}
        tc = self.train_config(past_s)
        stage = train_stage(run, "vstrong", tc, [self._log_stage("train")[0]], extra)
        self._runs[run] = stage
        if not stage.done():
            self.say(f"training on {'every camera' if cameras is None else ', '.join(cameras)}")
            stage.begin()
            logs = open_cameras([self.log("train")], cameras)
            train_method("vstrong", tc, logs, run, progress=self.progress)
            stage.finish()
        return run

    def evaluated(self, run: Path, name: str, cameras: tuple[str, ...] | None) -> dict[str, Any]:
        config = EvalConfig(
            report_frames=4, planning=PlanningEvalConfig(runs=self.cfg.planning_runs)
        )
        stage = eval_stage(
            self.out / "eval" / name, self._runs[run], self._log_stage("test")[0], config, cameras
        )
        if not stage.done():
            self.say(f"evaluating {name}")
            stage.begin()
            evaluate(run, self.log("test"), stage.folder, config, self.progress, cameras=cameras)
            stage.finish()
        m = json.loads((stage.folder / "metrics.json").read_text())
        m["report"] = str(Path("eval") / name / "report.html")
        return m

    def label_stats(self) -> dict[str, Any]:
        """Per camera of the training drive: the share of frames with future and past
        footprint pixels and each footprint's precision against the true classes, with
        the past-footprint variant's labels (the future part is the default labels')."""
        from vstrong.labels import ensure_labels
        from vstrong.labels.rig import camera_label_stats

        past = max(self.cfg.past_horizon_s, 0.0)
        labels = self.train_config(past).labels
        stage = Stage(
            self.out / "labels",
            {
                "stage": "label-stats",
                "log": self._log_stage("train")[0].key,
                "labels": to_plain(labels),
            },
            outputs=("labels.json",),
        )
        if not stage.done():
            self.say("labelling every camera of the training drive")
            stage.begin()
            rig = Rig.open(self.log("train"))
            stats = {
                lg.camera_name: camera_label_stats(
                    lg, ensure_labels(lg, labels, progress=self.progress)
                )
                for lg in rig
            }
            atomic_write_text(stage.folder / "labels.json", json.dumps(stats, indent=2))
            stage.finish()
        return json.loads((stage.folder / "labels.json").read_text())


def label_shares(run: Path) -> dict[str, Any]:
    """Per camera, from the run's training summary: the frames it trained on (those with
    enough trajectory positives)."""
    summary = json.loads((run / "train_summary.json").read_text())
    return dict(summary.get("cameras") or {})


def run_rig(
    out: str | Path, config: RigExperimentConfig | None = None, progress: bool = True
) -> dict[str, Any]:
    """Run the rig experiment into ``out`` (tables.md, tables.json, index.html)."""
    cfg = config or RigExperimentConfig()
    out = Path(out)
    r = _Runner(out, cfg, progress)
    t0 = time.perf_counter()
    rig_run = r.trained(None)
    test = Rig.open(r.log("test"))
    front = test.names[0]
    result: dict[str, Any] = {
        "cameras": list(test.names),
        "rig_model": r.evaluated(rig_run, "rig-model-all-cameras", None),
        "rig_model_front_only": r.evaluated(rig_run, "rig-model-front-only", (front,)),
        "trained_frames": label_shares(rig_run),
    }
    if cfg.past_horizon_s > 0:
        past_run = r.trained(None, cfg.past_horizon_s)
        result["past_model"] = r.evaluated(past_run, "rig-past-model-all-cameras", None)
        result["trained_frames_past"] = label_shares(past_run)
    if cfg.front_model:
        front_run = r.trained((front,))
        result["front_model"] = r.evaluated(front_run, "front-model-all-cameras", None)
    result["labels"] = r.label_stats()
    cstage = Stage(
        out / "coverage",
        {"stage": "coverage", "log": r._log_stage("test")[0].key, "radius": cfg.coverage_radius_m},
        outputs=("coverage.json",),
    )
    if not cstage.done():
        r.say("measuring BEV coverage")
        cstage.begin()
        cov = coverage(test, cfg.coverage_radius_m, CostmapConfig(), progress)
        atomic_write_text(cstage.folder / "coverage.json", json.dumps(cov, indent=2))
        cstage.finish()
    result["coverage"] = json.loads((cstage.folder / "coverage.json").read_text())
    result["config"] = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    result["seconds"] = round(time.perf_counter() - t0, 1)
    md = render_markdown(result, cfg)
    atomic_write_text(out / "tables.json", json.dumps(result, indent=2, default=str))
    atomic_write_text(out / "tables.md", md)
    atomic_write_text(out / "index.html", render_html(md, result))
    return result


def _f(v: Any) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _n(v: Any) -> str:
    return "n/a" if v is None else f"{v:.0f}"


def _camera_table(result: dict[str, Any]) -> list[str]:
    names = result["cameras"]
    lines = ["## Pixel metrics per camera on the unseen world (AUROC / AP)", ""]
    lines += [
        "| model | " + " | ".join([*names, "pooled"]) + " |",
        "|---|" + "---|" * (len(names) + 1),
    ]
    models = (
        ("rig model (every camera)", "rig_model"),
        ("rig model, past footprint too", "past_model"),
        ("front model", "front_model"),
    )
    for label, key in models:
        m = result.get(key)
        if m is None:
            continue
        cells = [f"{_f(m['cameras'][n]['auroc'])} / {_f(m['cameras'][n]['ap'])}" for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {_f(m['auroc'])} / {_f(m['ap'])} |")
    for what, key in (("rig model", "trained_frames"), ("past variant", "trained_frames_past")):
        frames = result.get(key) or {}
        if frames:
            lines += [
                "",
                f"Training frames with trajectory labels per camera ({what}): "
                + ", ".join(f"{n} {frames.get(n, 0)}" for n in names)
                + f" (of {sum(frames.values())}).",
            ]
    return lines


def _labels_table(result: dict[str, Any], cfg: RigExperimentConfig) -> list[str]:
    stats = result.get("labels") or {}
    lines = [
        f"## Labels per camera, training drive (past footprint: {cfg.past_horizon_s:g} s)",
        "",
        "| camera | frames | with future footprint | with past footprint | future precision "
        "| past precision | future px / frame | past px / frame |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for n in result["cameras"]:
        s = stats.get(n)
        if s is None:
            continue
        lines.append(
            f"| {n} | {s['frames']} | {_f(s['frames_with_future'])} | "
            f"{_f(s['frames_with_past'])} | {_f(s['future_precision'])} | "
            f"{_f(s['past_precision'])} | {_n(s['future_pixels_per_frame'])} | "
            f"{_n(s['past_pixels_per_frame'])} |"
        )
    return lines


def _coverage_table(result: dict[str, Any]) -> list[str]:
    cov = result["coverage"]
    names = result["cameras"]
    lines = [
        f"## BEV coverage: share of the cells within {cov['radius_m']:g} m known after one "
        "frame group",
        "",
        "| " + " | ".join([*names, "rig", "rig / front"]) + " |",
        "|" + "---|" * (len(names) + 2),
        "| "
        + " | ".join([_f(cov.get(n)) for n in names] + [_f(cov["rig"]), _f(cov["ratio"])])
        + " |",
        "",
        f"Over {cov['groups']} frame groups of the test drive.",
    ]
    return lines


def _planning_table(result: dict[str, Any], cfg: RigExperimentConfig) -> list[str]:
    from vstrong.sim.biome import load_biome

    mode = load_biome(cfg.biome).driving.mode.replace("_", "-")
    lines = [
        f"## MPPI on the predicted costmap, {cfg.biome} test drive ({mode}; same start frames)",
        "",
        "| costmap | runs | success rate | collision rate | collisions | blocked |",
        "|---|---|---|---|---|---|",
    ]
    for label, key in (
        ("front camera only", "rig_model_front_only"),
        ("rig (every camera)", "rig_model"),
    ):
        m = result[key]
        lines.append(
            f"| {label} | {m.get('planning_runs')} | {_f(m.get('success_rate'))} | "
            f"{_f(m.get('collision_rate'))} | {m.get('planning_collisions', 'n/a')} | "
            f"{m.get('planning_blocked', 'n/a')} |"
        )
    return lines


def render_markdown(result: dict[str, Any], cfg: RigExperimentConfig) -> str:
    """``tables.md``: per-camera metrics, coverage and planning."""
    sections = [
        [
            f"# vstrong rig experiment ({cfg.biome}, {cfg.cameras}: "
            f"{', '.join(result['cameras'])}; {cfg.train_frames} train / {cfg.test_frames} "
            f"test frame groups at {cfg.width}x{cfg.height})"
        ],
        _camera_table(result),
        _labels_table(result, cfg),
        _coverage_table(result),
        _planning_table(result, cfg),
        [f"Total time: {result['seconds']:.0f} s."],
    ]
    return "\n\n".join("\n".join(lines) for lines in sections) + "\n"


def render_html(md: str, result: dict[str, Any]) -> str:
    reports = sorted(m["report"] for m in result.values() if isinstance(m, dict) and "report" in m)
    links = "".join(f'<li><a href="{html.escape(p)}">{html.escape(p)}</a></li>' for p in reports)
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>vstrong rig experiment</title>"
        "<style>body{font-family:system-ui,sans-serif;margin:24px;max-width:1100px}"
        "pre{background:#f6f6f6;padding:12px;overflow-x:auto}</style></head><body>"
        f"<h1>vstrong rig experiment</h1><pre>{html.escape(md)}</pre>"
        f"<h2>Evaluation reports</h2><ul>{links}</ul></body></html>"
    )


__all__ = ["RigExperimentConfig", "coverage", "coverage_grid", "known_cells", "run_rig"]
