"""``vstrong experiment online``: held-out AUROC against seconds of driving while learning.

Three drives on the synthetic biomes, each a long log replayed through the live runtime
with the online learner (:mod:`vstrong.runtime.online`):

(a) the forest-trail model driving desert, (b) the forest-trail model driving grass-hills,
(c) a model from nothing driving forest-trail.

Every ``score_every_s`` seconds of driving the model being served is kept (a reference:
served models are immutable, so keeping one costs nothing); **after** the drive each kept
model is scored on a separate held-out world of the same biome (pixel AUROC, and the
calibrated cost's ECE, lethal recall and false-lethal rate, as ``vstrong evaluate``).
Scoring therefore never competes with the drive for the cores, and the curve is what the
robot had at that second. Beside the curves: the offline zero-shot, few-shot (10 frames,
2 epochs) and in-domain numbers on the same held-out worlds.

With ``realtime`` (the default) the drive is fed at its own stamps, so inference and
learning share a robot's compute budget and the curve depends on the machine; without it
(``--quick``) every frame is processed and the learner works synchronously (the result
does not depend on the machine's speed). Which one was used is in the tables.
"""

from __future__ import annotations

import dataclasses
import html
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vstrong.evaluation.stages import adapt_stage, log_stage, train_stage
from vstrong.experiments.checks import check_positive, check_train
from vstrong.labels import FootprintConfig, LabelConfig
from vstrong.models.model import ModelConfig, TraversabilityModel
from vstrong.runtime.online import OnlineConfig, OnlineLearner
from vstrong.sim import SimConfig
from vstrong.training import TrainConfig
from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.stages import Stage

REPORT_AT_S = (15, 30, 60, 120, 180)
"""Seconds of driving the note's table reports (the nearest scored snapshot at or before)."""

COST_METRICS = ("ece", "lethal_recall", "false_lethal_rate")
"""The calibrated-cost figures reported beside each AUROC, in ``vstrong evaluate``'s
``metrics.json`` names (ECE over 10 bins; lethal at the costmap's ``lethal_probability``)."""

UNCERTAINTY_METRICS = ("uncertainty_ground", "uncertainty_ground_high")
"""The uncertainty on the held-out world's traversable ground: its mean, and the share of
those pixels at uncertainty >= 0.5 (None for a model without a feature memory)."""


@dataclass
class OnlineExperimentConfig:
    """Sizes of the experiment (defaults: the full real-time run, about 14 minutes on a
    quiet 2-core machine; see docs/online.md)."""

    source_biome: str = "forest-trail"
    """The trained model's biome, and the biome of the from-nothing drive."""
    targets: tuple[str, ...] = ("desert", "grass-hills")
    """Biomes the trained model drives into."""
    width: int = 320
    height: int = 240
    train_frames: int = 400
    """Offline training logs (source model, in-domain references), as the paper experiment."""
    test_frames: int = 40
    """Frames of each held-out world."""
    drive_s: float = 121.0
    """Seconds of driving from the trained model (curves a, b)."""
    scratch_drive_s: float = 181.0
    """Seconds of driving from nothing (curve c)."""
    frame_rate: float = 10.0
    """Camera rate of the drives."""
    score_every_s: float = 15.0
    seed: int = 0
    """Train worlds use seed, held-out worlds seed + 100, drives seed + 200."""
    fewshot_frames: int = 10
    fewshot_epochs: int = 2
    in_domain: bool = False
    """Train in-domain reference models on the target biomes here (two more offline
    trainings, about 4 minutes; off by default to keep the run near 15 minutes). With
    ``paper_out`` the paper run's in-domain models are scored either way."""
    realtime: bool = True
    """Drive at the log's own rate with a background learner (else every frame, in sync)."""
    max_rate_hz: float | None = None
    """Cap on the processed frame rate during the drives (None: every frame it can)."""
    train: TrainConfig = field(default_factory=TrainConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    paper_out: Path | None = None
    """Output folder of a finished ``vstrong experiment paper`` run: its trained models
    (runs/vstrong-<biome>, runs/vstrong-<source>-fewshot-<biome>) are reused as the source
    model and the offline references instead of training them again here (saves about
    5 minutes); they are scored on this experiment's held-out worlds all the same."""

    def check(self) -> None:
        """Refuse impossible sizes before any work, naming the flag (a negative drive
        would otherwise fail minutes in, as a simulator frame count)."""
        from vstrong.utils.errors import ConfigError

        for name in ("train_frames", "test_frames", "fewshot_frames", "fewshot_epochs"):
            if getattr(self, name) < 1:
                flag = "--config." + name.replace("_", "-")
                raise ConfigError(f"{flag} must be at least 1, got {getattr(self, name)}")
        for name in ("width", "height"):
            if getattr(self, name) < 16:
                flag = "--config." + name
                raise ConfigError(f"{flag} must be at least 16 pixels, got {getattr(self, name)}")
        for name in ("drive_s", "scratch_drive_s", "frame_rate", "score_every_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                flag = "--config." + name.replace("_", "-")
                raise ConfigError(f"{flag} must be a positive number, got {v}")
        if self.max_rate_hz is not None:
            check_positive(self.max_rate_hz, "--config.max-rate-hz", "a positive number (Hz)")
        # Training and the online learner's labels: refused here, not minutes in (a zero
        # horizon labels nothing; the trainings start after the simulated logs).
        check_train(self.train, "--config.train")
        self.online.labels.footprint.validate("--config.online.labels")

    @staticmethod
    def quick(base: OnlineExperimentConfig | None = None) -> OnlineExperimentConfig:
        """Well under a minute: tiny images and logs, short drives, processed in sync.

        Only the fields ``base`` leaves at their defaults take the quick sizes: a field
        ``base`` sets (``--config.train.labels.footprint.horizon 50`` with ``--quick``) is
        kept, at any depth. A field set to its default value is taken to be unset."""
        quick = OnlineExperimentConfig._quick_sizes()
        if base is None:
            return quick
        return _keep_changed(OnlineExperimentConfig(), base, quick)

    @staticmethod
    def _quick_sizes() -> OnlineExperimentConfig:
        """The defaults with the quick sizes."""
        b = OnlineExperimentConfig()
        labels = LabelConfig(footprint=FootprintConfig(horizon=100))
        train = dataclasses.replace(
            b.train,
            model=dataclasses.replace(b.train.model, input_width=128, input_height=96),
            labels=labels,
            ema_warmup_steps=5,
        )
        online = dataclasses.replace(
            b.online, labels=labels, mode="sync", ema_warmup_steps=5, holdout_every=4
        )
        return dataclasses.replace(
            b,
            width=128,
            height=96,
            train_frames=16,
            test_frames=4,
            drive_s=5.0,
            scratch_drive_s=5.0,
            frame_rate=5.0,
            score_every_s=2.0,
            fewshot_frames=4,
            fewshot_epochs=1,
            realtime=False,
            train=train,
            online=online,
        )


def _keep_changed(default: Any, base: Any, quick: Any) -> Any:
    """``quick`` with every leaf field where ``base`` differs from ``default`` taken from
    ``base`` (nested dataclasses field by field)."""
    changes = {}
    for f in dataclasses.fields(default):
        d, b, q = getattr(default, f.name), getattr(base, f.name), getattr(quick, f.name)
        if dataclasses.is_dataclass(d) and not isinstance(d, type):
            merged = _keep_changed(d, b, q)
            if merged != q:
                changes[f.name] = merged
        elif b != d:
            changes[f.name] = b
    return dataclasses.replace(quick, **changes) if changes else quick


class _Experiment:
    def __init__(self, out: Path, cfg: OnlineExperimentConfig, progress: bool) -> None:
        self.out, self.cfg, self.progress = out, cfg, progress
        self._compiled: dict[tuple[object, ...], Any] = {}
        """Compiled encoders of the scoring predictors, by encoder weights, input size and
        levels: every model here runs the same frozen encoder, compiled once."""

    def say(self, text: str) -> None:
        if self.progress:
            print(f"[online] {text}", flush=True)

    def _log_stage(self, biome: str, kind: str) -> tuple[Stage, SimConfig]:
        """The stage of a synthetic log (OUT/logs, named by what makes it) and its config."""
        cfg = self.cfg
        if kind == "train":
            seed, frames, rate = cfg.seed, cfg.train_frames, 10.0
        elif kind == "test":
            seed, frames, rate = cfg.seed + 100, cfg.test_frames, 10.0
        else:
            dur = cfg.scratch_drive_s if biome == cfg.source_biome else cfg.drive_s
            seed, frames, rate = (
                cfg.seed + 200,
                round(dur * cfg.frame_rate) + 1,
                cfg.frame_rate,
            )
        name = f"{biome}-{kind}-s{seed}-{frames}f-{rate:g}hz-{cfg.width}x{cfg.height}"
        sim = SimConfig(
            biome=biome,
            frames=frames,
            seed=seed,
            width=cfg.width,
            height=cfg.height,
            frame_rate=rate,
        )
        return log_stage(self.out / "logs" / name, sim), sim

    def log(self, biome: str, kind: str) -> Path:
        """A synthetic log, made unless one with the same content key is there."""
        from vstrong.sim import synthesize

        stage, sim = self._log_stage(biome, kind)

        def build() -> None:
            self.say(f"synthesising {stage.folder.name}")
            synthesize(sim, stage.folder, overwrite=True, progress=self.progress)

        stage.ensure(build)
        return stage.folder

    def _train_stage(self, biome: str) -> Stage:
        log = self._log_stage(biome, "train")[0]
        return train_stage(self.out / "runs" / f"vstrong-{biome}", "vstrong", self.cfg.train, [log])

    def trained(self, biome: str) -> Path:
        from vstrong.methods import train_method

        reused = self.paper_run(f"vstrong-{biome}")
        if reused is not None:
            return reused
        stage = self._train_stage(biome)

        def build() -> None:
            logs = [self.log(biome, "train")]
            self.say(f"training vstrong on {biome}")
            train_method("vstrong", self.cfg.train, logs, stage.folder, progress=False)

        stage.ensure(build)
        return stage.folder

    def paper_run(self, name: str) -> Path | None:
        """``<paper_out>/runs/<name>`` when a paper run holds that model."""
        if self.cfg.paper_out is None:
            return None
        run = Path(self.cfg.paper_out) / "runs" / name
        return run if (run / "model.safetensors").is_file() else None

    def fewshot(self, biome: str) -> Path:
        from vstrong.training import adapt

        cfg = self.cfg
        reused = self.paper_run(f"vstrong-{cfg.source_biome}-fewshot-{biome}")
        if reused is not None:
            return reused
        stage = adapt_stage(
            self.out / "runs" / f"vstrong-{cfg.source_biome}-fewshot-{biome}",
            self._train_stage(cfg.source_biome),
            self._log_stage(biome, "train")[0],
            cfg.fewshot_frames,
            cfg.fewshot_epochs,
        )

        def build() -> None:
            source, log = self.trained(cfg.source_biome), self.log(biome, "train")
            self.say(f"few-shot adapting to {biome}")
            adapt(
                source,
                log,
                stage.folder,
                frames=cfg.fewshot_frames,
                epochs=cfg.fewshot_epochs,
                progress=False,
            )

        stage.ensure(build)
        return stage.folder

    def drive(self, biome: str, start: TraversabilityModel) -> dict[str, Any]:
        """Replay the drive log with the learner; the served model at every score time."""
        from vstrong.logs import Log
        from vstrong.runtime import Runtime, RuntimeConfig
        from vstrong.runtime.replay import RealTimePacer, log_source, merged_events, run_loop

        cfg = self.cfg
        path = self.log(biome, "drive")
        log = Log.open(path)
        online = dataclasses.replace(cfg.online, mode="thread" if cfg.realtime else "sync")
        learner = OnlineLearner(
            start, log.meta.T_vehicle_camera, online, log.meta.vehicle, log.ego_mask
        )
        if learner.predictor.encoder_backend is not None:
            from vstrong.inference.files import compiled_line

            self.say(compiled_line(learner.predictor.encoder_backend))
        src = log_source(path)
        runtime = Runtime(
            learner.predictor,
            src.T_base_camera,
            RuntimeConfig(max_rate_hz=cfg.max_rate_hz),
            ego_mask=src.ego_mask,
        )
        t0 = float(log.records[0].timestamp)
        kept: dict[float, TraversabilityModel] = {0.0: learner.snapshot()}
        marks = {0.0: dataclasses.replace(learner.stats)}
        nxt = [cfg.score_every_s]

        def after(frame: Any) -> None:
            if online.mode == "sync":
                learner.work()
            t = frame.stamp - t0
            while t >= nxt[0] - 1e-9:
                kept[round(nxt[0], 3)] = learner.snapshot()
                marks[round(nxt[0], 3)] = dataclasses.replace(learner.stats)
                nxt[0] += cfg.score_every_s

        drive_s = float(log.records[-1].timestamp - t0)
        last = float(log.records[-1].timestamp)
        # The log's poses run on past the last frame (its label horizon); the drive ends at
        # the last frame, so those seconds are not paced through.
        events = (ev for ev in merged_events(src, 0.25) if ev.stamp <= last + 1e-9)
        self.say(f"driving {biome} ({'real time' if cfg.realtime else 'every frame'})")
        learner.start()
        try:
            summary = run_loop(
                runtime,
                events,
                on_frame=learner.add_frame,
                on_pose=learner.add_pose,
                pace=RealTimePacer() if cfg.realtime else None,
                after_frame=after,
            )
        finally:
            learner.close()
        return {
            "models": kept,
            "marks": {t: m.as_dict() for t, m in marks.items()},
            "stats": learner.stats.as_dict(),
            "stats_lines": learner.stats.lines(),
            # Per second of driving (first to last frame): the robot's processed rate in
            # real time; in sync mode the drive is not paced and this is not a rate.
            "processed_fps": summary.stats.processed / max(drive_s, 1e-9),
            "processed": summary.stats.processed,
            "frames": summary.stats.frames_in,
            "wall_s": summary.wall_s,
            "drive_s": drive_s,
            "predict_ms": 1000 * summary.percentile("predict", 50),
            "backend": learner.predictor.backend,
            "learner": learner,
        }

    def score(self, model: Any, biome: str) -> dict[str, float | None]:
        """``model`` on the held-out world of ``biome``, as ``vstrong evaluate`` scores it:
        pixel AUROC of the score and the calibrated cost's :data:`COST_METRICS` (rounded
        to 4 places; None where undefined)."""
        from vstrong.costmap import CostmapConfig
        from vstrong.evaluation.evaluate import EvalConfig
        from vstrong.evaluation.metrics import CalibrationAccumulator, PixelMetricAccumulator
        from vstrong.logs import Log

        log = Log.open(self.log(biome, "test"))
        predictor = self.predictor(model)
        acc = PixelMetricAccumulator()
        cal = CalibrationAccumulator(CostmapConfig().lethal_probability, EvalConfig().ece_bins)
        not_ego = ~log.ego_mask
        u_sum, u_high, u_n = 0.0, 0, 0
        for i in range(len(log)):
            pred = predictor.predict(log.load_image(i))
            trav = log.meta.ontology.traversability(log.load_label(i))
            acc.update(pred.score, trav, not_ego)
            cal.update(pred.cost, trav, valid=not_ego)
            if pred.uncertainty is not None:
                u = pred.uncertainty[(trav == 1) & not_ego]
                u_sum, u_high, u_n = (
                    u_sum + float(u.sum()),
                    u_high + int((u >= 0.5).sum()),
                    u_n + u.size,
                )
        figures = {"auroc": float(acc.compute().auroc)}
        calibration = cal.compute()
        figures |= {k: float(getattr(calibration, k)) for k in COST_METRICS}
        nan = float("nan")
        figures["uncertainty_ground"] = u_sum / u_n if u_n else nan
        figures["uncertainty_ground_high"] = u_high / u_n if u_n else nan
        return {k: None if np.isnan(v) else round(v, 4) for k, v in figures.items()}

    def predictor(self, model: Any) -> Any:
        """A ``Predictor`` of ``model`` on the learner's encoder backend
        (``online.backend``), its encoder compiled once per encoder weights, input size and
        levels and reused for every later model of the experiment."""
        from vstrong.inference import Predictor
        from vstrong.inference.files import compiled_line
        from vstrong.models.backends import encoder_digest, resolve_backend

        backend = resolve_backend(self.cfg.online.backend, model)
        if backend == "torch":
            return Predictor(model, backend="torch")
        key = (encoder_digest(model.encoder), tuple(model.input_size), model.decoder.used)
        if key in self._compiled:
            return Predictor(model, compiled=self._compiled[key])
        predictor = Predictor(model, backend=backend)
        self._compiled[key] = predictor.encoder_backend
        self.say(f"scoring: {compiled_line(predictor.encoder_backend)}")
        return predictor

    def score_run(self, run: Path, biome: str) -> dict[str, float | None]:
        from vstrong.methods import load_checkpoint

        return self.score(load_checkpoint(run), biome)


def _curve(ex: _Experiment, name: str, biome: str, start: TraversabilityModel) -> dict[str, Any]:
    d = ex.drive(biome, start)
    ex.say(f"scoring {len(d['models'])} snapshots of {name} on the held-out {biome} world")
    points = []
    for t, model in sorted(d["models"].items()):
        started = not bool(model.z_initialised)
        figures = (
            dict.fromkeys(("auroc", *COST_METRICS, *UNCERTAINTY_METRICS))
            if started
            else ex.score(model, biome)
        )
        m = d["marks"][t]
        points.append(
            {
                "t": t,
                **figures,
                "labelled": m["labelled"],
                "steps": m["steps"],
                "publishes": m["publishes"],
                # Which cost map the snapshot had: refitted online ("isotonic" with
                # calibrations > 0) or the one it started with.
                "calibration": model.calibration.source,
                "calibrations": m["calibrations"],
            }
        )
    d["learner"].save(ex.out / "models" / name)
    return {
        "biome": biome,
        "points": points,
        "stats": d["stats"],
        "stats_lines": d["stats_lines"],
        "processed_fps": round(d["processed_fps"], 2),
        "processed": d["processed"],
        "frames": d["frames"],
        "wall_s": round(d["wall_s"], 1),
        "drive_s": round(d["drive_s"], 1),
        "predict_ms": round(d["predict_ms"], 1),
        "backend": d["backend"],
    }


def run_online(
    out: str | Path, config: OnlineExperimentConfig | None = None, progress: bool = True
) -> dict[str, Any]:
    """Run the three drives and the offline references into ``out`` (tables.md,
    tables.json, index.html, models/<curve>/ checkpoints of the adapted models)."""
    from vstrong.models.checkpoint import load_model

    cfg = config or OnlineExperimentConfig()
    cfg.check()
    out = Path(out)
    ex = _Experiment(out, cfg, progress)
    t_start = time.perf_counter()
    source_run = ex.trained(cfg.source_biome)
    # Per biome and reference: the AUROC (``offline``) and the calibrated cost's figures
    # (``offline_calibration``, COST_METRICS; None: no such model).
    figures: dict[str, dict[str, dict[str, float | None] | None]] = {}
    for b in cfg.targets:
        figures[b] = {
            "zero-shot": ex.score_run(source_run, b),
            "few-shot": ex.score_run(ex.fewshot(b), b),
            "in-domain": ex.score_run(ex.trained(b), b)
            if cfg.in_domain or ex.paper_run(f"vstrong-{b}") is not None
            else None,
        }
    figures[cfg.source_biome] = {
        "zero-shot": None,
        "few-shot": None,
        "in-domain": ex.score_run(source_run, cfg.source_biome),
    }
    offline = {
        b: {k: None if f is None else f["auroc"] for k, f in per.items()}
        for b, per in figures.items()
    }
    offline_calibration = {
        b: {k: None if f is None else {m: f[m] for m in COST_METRICS} for k, f in per.items()}
        for b, per in figures.items()
    }
    offline_uncertainty = {
        b: {
            k: None if f is None else {m: f.get(m) for m in UNCERTAINTY_METRICS}
            for k, f in per.items()
        }
        for b, per in figures.items()
    }
    curves: dict[str, dict[str, Any]] = {}
    for b in cfg.targets:
        curves[f"{cfg.source_biome}-model-on-{b}"] = _curve(
            ex, f"{cfg.source_biome}-model-on-{b}", b, load_model(source_run)
        )
    import torch

    torch.manual_seed(cfg.train.seed)
    fresh = TraversabilityModel(_model_config(source_run))
    curves[f"from-nothing-on-{cfg.source_biome}"] = _curve(
        ex, f"from-nothing-on-{cfg.source_biome}", cfg.source_biome, fresh
    )
    result = {
        "backend": next(iter(curves.values()))["backend"] if curves else None,
        "curves": curves,
        "offline": offline,
        "offline_calibration": offline_calibration,
        "offline_uncertainty": offline_uncertainty,
        "lethal_probability": _lethal_probability(),
        "realtime": cfg.realtime,
        "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    md = render_markdown(result, cfg)
    atomic_write_text(out / "tables.json", json.dumps(result, indent=2) + "\n")
    atomic_write_text(out / "tables.md", md)
    atomic_write_text(out / "index.html", render_html(md, result))
    return result


def _lethal_probability() -> float:
    from vstrong.costmap import CostmapConfig

    return float(CostmapConfig().lethal_probability)


def _model_config(run: Path) -> ModelConfig:
    from vstrong.models.checkpoint import read_checkpoint

    return read_checkpoint(run)[0]


def at_or_before(points: list[dict[str, Any]], t: float) -> dict[str, Any] | None:
    """The last scored point at or before ``t`` seconds (None: none yet, or past the drive)."""
    if not points or t > points[-1]["t"] + 1e-9:
        return None
    best = None
    for p in points:
        if p["t"] <= t + 1e-9:
            best = p
    return best


def first_reaching(points: list[dict[str, Any]], floor: float) -> float | None:
    """Seconds of driving of the first point whose AUROC is at least ``floor``."""
    for p in points:
        if p["auroc"] is not None and p["auroc"] >= floor:
            return float(p["t"])
    return None


def _f(v: Any) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _seconds(t: float | None) -> str:
    """A time in the table; 0 s (the start already there) is a time, not a missing one."""
    return "never" if t is None else f"{t:g}"


def _cost_cell(figures: dict[str, Any] | None) -> str:
    """ECE / lethal recall / false-lethal rate of a point or reference ("n/a": none)."""
    if not figures or all(figures.get(k) is None for k in COST_METRICS):
        return "n/a"
    return " / ".join(_f(figures.get(k)) for k in COST_METRICS)


def render_markdown(result: dict[str, Any], cfg: OnlineExperimentConfig) -> str:
    """``tables.md``: AUROC at the report times, the offline references, the calibrated
    cost's ECE / lethal recall / false-lethal rate of the same models, cost."""
    times = [t for t in REPORT_AT_S] + [t for t in _all_times(result) if t not in REPORT_AT_S]
    times = sorted(
        {t for t in times if any(at_or_before(c["points"], t) for c in result["curves"].values())}
    )
    mode = (
        "real time (drive fed at its own stamps, background learner)"
        if result["realtime"]
        else "every frame processed, learner in sync (machine-independent)"
    )
    lines = [
        f"# Online learning: held-out AUROC against seconds of driving ({cfg.width}x{cfg.height}, "
        f"{cfg.frame_rate:g} Hz camera)",
        "",
        f"Mode: {mode}. Each snapshot is the model being served at that second, scored after the "
        "drive on a separate held-out world of the same biome."
        + (f" Encoder backend: {result['backend']}." if result.get("backend") else ""),
        "",
        "| drive | start | "
        + " | ".join(f"{t:g} s" for t in times)
        + " | zero-shot | few-shot | in-domain |",
        "|---|---|" + "---|" * (len(times) + 3),
    ]
    for name, c in result["curves"].items():
        off = result["offline"].get(c["biome"], {})
        start = c["points"][0]["auroc"]
        cells = []
        for t in times:
            p = at_or_before(c["points"], t)
            cells.append(_f(p["auroc"]) if p else "")
        lines.append(
            f"| {name} | {_f(start)} | "
            + " | ".join(cells)
            + "".join(f" | {_f(off.get(k))}" for k in ("zero-shot", "few-shot", "in-domain"))
            + " |"
        )
    lines += _cost_table(result, times)
    lines += _uncertainty_table(result, times)
    lines += [
        "",
        "| drive | driven s | wall s | frames | processed | processed frames/s | predict median ms "
        "| labelled | steps | swaps | refused | dropped while behind | s to 0.95 | s to 0.93 |",
        "|---|" + "---|" * 13,
    ]
    for name, c in result["curves"].items():
        s = c["stats"]
        lines.append(
            f"| {name} | {c['drive_s']:.0f} | {c['wall_s']:.0f} | {c['frames']} | {c['processed']} "
            f"| {c['processed_fps']:.1f} | {c['predict_ms']:.0f} | {s['labelled']} | {s['steps']} "
            f"| {s['publishes']} | {s['refused']} | {s['label_dropped']} "
            + "".join(f"| {_seconds(first_reaching(c['points'], a))} " for a in (0.95, 0.93))
            + "|"
        )
    stops = [
        f"- {n}: {c['stats']['stop_reason'] or c['stats']['paused_reason']}"
        for n, c in result["curves"].items()
        if c["stats"]["stop_reason"] or c["stats"]["paused_reason"]
    ]
    if stops:
        lines += ["", "Learning stopped / paused:", *stops]
    lines += ["", f"Total time: {result['seconds']:.0f} s."]
    return "\n".join(lines) + "\n"


def _cost_table(result: dict[str, Any], times: list[float]) -> list[str]:
    """The AUROC table's models again, by their calibrated cost: ECE / lethal recall /
    false-lethal rate on the same held-out worlds, and how often the learner refitted the
    calibration (the served model's at the end of the drive). Empty for a result written
    before these figures were kept."""
    curves = result["curves"]
    if not any(k in p for c in curves.values() for p in c["points"] for k in COST_METRICS):
        return []
    lethal = result.get("lethal_probability")
    at = "the costmap's lethal_probability" + ("" if lethal is None else f" ({lethal:g})")
    lines = [
        "",
        "Calibrated cost of the same models (cost read as P(not traversable)): ECE (10 bins) "
        f"/ lethal recall / false-lethal rate, lethal at {at}; calibration fits are the "
        "learner's refits on its held-back frames (served: the calibration at the end).",
        "",
        "| drive | start | "
        + " | ".join(f"{t:g} s" for t in times)
        + " | zero-shot | few-shot | in-domain | calibration fits (served) |",
        "|---|---|" + "---|" * (len(times) + 4),
    ]
    offline = result.get("offline_calibration", {})
    for name, c in curves.items():
        off = offline.get(c["biome"], {})
        cells = [_cost_cell(c["points"][0])]
        for t in times:
            p = at_or_before(c["points"], t)
            cells.append(_cost_cell(p) if p else "")
        cells += [_cost_cell(off.get(k)) for k in ("zero-shot", "few-shot", "in-domain")]
        s = c["stats"]
        served = (s.get("calibration") or {}).get("source", "as loaded")
        cells.append(f"{s.get('calibrations', 0)} ({served})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _uncertainty_cell(figures: dict[str, Any] | None) -> str:
    """Mean uncertainty on the ground (share >= 0.5); "n/a" without a feature memory."""
    if not figures or figures.get("uncertainty_ground") is None:
        return "n/a"
    return f"{_f(figures['uncertainty_ground'])} ({_f(figures.get('uncertainty_ground_high'))})"


def _uncertainty_table(result: dict[str, Any], times: list[float]) -> list[str]:
    """The uncertainty on each held-out world's traversable ground for the same models,
    and how many driven-over feature cells the learner added to the memory. Empty when no
    model of the run has a memory."""
    curves = result["curves"]
    offline = result.get("offline_uncertainty", {})
    if not any(
        p.get("uncertainty_ground") is not None for c in curves.values() for p in c["points"]
    ):
        return []
    lines = [
        "",
        "Uncertainty of the same models on the held-out world's traversable ground: mean "
        "(share of those pixels at >= 0.5); memory cells: driven-over feature cells the "
        "learner added to the feature memory (n/a: a model without one, e.g. from nothing).",
        "",
        "| drive | start | "
        + " | ".join(f"{t:g} s" for t in times)
        + " | zero-shot | few-shot | in-domain | memory cells |",
        "|---|---|" + "---|" * (len(times) + 4),
    ]
    for name, c in curves.items():
        off = offline.get(c["biome"], {})
        cells = [_uncertainty_cell(c["points"][0])]
        for t in times:
            p = at_or_before(c["points"], t)
            cells.append(_uncertainty_cell(p) if p else "")
        cells += [_uncertainty_cell(off.get(k)) for k in ("zero-shot", "few-shot", "in-domain")]
        cells.append(str(c["stats"].get("memory_added", 0)))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _all_times(result: dict[str, Any]) -> list[float]:
    return sorted({p["t"] for c in result["curves"].values() for p in c["points"] if p["t"] > 0})


_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e")


def render_svg(
    result: dict[str, Any],
    width: int = 720,
    height: int = 360,
    key: str = "auroc",
    span: tuple[float, float] = (0.5, 1.0),
    ticks: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.0),
) -> str:
    """The curves as an inline SVG: the points' ``key`` (AUROC 0.5..1 by default; the
    ground's uncertainty 0..0.4 in the page's second plot) against seconds of driving."""
    pad_l, pad_r, pad_t, pad_b = 50, 180, 15, 35
    t_max = max([p["t"] for c in result["curves"].values() for p in c["points"]] + [1.0])
    lo, hi = span
    x = lambda t: pad_l + (width - pad_l - pad_r) * t / t_max  # noqa: E731
    y = lambda a: pad_t + (height - pad_t - pad_b) * (hi - min(max(a, lo), hi)) / (hi - lo)  # noqa: E731
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-size="11">'
    ]
    for a in ticks:
        parts.append(
            f'<line x1="{pad_l}" x2="{width - pad_r}" y1="{y(a):.1f}" y2="{y(a):.1f}" '
            'stroke="#ddd"/>'
        )
        parts.append(f'<text x="{pad_l - 6}" y="{y(a) + 4:.1f}" text-anchor="end">{a:.2f}</text>')
    for k in range(0, 7):
        t = t_max * k / 6
        parts.append(f'<text x="{x(t):.1f}" y="{height - 15}" text-anchor="middle">{t:.0f}</text>')
    parts.append(
        f'<text x="{(pad_l + width - pad_r) / 2:.0f}" y="{height - 2}" '
        'text-anchor="middle">seconds of driving</text>'
    )
    for i, (name, c) in enumerate(result["curves"].items()):
        col = _COLOURS[i % len(_COLOURS)]
        pts = [(x(p["t"]), y(p[key])) for p in c["points"] if p.get(key) is not None]
        if pts:
            d = " ".join(f"{px:.1f},{py:.1f}" for px, py in pts)
            parts.append(f'<polyline fill="none" stroke="{col}" stroke-width="2" points="{d}"/>')
        ly = pad_t + 16 * i + 10
        parts.append(
            f'<line x1="{width - pad_r + 10}" x2="{width - pad_r + 30}" y1="{ly}" y2="{ly}" '
            f'stroke="{col}" stroke-width="2"/>'
        )
        parts.append(f'<text x="{width - pad_r + 34}" y="{ly + 4}">{html.escape(name)}</text>')
    parts.append("</svg>")
    return "".join(parts)


def render_html(md: str, result: dict[str, Any]) -> str:
    has_u = any(
        p.get("uncertainty_ground") is not None
        for c in result["curves"].values()
        for p in c["points"]
    )
    u_plot = (
        "<h2>Uncertainty on the held-out ground against seconds of driving</h2>"
        + render_svg(
            result,
            key="uncertainty_ground",
            span=(0.0, 0.4),
            ticks=(0.0, 0.05, 0.1, 0.2, 0.3, 0.4),
        )
        if has_u
        else ""
    )
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>vstrong online learning</title>"
        "<style>body{font-family:system-ui,sans-serif;margin:24px;max-width:1100px}"
        "pre{background:#f6f6f6;padding:12px;overflow-x:auto}</style></head><body>"
        "<h1>Online learning: held-out AUROC against seconds of driving</h1>"
        f"{render_svg(result)}{u_plot}<pre>{html.escape(md)}</pre></body></html>"
    )
