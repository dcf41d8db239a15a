"""``vstrong experiment paper``: the V-STRONG paper's experiments on the synthetic biomes.

Table I   pixel metrics per method and biome (train and test logs of the same biome, two
          different worlds);
Table II  collision rate (and success rate) per method and biome;
Table III in-domain vs zero-shot (train on forest-trail, test on the other biomes) vs
          few-shot (the forest-trail model adapted on 10 frames for 2 epochs);
Table IV  the mask ablation: w/o mask (w = 0), with mask (w = 0.05), solely mask (w = 1);
and the seed spread: V-STRONG's in-domain AUROC for several training seeds.

Every stage is cached in the output folder, so an interrupted run resumes.
"""

from __future__ import annotations

import dataclasses
import html
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vstrong.evaluation.evaluate import EvalConfig, PlanningEvalConfig, evaluate
from vstrong.training import TrainConfig, adapt
from vstrong.utils.atomic import atomic_write_text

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
    train: TrainConfig = field(default_factory=TrainConfig)

    @staticmethod
    def quick() -> PaperConfig:
        """A few minutes: small logs, few planning runs."""
        return PaperConfig(train_frames=40, test_frames=20, planning_runs=3, seeds=(0,))


def _eval_config(cfg: PaperConfig, planning: bool = True) -> EvalConfig:
    runs = cfg.planning_runs if planning else 0
    return EvalConfig(report_frames=4, planning=PlanningEvalConfig(runs=runs))


class _Runner:
    def __init__(self, out: Path, cfg: PaperConfig, progress: bool) -> None:
        self.out, self.cfg, self.progress = out, cfg, progress

    def say(self, text: str) -> None:
        if self.progress:
            print(f"[paper] {text}", flush=True)

    def log(self, biome: str, split: str) -> Path:
        from vstrong.sim import SimConfig, synthesize

        cfg = self.cfg
        seed = cfg.seed + (0 if split == "train" else 100)
        frames = cfg.train_frames if split == "train" else cfg.test_frames
        path = self.out / "logs" / f"{biome}-{split}"
        if not (path / "log.yaml").is_file():
            self.say(f"synthesising {biome} {split} ({frames} frames, seed {seed})")
            synthesize(
                SimConfig(
                    biome=biome, frames=frames, seed=seed, width=cfg.width, height=cfg.height
                ),
                path,
                overwrite=True,
                progress=self.progress,
            )
        return path

    def trained(
        self, method: str, biome: str, mask_weight: float | None = None, seed: int | None = None
    ) -> Path:
        from vstrong.baselines import train_method

        tag = "" if mask_weight is None else f"-w{mask_weight:g}"
        if seed is not None and seed != self.cfg.train.seed:
            tag += f"-s{seed}"
        run = self.out / "runs" / f"{method}-{biome}{tag}"
        if not (run / "train_summary.json").is_file():
            tc = dataclasses.replace(self.cfg.train)
            if mask_weight is not None:
                tc.loss = dataclasses.replace(tc.loss, mask_weight=mask_weight)
            if seed is not None:
                tc.seed = seed
            self.say(f"training {method} on {biome}{tag}")
            train_method(method, tc, [self.log(biome, "train")], run, progress=self.progress)
        return run

    def evaluated(self, run: Path, biome: str, name: str, planning: bool = True) -> dict[str, Any]:
        folder = self.out / "eval" / name
        path = folder / "metrics.json"
        if not path.is_file():
            self.say(f"evaluating {name}")
            evaluate(
                run,
                self.log(biome, "test"),
                folder,
                _eval_config(self.cfg, planning),
                progress=self.progress,
            )
        m = json.loads(path.read_text())
        m["report"] = str(Path("eval") / name / "report.html")
        return m

    def fewshot(self, biome: str) -> Path:
        cfg = self.cfg
        run = self.out / "runs" / f"vstrong-{cfg.source_biome}-fewshot-{biome}"
        if not (run / "train_summary.json").is_file():
            self.say(f"few-shot adapting the {cfg.source_biome} model to {biome}")
            adapt(
                self.trained("vstrong", cfg.source_biome),
                self.log(biome, "train"),
                run,
                frames=cfg.fewshot_frames,
                epochs=cfg.fewshot_epochs,
                progress=self.progress,
            )
        return run


def run_paper(
    out: str | Path, config: PaperConfig | None = None, progress: bool = True
) -> dict[str, Any]:
    """Run all four tables into ``out`` (tables.md, tables.json, index.html)."""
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
    # two rows is the seed (issue 5: up to 0.08 AUROC on 120-frame logs).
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
    result = {
        "table1": table1,
        "table3": table3,
        "table4": table4,
        "seed_spread": spread,
        "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        "seconds": round(time.perf_counter() - t0, 1),
        "paper_rellis3d": PAPER_RELLIS,
    }
    md = render_markdown(result, cfg)
    atomic_write_text(out / "tables.json", json.dumps(_slim(result), indent=2))
    atomic_write_text(out / "tables.md", md)
    atomic_write_text(out / "index.html", render_html(md, result))
    return result


def _slim(result: dict[str, Any]) -> dict[str, Any]:
    keep = (
        "auroc",
        "ap",
        "f1",
        "precision",
        "recall",
        "fpr",
        "fnr",
        "collision_rate",
        "success_rate",
        "path_length_ratio",
        "planning_runs",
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


LABELS = {"vstrong": "V-STRONG", "schmid": "Schmid et al.", "seo": "Seo et al."}


def render_markdown(result: dict[str, Any], cfg: PaperConfig) -> str:
    t1, t3, t4 = result["table1"], result["table3"], result["table4"]
    lines = [
        f"# vstrong paper experiments (synthetic biomes, {cfg.train_frames} train / "
        f"{cfg.test_frames} test frames at {cfg.width}x{cfg.height})",
        "",
    ]
    lines += [
        "## Table I: pixel metrics (AUROC / AP / F1)",
        "",
        "| method | " + " | ".join(cfg.biomes) + " | paper (RELLIS-3D) |",
        "|---|" + "---|" * (len(cfg.biomes) + 1),
    ]
    for method, per in t1.items():
        cells = [
            f"{_f(per[b]['auroc'])} / {_f(per[b]['ap'])} / {_f(per[b]['f1'])}" for b in cfg.biomes
        ]
        p = PAPER_RELLIS.get(method)
        ref = f"{p['auroc']:.3f} / {p['ap']:.3f} / {p['f1']:.3f}" if p else ""
        lines.append(f"| {LABELS.get(method, method)} | " + " | ".join(cells) + f" | {ref} |")
    lines += [
        "",
        "## Table II: collision rate (success rate), MPPI on predicted costmaps",
        "",
        "| method | " + " | ".join(cfg.biomes) + " |",
        "|---|" + "---|" * len(cfg.biomes),
    ]
    for method, per in t1.items():
        cells = [
            f"{_f(per[b]['collision_rate'])} ({_f(per[b]['success_rate'])})" for b in cfg.biomes
        ]
        lines.append(f"| {LABELS.get(method, method)} | " + " | ".join(cells) + " |")
    if t3:
        lines += [
            "",
            f"## Table III: generalisation from {cfg.source_biome} (V-STRONG, AUROC / AP / F1)",
            "",
            "| test biome | in-domain | zero-shot | few-shot |",
            "|---|---|---|---|",
        ]
        for biome, row in t3.items():
            cells = [
                f"{_f(row[k]['auroc'])} / {_f(row[k]['ap'])} / {_f(row[k]['f1'])}"
                for k in ("in-domain", "zero-shot", "few-shot")
            ]
            lines.append(f"| {biome} | " + " | ".join(cells) + " |")
    if t4:
        lines += [
            "",
            "## Table IV: mask ablation (V-STRONG, AUROC / AP / F1)",
            "",
            "| mask weight | " + " | ".join(cfg.biomes) + " |",
            "|---|" + "---|" * len(cfg.biomes),
        ]
        names = {"w=0": "w/o mask (w=0)", "w=1": "solely mask (w=1)"}
        for key, per in t4.items():
            cells = [
                f"{_f(per[b]['auroc'])} / {_f(per[b]['ap'])} / {_f(per[b]['f1'])}"
                for b in cfg.biomes
            ]
            lines.append(
                f"| {names.get(key, 'with mask (' + key + ')')} | " + " | ".join(cells) + " |"
            )
    spread = result.get("seed_spread") or {}
    if spread and len(cfg.seeds) > 1:
        lines += [
            "",
            "## Seed spread: V-STRONG in-domain AUROC per training seed",
            "",
            "| biome | " + " | ".join(f"seed {s}" for s in cfg.seeds) + " | mean | min |",
            "|---|" + "---|" * (len(cfg.seeds) + 2),
        ]
        for biome, per in spread.items():
            vals = [per[str(s)] for s in cfg.seeds]
            lines.append(
                f"| {biome} | "
                + " | ".join(_f(v) for v in vals)
                + f" | {_f(sum(vals) / len(vals))} | {_f(min(vals))} |"
            )
    lines += ["", f"Total time: {result['seconds']:.0f} s."]
    return "\n".join(lines) + "\n"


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
