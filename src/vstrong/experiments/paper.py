"""``vstrong experiment paper``: the V-STRONG paper's experiments on the synthetic biomes.

Table I   pixel metrics per method and biome (train and test logs of the same biome, two
          different worlds);
Table II  collision rate (and success rate) per method and biome;
Table III in-domain vs zero-shot (train on forest-trail, test on the other biomes) vs
          few-shot (the forest-trail model adapted on 10 frames for 2 epochs);
Table IV  the mask ablation: w/o mask (w = 0), with mask (w = 0.05), solely mask (w = 1);
the seed spread: V-STRONG's in-domain AUROC for several training seeds;
the uncertainty: per biome, how V-STRONG's in-domain uncertainty finds its cost's errors,
and novel obstacles: the source-biome model on worlds with obstacle kinds it never saw,
its uncertainty's AUROC for them and MPPI with each costmap uncertainty policy.

Every stage is cached in the output folder, keyed by everything that changes it
(``<stage>.stage.json`` beside each output): an interrupted run resumes, an identical
rerun reuses every stage, and a run with other settings (``--quick`` then a full run)
recomputes the stages they change.
"""

from __future__ import annotations

import dataclasses
import html
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from vstrong.costmap import CostmapConfig
from vstrong.evaluation.evaluate import EvalConfig, PlanningEvalConfig, evaluate
from vstrong.evaluation.report import METRIC_KEYS
from vstrong.evaluation.stages import adapt_stage, eval_stage, log_stage, train_stage
from vstrong.training import TrainConfig, adapt
from vstrong.utils.atomic import atomic_write_text
from vstrong.utils.stages import Stage

if TYPE_CHECKING:
    from vstrong.sim import SimConfig

PAPER_RELLIS = {  # Table I of the paper (RELLIS-3D), for comparison
    "schmid": {"auroc": 0.713, "ap": 0.666, "f1": 0.601},
    "seo": {"auroc": 0.931, "ap": 0.947, "f1": 0.888},
    "vstrong": {"auroc": 0.959, "ap": 0.975, "f1": 0.929},
}


@dataclass
class PaperConfig:
    """Sizes of the experiment (defaults: about 35 minutes on 2 cores)."""

    biomes: tuple[str, ...] = ("forest-trail", "desert", "grass-hills")
    methods: tuple[str, ...] = ("vstrong", "schmid", "seo")
    train_frames: int = 400
    """Frames of each training log (400 at 10 Hz and 3 m/s: a 120 m drive, 200 steps of
    batch 2 in the paper's one epoch; 120 frames gave 60 steps and a much larger spread
    over seeds)."""
    test_frames: int = 60
    width: int = 320
    height: int = 240
    seed: int = 0
    """Train worlds use seed, test worlds seed + 100."""
    source_biome: str = "forest-trail"
    """Table III trains here and tests on the other biomes."""
    fewshot_frames: int = 10
    fewshot_epochs: int = 2
    ablation_weights: tuple[float, ...] = (0.0, 0.05, 1.0)
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds of the in-domain V-STRONG runs behind the seed-spread table (pixel
    metrics only; ``train.seed``'s run is the Table I one, every other table uses it)."""
    planning_runs: int = 8
    novel_biomes: tuple[str, ...] = ("forest-novel", "forest-hazards")
    """Worlds with obstacle kinds ``source_biome`` never shows: ``source_biome``'s V-STRONG
    model is evaluated on a test world of each for the novel-obstacle table (() skips
    it). forest-novel puts them beside the trail; forest-hazards puts trail-coloured
    boulders on its edges and on the driven line, where a planner heading for the goal
    meets them."""
    novel_planning_runs: int = 16
    """MPPI runs of each novel-obstacle evaluation, per uncertainty policy."""
    uncertainty_policies: tuple[Literal["ignore", "cost", "lethal", "unknown"], ...] = (
        "ignore",
        "cost",
        "lethal",
        "unknown",
    )
    """The costmap uncertainty policies the novel-obstacle table plans with
    (``CostmapConfig.uncertainty_policy``); ``ignore`` is planning without the
    uncertainty."""
    train: TrainConfig = field(default_factory=TrainConfig)

    @staticmethod
    def quick(base: PaperConfig | None = None) -> PaperConfig:
        """A few minutes: ``base`` (default: the defaults) with the sizes of
        :data:`QUICK_SIZES` (small logs, few planning runs, one training seed); every other
        field of ``base`` is kept."""
        return dataclasses.replace(base or PaperConfig(), **QUICK_SIZES)


QUICK_SIZES: dict[str, Any] = {
    "train_frames": 40,
    "test_frames": 20,
    "planning_runs": 3,
    "novel_planning_runs": 4,
    "seeds": (0,),
}
"""The fields ``--quick`` sets (overriding ``--config``'s values of the same fields)."""


def _eval_config(cfg: PaperConfig, planning: bool = True) -> EvalConfig:
    runs = cfg.planning_runs if planning else 0
    return EvalConfig(report_frames=4, planning=PlanningEvalConfig(runs=runs))


def _novel_eval_config(cfg: PaperConfig, policy: str) -> EvalConfig:
    """A novel-obstacle evaluation planning with the costmap uncertainty ``policy`` (part
    of the eval stage's key, like every EvalConfig field)."""
    return EvalConfig(
        report_frames=4,
        costmap=dataclasses.replace(CostmapConfig(), uncertainty_policy=policy),
        planning=PlanningEvalConfig(runs=cfg.novel_planning_runs),
    )


class _Runner:
    def __init__(self, out: Path, cfg: PaperConfig, progress: bool) -> None:
        self.out, self.cfg, self.progress = out, cfg, progress
        # Each stage is reused only when its key (its settings and the keys of the stages
        # it reads) is unchanged: a --quick run and a full run share no stage.
        self._logs: dict[tuple[str, str], tuple[Stage, SimConfig]] = {}
        self._runs: dict[Path, Stage] = {}

    def _log_stage(self, biome: str, split: str) -> tuple[Stage, SimConfig]:
        from vstrong.sim import SimConfig

        if (biome, split) not in self._logs:
            cfg = self.cfg
            seed = cfg.seed + (0 if split == "train" else 100)
            frames = cfg.train_frames if split == "train" else cfg.test_frames
            sim = SimConfig(
                biome=biome, frames=frames, seed=seed, width=cfg.width, height=cfg.height
            )
            stage = log_stage(self.out / "logs" / f"{biome}-{split}", sim)
            self._logs[biome, split] = (stage, sim)
        return self._logs[biome, split]

    def _train_stage(
        self, method: str, biome: str, mask_weight: float | None = None, seed: int | None = None
    ) -> tuple[Stage, TrainConfig, str]:
        tag = "" if mask_weight is None else f"-w{mask_weight:g}"
        if seed is not None and seed != self.cfg.train.seed:
            tag += f"-s{seed}"
        tc = dataclasses.replace(self.cfg.train)
        if mask_weight is not None:
            tc.loss = dataclasses.replace(tc.loss, mask_weight=mask_weight)
        if seed is not None:
            tc.seed = seed
        run = self.out / "runs" / f"{method}-{biome}{tag}"
        stage = train_stage(run, method, tc, [self._log_stage(biome, "train")[0]])
        return stage, tc, tag

    def say(self, text: str) -> None:
        if self.progress:
            print(f"[paper] {text}", flush=True)

    def log(self, biome: str, split: str) -> Path:
        from vstrong.sim import synthesize

        stage, sim = self._log_stage(biome, split)
        if not stage.done():
            self.say(f"synthesising {biome} {split} ({sim.frames} frames, seed {sim.seed})")
            stage.begin()
            synthesize(sim, stage.folder, overwrite=True, progress=self.progress)
            stage.finish()
        return stage.folder

    def trained(
        self, method: str, biome: str, mask_weight: float | None = None, seed: int | None = None
    ) -> Path:
        from vstrong.methods import train_method

        stage, tc, tag = self._train_stage(method, biome, mask_weight, seed)
        run = stage.folder
        self._runs[run] = stage
        if not stage.done():
            self.say(f"training {method} on {biome}{tag}")
            stage.begin()
            train_method(method, tc, [self.log(biome, "train")], run, progress=self.progress)
            stage.finish()
        return run

    def evaluated(
        self,
        run: Path,
        biome: str,
        name: str,
        planning: bool = True,
        config: EvalConfig | None = None,
    ) -> dict[str, Any]:
        """The metrics of ``run`` on ``biome``'s test log, evaluated with ``config``
        (default: the tables' own, with or without planning runs)."""
        config = config or _eval_config(self.cfg, planning)
        stage = eval_stage(
            self.out / "eval" / name, self._runs[run], self._log_stage(biome, "test")[0], config
        )
        folder = stage.folder
        path = folder / "metrics.json"
        if not stage.done():
            self.say(f"evaluating {name}")
            stage.begin()
            evaluate(
                run,
                self.log(biome, "test"),
                folder,
                config,
                progress=self.progress,
            )
            stage.finish()
        m = json.loads(path.read_text())
        m["report"] = str(Path("eval") / name / "report.html")
        return m

    def fewshot(self, biome: str) -> Path:
        cfg = self.cfg
        run = self.out / "runs" / f"vstrong-{cfg.source_biome}-fewshot-{biome}"
        stage = adapt_stage(
            run,
            self._train_stage("vstrong", cfg.source_biome)[0],
            self._log_stage(biome, "train")[0],
            cfg.fewshot_frames,
            cfg.fewshot_epochs,
        )
        self._runs[run] = stage
        if not stage.done():
            self.say(f"few-shot adapting the {cfg.source_biome} model to {biome}")
            stage.begin()
            adapt(
                self.trained("vstrong", cfg.source_biome),
                self.log(biome, "train"),
                run,
                frames=cfg.fewshot_frames,
                epochs=cfg.fewshot_epochs,
                progress=self.progress,
            )
            stage.finish()
        return run


def run_paper(
    out: str | Path, config: PaperConfig | None = None, progress: bool = True
) -> dict[str, Any]:
    """Run all the tables into ``out`` (tables.md, tables.json, index.html)."""
    cfg = config or PaperConfig()
    out = Path(out)
    r = _Runner(out, cfg, progress)
    t0 = time.perf_counter()
    table1: dict[str, dict[str, Any]] = {}
    for method in cfg.methods:
        for biome in cfg.biomes:
            table1.setdefault(method, {})[biome] = r.evaluated(
                r.trained(method, biome), biome, f"{method}-{biome}"
            )
    table3: dict[str, dict[str, Any]] = {}
    targets = [b for b in cfg.biomes if b != cfg.source_biome]
    if "vstrong" in cfg.methods and targets:
        for biome in targets:
            table3[biome] = {
                "in-domain": table1["vstrong"][biome],
                "zero-shot": r.evaluated(
                    r.trained("vstrong", cfg.source_biome),
                    biome,
                    f"vstrong-{cfg.source_biome}-zeroshot-{biome}",
                ),
                "few-shot": r.evaluated(
                    r.fewshot(biome), biome, f"vstrong-{cfg.source_biome}-fewshot-{biome}"
                ),
            }
    table4: dict[str, dict[str, Any]] = {}
    default_w = cfg.train.loss.mask_weight
    if "vstrong" in cfg.methods:
        for biome in cfg.biomes:
            for w in cfg.ablation_weights:
                if abs(w - default_w) < 1e-12:
                    table4.setdefault(f"w={w:g}", {})[biome] = table1["vstrong"][biome]
                else:
                    table4.setdefault(f"w={w:g}", {})[biome] = r.evaluated(
                        r.trained("vstrong", biome, mask_weight=w), biome, f"vstrong-{biome}-w{w:g}"
                    )
    # The spread over training seeds: a single seed hides how much of a difference between
    # two rows is the seed (on 120-frame logs AUROC varied by up to 0.08 between seeds).
    spread: dict[str, dict[str, float]] = {}
    if "vstrong" in cfg.methods:
        for biome in cfg.biomes:
            for seed in cfg.seeds:
                if seed == cfg.train.seed:
                    m = table1["vstrong"][biome]
                else:
                    m = r.evaluated(
                        r.trained("vstrong", biome, seed=seed),
                        biome,
                        f"vstrong-{biome}-s{seed}",
                        planning=False,
                    )
                spread.setdefault(biome, {})[str(seed)] = m["auroc"]
    novel = _novel_evaluations(r, cfg)
    result = {
        "table1": table1,
        "table3": table3,
        "table4": table4,
        "seed_spread": spread,
        "novel": novel,
        "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        "seconds": round(time.perf_counter() - t0, 1),
        "paper_rellis3d": PAPER_RELLIS,
    }
    md = render_markdown(result, cfg)
    atomic_write_text(out / "tables.json", json.dumps(_slim(result), indent=2))
    atomic_write_text(out / "tables.md", md)
    atomic_write_text(out / "index.html", render_html(md, result))
    return result


def _novel_evaluations(r: _Runner, cfg: PaperConfig) -> dict[str, dict[str, Any]]:
    """The source model on worlds with obstacle kinds it never saw: one evaluation per
    costmap uncertainty policy (the pixel figures are the same in each; the planning
    differs). Empty without V-STRONG among the methods."""
    novel: dict[str, dict[str, Any]] = {}
    if "vstrong" not in cfg.methods:
        return novel
    for biome in cfg.novel_biomes:
        for policy in cfg.uncertainty_policies:
            novel.setdefault(biome, {})[policy] = r.evaluated(
                r.trained("vstrong", cfg.source_biome),
                biome,
                f"vstrong-{cfg.source_biome}-novel-{biome}-{policy}",
                config=_novel_eval_config(cfg, policy),
            )
    return novel


def _slim(result: dict[str, Any]) -> dict[str, Any]:
    # The report's headline metrics, how many planning runs they rest on, and the link.
    keep = (
        *METRIC_KEYS,
        *CALIBRATION_COLUMNS,
        *UNCERTAINTY_COLUMNS,
        "planning_runs",
        "planning_blocked",
        "report",
    )

    def walk(v: Any) -> Any:
        if isinstance(v, dict) and "auroc" in v:
            return {k: v.get(k) for k in keep}
        if isinstance(v, dict):
            return {k: walk(x) for k, x in v.items()}
        return v

    return walk(result)


def _f(v: Any) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _label(method: str) -> str:
    """A method's display name, from the method registry."""
    from vstrong.methods import UnknownMethodError, get_method

    try:
        return get_method(method).label
    except UnknownMethodError:
        return method


def _metrics3(m: dict[str, Any]) -> str:
    return f"{_f(m['auroc'])} / {_f(m['ap'])} / {_f(m['f1'])}"


def _header(first: str, columns: list[str]) -> list[str]:
    return [f"| {first} | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]


def _table1(t1: dict[str, Any], cfg: PaperConfig) -> list[str]:
    lines = ["## Table I: pixel metrics (AUROC / AP / F1)", ""]
    lines += _header("method", [*cfg.biomes, "paper (RELLIS-3D)"])
    for method, per in t1.items():
        cells = [_metrics3(per[b]) for b in cfg.biomes]
        p = PAPER_RELLIS.get(method)
        ref = f"{p['auroc']:.3f} / {p['ap']:.3f} / {p['f1']:.3f}" if p else ""
        lines.append(f"| {_label(method)} | " + " | ".join(cells) + f" | {ref} |")
    return lines


def _table2(t1: dict[str, Any], cfg: PaperConfig) -> list[str]:
    lines = ["## Table II: collision rate (success rate), MPPI on predicted costmaps", ""]
    lines += _header("method", list(cfg.biomes))
    for method, per in t1.items():
        cells = [
            f"{_f(per[b]['collision_rate'])} ({_f(per[b]['success_rate'])})" for b in cfg.biomes
        ]
        lines.append(f"| {_label(method)} | " + " | ".join(cells) + " |")
    return lines


CALIBRATION_COLUMNS = (
    "ece",
    "lethal_recall",
    "false_lethal_rate",
    "nontraversable_cost_ge_0p5",
    "traversable_cost_ge_0p5",
    "traversable_cost_le_0p2",
)
"""The calibrated-cost table's figures, in ``metrics.json``'s names."""


def _calibration_table(t1: dict[str, Any], cfg: PaperConfig) -> list[str]:
    """Per method and biome: how the calibrated cost reads as P(not traversable)."""
    lines = [
        "## Calibrated costs: ECE / lethal recall / false-lethal rate "
        "(share of drivable ground at cost <= 0.2)",
        "",
        "Costs are each model's calibrated probability of not traversable (fitted on frames "
        "held back from its training log); lethal at the costmap's lethal_probability. "
        "AUROC is unchanged by the calibration (a strictly monotone map of the score).",
        "",
    ]
    lines += _header("method", list(cfg.biomes))
    for method, per in t1.items():
        cells = [
            f"{_f(per[b].get('ece'))} / {_f(per[b].get('lethal_recall'))} / "
            f"{_f(per[b].get('false_lethal_rate'))} ({_f(per[b].get('traversable_cost_le_0p2'))})"
            for b in cfg.biomes
        ]
        lines.append(f"| {_label(method)} | " + " | ".join(cells) + " |")
    return lines


UNCERTAINTY_COLUMNS = (
    "uncertainty_error_auroc",
    "uncertainty_novel_auroc",
    "uncertainty_mean",
    "uncertainty_high_traversable_share",
    "novel_pixels",
)
"""The uncertainty tables' figures, in ``metrics.json``'s names (None for a model without
a feature memory)."""


def _uncertainty_table(t1: dict[str, Any], cfg: PaperConfig) -> list[str]:
    """Per biome: V-STRONG's in-domain uncertainty (Table I's evaluations)."""
    lines = [
        "## Uncertainty (V-STRONG, in-domain)",
        "",
        "The uncertainty's AUROC for the pixels whose calibrated cost is on the wrong side "
        "of 0.5, its mean, and the share of traversable pixels at uncertainty >= 0.5 "
        "(what the `lethal` and `unknown` policies would take from the drivable ground).",
        "",
    ]
    lines += _header("biome", ["errors AUROC", "mean uncertainty", "traversable >= 0.5"])
    for biome in cfg.biomes:
        m = t1["vstrong"][biome]
        cells = [
            _f(m.get("uncertainty_error_auroc")),
            _f(m.get("uncertainty_mean")),
            _f(m.get("uncertainty_high_traversable_share")),
        ]
        lines.append(f"| {biome} | " + " | ".join(cells) + " |")
    return lines


def _plan_cell(m: dict[str, Any]) -> str:
    cell = f"{_f(m.get('collision_rate'))} ({_f(m.get('success_rate'))})"
    blocked = m.get("planning_blocked")
    return cell + (f", {blocked} blocked" if blocked else "")


def _novel_table(novel: dict[str, Any], cfg: PaperConfig) -> list[str]:
    """Per novel-obstacle world: the uncertainty's AUROCs and MPPI with each policy."""
    lines = [
        f"## Novel obstacles: the {cfg.source_biome} V-STRONG model on worlds with obstacle "
        "kinds it never saw",
        "",
        "Novel-object AUROC: the uncertainty's AUROC for the pixels of the classes its "
        "training frames never showed, against every other judged pixel; errors AUROC: for "
        "the pixels whose calibrated cost is on the wrong side of 0.5. Then, per costmap "
        f"uncertainty policy, collision rate (success rate) over {cfg.novel_planning_runs} "
        "MPPI runs; `ignore` plans without the uncertainty; blocked: runs stopped because "
        "every sampled path entered a lethal cell.",
        "",
    ]
    lines += _header("world", ["novel-object AUROC", "errors AUROC", *cfg.uncertainty_policies])
    for biome, per in novel.items():
        first = per[cfg.uncertainty_policies[0]]
        cells = [
            _f(first.get("uncertainty_novel_auroc")),
            _f(first.get("uncertainty_error_auroc")),
            *(_plan_cell(per[p]) for p in cfg.uncertainty_policies),
        ]
        lines.append(f"| {biome} | " + " | ".join(cells) + " |")
    return lines


def _table3(t3: dict[str, Any], cfg: PaperConfig) -> list[str]:
    lines = [
        f"## Table III: generalisation from {cfg.source_biome} (V-STRONG, AUROC / AP / F1)",
        "",
    ]
    lines += _header("test biome", ["in-domain", "zero-shot", "few-shot"])
    for biome, row in t3.items():
        cells = [_metrics3(row[k]) for k in ("in-domain", "zero-shot", "few-shot")]
        lines.append(f"| {biome} | " + " | ".join(cells) + " |")
    return lines


def _table4(t4: dict[str, Any], cfg: PaperConfig) -> list[str]:
    lines = ["## Table IV: mask ablation (V-STRONG, AUROC / AP / F1)", ""]
    lines += _header("mask weight", list(cfg.biomes))
    names = {"w=0": "w/o mask (w=0)", "w=1": "solely mask (w=1)"}
    for key, per in t4.items():
        cells = [_metrics3(per[b]) for b in cfg.biomes]
        lines.append(f"| {names.get(key, 'with mask (' + key + ')')} | " + " | ".join(cells) + " |")
    return lines


def _seed_table(spread: dict[str, Any], cfg: PaperConfig) -> list[str]:
    lines = ["## Seed spread: V-STRONG in-domain AUROC per training seed", ""]
    lines += _header("biome", [*(f"seed {s}" for s in cfg.seeds), "mean", "min"])
    for biome, per in spread.items():
        vals = [per[str(s)] for s in cfg.seeds]
        lines.append(
            f"| {biome} | "
            + " | ".join(_f(v) for v in vals)
            + f" | {_f(sum(vals) / len(vals))} | {_f(min(vals))} |"
        )
    return lines


_LOSS_FORMS_SAID = {
    "infonce": "the InfoNCE form, each positive pair's own term in its denominator (the default)",
    "paper": "the paper's form as written, the negatives alone in the denominator",
}


def render_markdown(result: dict[str, Any], cfg: PaperConfig) -> str:
    """``tables.md``: Tables I-IV, the seed spread and the uncertainty tables (the tables
    that have rows)."""
    spread = result.get("seed_spread") or {}
    form = cfg.train.loss.form
    sections = [
        [
            f"# vstrong paper experiments (synthetic biomes, {cfg.train_frames} train / "
            f"{cfg.test_frames} test frames at {cfg.width}x{cfg.height}, {form} loss)",
            "",
            # Said in the title and here, so tables of the two forms cannot be confused.
            f"V-STRONG's contrastive loss: {_LOSS_FORMS_SAID[form]} "
            f"(`--config.train.loss.form {form}`).",
        ],
        _table1(result["table1"], cfg),
        _table2(result["table1"], cfg),
        _calibration_table(result["table1"], cfg),
    ]
    if result["table3"]:
        sections.append(_table3(result["table3"], cfg))
    if result["table4"]:
        sections.append(_table4(result["table4"], cfg))
    if spread and len(cfg.seeds) > 1:
        sections.append(_seed_table(spread, cfg))
    if "vstrong" in result["table1"]:
        sections.append(_uncertainty_table(result["table1"], cfg))
    if result.get("novel"):
        sections.append(_novel_table(result["novel"], cfg))
    sections.append([f"Total time: {result['seconds']:.0f} s."])
    return "\n\n".join("\n".join(lines) for lines in sections) + "\n"


def render_html(md: str, result: dict[str, Any]) -> str:
    reports = sorted({m["report"] for m in _iter_metrics(result)})
    links = "".join(f'<li><a href="{html.escape(p)}">{html.escape(p)}</a></li>' for p in reports)
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>vstrong paper experiments</title>"
        "<style>body{font-family:system-ui,sans-serif;margin:24px;max-width:1100px}"
        "pre{background:#f6f6f6;padding:12px;overflow-x:auto}</style></head><body>"
        f"<h1>vstrong paper experiments</h1><pre>{html.escape(md)}</pre>"
        f"<h2>Evaluation reports</h2><ul>{links}</ul></body></html>"
    )


def _iter_metrics(v: Any):
    if isinstance(v, dict) and "report" in v and "auroc" in v:
        yield v
    elif isinstance(v, dict):
        for x in v.values():
            yield from _iter_metrics(x)
