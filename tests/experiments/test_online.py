"""``vstrong experiment online --quick``: curves, offline references, page and models."""

from __future__ import annotations

import dataclasses
import json

import pytest

from vstrong.experiments.online import (
    OnlineExperimentConfig,
    at_or_before,
    first_reaching,
    render_markdown,
    run_online,
)


def test_points_at_or_before_and_first_reaching() -> None:
    pts = [{"t": 0.0, "auroc": None}, {"t": 15.0, "auroc": 0.9}, {"t": 30.0, "auroc": 0.96}]
    assert at_or_before(pts, 20)["t"] == 15.0  # type: ignore[index]
    assert at_or_before(pts, 31) is None  # past the drive
    assert first_reaching(pts, 0.95) == 30.0 and first_reaching(pts, 0.99) is None


def test_tables_give_times_to_the_floors_with_0_s_for_a_start_already_there() -> None:
    stats = dict.fromkeys(("labelled", "steps", "publishes", "refused", "label_dropped"), 1)
    stats |= {"stop_reason": None, "paused_reason": None}

    def curve(points: list[tuple[float, float | None]]) -> dict:
        return {
            "biome": "desert",
            "points": [{"t": t, "auroc": a} for t, a in points],
            "stats": stats,
            "drive_s": 30.0,
            "wall_s": 30.0,
            "frames": 301,
            "processed": 290,
            "processed_fps": 9.7,
            "predict_ms": 90.0,
        }

    result = {
        "curves": {
            "already": curve([(0.0, 0.97), (15.0, 0.96), (30.0, 0.98)]),
            "late": curve([(0.0, None), (15.0, 0.94), (30.0, 0.951)]),
            "never": curve([(0.0, 0.5), (15.0, 0.6), (30.0, 0.7)]),
        },
        "offline": {"desert": {"zero-shot": 0.97}},
        "realtime": True,
        "seconds": 1.0,
    }
    md = render_markdown(result, OnlineExperimentConfig())
    cost_rows = [line for line in md.splitlines() if line.count("|") == 15]
    assert len(cost_rows) == 5  # header, separator, three drives: 14 columns each
    assert cost_rows[2].endswith("| 0 | 0 |")  # "already": at the start
    assert cost_rows[3].endswith("| 30 | 15 |")
    assert cost_rows[4].endswith("| never | never |")
    assert "| already | 0.970 | 0.960 | 0.980 | 0.970 |" in md  # start, 15 s, 30 s, zero-shot
    assert "Calibrated cost" not in md  # a result without the cost figures: no such table


def test_tables_give_ece_and_lethal_rates_beside_the_auroc() -> None:
    stats = dict.fromkeys(("labelled", "steps", "publishes", "refused", "label_dropped"), 1)
    stats |= {"stop_reason": None, "paused_reason": None, "calibrations": 4}
    stats["calibration"] = {"source": "isotonic", "frames": 3}
    cost = ("ece", "lethal_recall", "false_lethal_rate")
    points = [
        {"t": 0.0, "auroc": 0.9, **dict(zip(cost, (0.2, 0.1, 0.0), strict=True))},
        {"t": 15.0, "auroc": 0.95, **dict(zip(cost, (0.05, 0.8, 0.01), strict=True))},
    ]
    scratch = [{"t": 0.0, **dict.fromkeys(("auroc", *cost))}, {**points[1], "auroc": 0.97}]

    def curve(biome: str, pts: list[dict], s: dict) -> dict:
        return {
            "biome": biome,
            "points": pts,
            "stats": s,
            "drive_s": 15.0,
            "wall_s": 15.0,
            "frames": 151,
            "processed": 151,
            "processed_fps": 10.0,
            "predict_ms": 80.0,
        }

    result = {
        "curves": {
            "adapt": curve("desert", points, stats),
            "scratch": curve(
                "forest-trail", scratch, stats | {"calibrations": 0, "calibration": {}}
            ),
        },
        "offline": {"desert": {"zero-shot": 0.9, "few-shot": 0.92, "in-domain": None}},
        "offline_calibration": {
            "desert": {
                "zero-shot": dict(zip(cost, (0.2, 0.1, 0.0), strict=True)),
                "few-shot": dict(zip(cost, (0.1, 0.5, 0.02), strict=True)),
                "in-domain": None,
            }
        },
        "lethal_probability": 0.7,
        "realtime": True,
        "seconds": 1.0,
    }
    md = render_markdown(result, OnlineExperimentConfig())
    # The AUROC table is as before ...
    assert "| adapt | 0.900 | 0.950 | 0.900 | 0.920 | n/a |" in md
    # ... and the same models by their calibrated cost, ECE / lethal recall / false lethal.
    assert "lethal at the costmap's lethal_probability (0.7)" in md
    assert (
        "| adapt | 0.200 / 0.100 / 0.000 | 0.050 / 0.800 / 0.010 | 0.200 / 0.100 / 0.000 "
        "| 0.100 / 0.500 / 0.020 | n/a | 4 (isotonic) |"
    ) in md
    assert "| scratch | n/a | 0.050 / 0.800 / 0.010 | n/a | n/a | n/a | 0 (as loaded) |" in md


@pytest.mark.slow
def test_quick_online_experiment(tmp_path) -> None:
    cfg = dataclasses.replace(OnlineExperimentConfig.quick(), targets=("desert",))
    result = run_online(tmp_path, cfg, progress=False)
    assert set(result["curves"]) == {"forest-trail-model-on-desert", "from-nothing-on-forest-trail"}
    adapt = result["curves"]["forest-trail-model-on-desert"]
    scratch = result["curves"]["from-nothing-on-forest-trail"]
    # The adapting curve starts at the trained model: its first point is the zero-shot number.
    assert adapt["points"][0]["auroc"] == pytest.approx(
        result["offline"]["desert"]["zero-shot"], abs=1e-4
    )
    assert scratch["points"][0]["auroc"] is None  # nothing to score before z exists
    for c in (adapt, scratch):
        ts = [p["t"] for p in c["points"]]
        assert ts == sorted(ts) and ts[-1] >= cfg.drive_s - cfg.score_every_s
        assert all(p["auroc"] is None or 0.0 <= p["auroc"] <= 1.0 for p in c["points"])
        assert c["stats"]["labelled"] > 0 and c["stats"]["steps"] > 0
        assert c["processed"] == c["frames"]  # not real time: every frame processed
    assert scratch["points"][-1]["auroc"] is not None
    assert not result["realtime"]
    assert json.loads((tmp_path / "tables.json").read_text())["offline"] == result["offline"]
    md = (tmp_path / "tables.md").read_text()
    assert "from-nothing-on-forest-trail" in md and "zero-shot" in md
    # Beside every AUROC: the calibrated cost's ECE, lethal recall and false-lethal rate,
    # the start of the adapting curve again equal to the zero-shot model's.
    zero = result["offline_calibration"]["desert"]["zero-shot"]
    for k in ("ece", "lethal_recall", "false_lethal_rate"):
        assert adapt["points"][0][k] == pytest.approx(zero[k], abs=1e-4)
        assert scratch["points"][0][k] is None  # nothing to score before z exists
        for c in (adapt, scratch):
            for p in c["points"][1:]:
                assert p[k] is None or 0.0 <= p[k] <= 1.0
    assert scratch["points"][-1]["ece"] is not None
    assert all(p["calibrations"] >= 0 and p["calibration"] for p in adapt["points"])
    from vstrong.costmap import CostmapConfig

    assert result["lethal_probability"] == CostmapConfig().lethal_probability
    saved = json.loads((tmp_path / "tables.json").read_text())
    assert saved["offline_calibration"] == result["offline_calibration"]
    assert "Calibrated cost of the same models" in md
    assert "<svg" in (tmp_path / "index.html").read_text()
    # The uncertainty on the held-out ground: a figure for the trained model's curve (it
    # has a feature memory), none for the fresh model's (no memory to measure against).
    for p in adapt["points"]:
        for k in ("uncertainty_ground", "uncertainty_ground_high"):
            assert 0.0 <= p[k] <= 1.0
    assert all(p["uncertainty_ground"] is None for p in scratch["points"])
    assert adapt["points"][0]["uncertainty_ground"] == pytest.approx(
        result["offline_uncertainty"]["desert"]["zero-shot"]["uncertainty_ground"], abs=1e-4
    )
    assert "Uncertainty of the same models" in md
    page = (tmp_path / "index.html").read_text()
    assert page.count("<svg") == 2 and "Uncertainty on the held-out ground" in page
    from vstrong.methods import load_checkpoint

    saved_model = load_checkpoint(tmp_path / "models" / "forest-trail-model-on-desert")
    # driven-over desert cells joined the memory, and the saved checkpoint keeps them
    added = adapt["stats"]["memory_added"]
    assert added > 0
    info = saved_model.memory.info
    if adapt["stats"]["publishes"] > 0:
        assert saved_model.memory.size == info["trained_entries"] + info["online_entries"]
        assert info["online_entries"] > 0


def test_the_command_is_registered() -> None:
    from vstrong.cli.main import COMMANDS, _resolve

    func = _resolve(COMMANDS["experiment online"][0])
    assert func.__name__ == "online"


@pytest.mark.slow
def test_logs_and_models_are_reused_only_for_the_same_content(tmp_path) -> None:
    # The folder names carry sizes and seeds but not the training settings: a changed
    # setting must retrain instead of silently reusing the model of the earlier run.
    from vstrong.experiments.online import _Experiment

    cfg = dataclasses.replace(OnlineExperimentConfig.quick(), train_frames=8)
    ex = _Experiment(tmp_path, cfg, progress=False)
    run = ex.trained("forest-trail")
    log = tmp_path / "logs" / "forest-trail-train-s0-8f-10hz-128x96"
    log_mtime = (log / "log.yaml").stat().st_mtime_ns
    summary = (run / "train_summary.json").stat().st_mtime_ns
    assert ex.trained("forest-trail") == run  # same content: reused
    assert (run / "train_summary.json").stat().st_mtime_ns == summary
    other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=cfg.train.seed + 1))
    assert _Experiment(tmp_path, other, progress=False).trained("forest-trail") == run
    assert (run / "train_summary.json").stat().st_mtime_ns != summary  # retrained
    assert (log / "log.yaml").stat().st_mtime_ns == log_mtime  # its log was kept
    record = json.loads((run.parent / f"{run.name}.stage.json").read_text())
    assert record["complete"] is True and record["inputs"]["train"]["seed"] == cfg.train.seed + 1


@pytest.mark.parametrize(
    ("flag", "value"),
    [("--config.drive-s", "-1"), ("--config.score-every-s", "0"), ("--config.train-frames", "0")],
)
def test_impossible_sizes_are_one_line_before_any_work(tmp_path, flag, value) -> None:
    from tests.cli.bad_input import assert_one_line_error, run_vstrong

    out = tmp_path / "out"
    r = run_vstrong(["experiment", "online", "--out", out, flag, value])
    assert_one_line_error(r, flag)
    assert not out.exists()  # refused before anything was made


def _with_horizon(cfg: OnlineExperimentConfig, horizon: float) -> OnlineExperimentConfig:
    labels = dataclasses.replace(
        cfg.train.labels,
        footprint=dataclasses.replace(cfg.train.labels.footprint, horizon=horizon),
    )
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, labels=labels))


def test_quick_sets_only_the_fields_left_at_their_defaults() -> None:
    base = _with_horizon(dataclasses.replace(OnlineExperimentConfig(), width=64), 50)
    quick = OnlineExperimentConfig.quick(base)
    # What the user set is kept, at any depth ...
    assert quick.width == 64 and quick.train.labels.footprint.horizon == 50
    # ... and everything else is quick, nested fields next to a kept one included.
    assert (quick.height, quick.drive_s, quick.realtime) == (96, 5.0, False)
    assert quick.train.model.input_width == 128 and quick.train.ema_warmup_steps == 5
    assert quick.online.labels.footprint.horizon == 100 and quick.online.mode == "sync"
    assert OnlineExperimentConfig.quick(OnlineExperimentConfig()) == OnlineExperimentConfig.quick()


@pytest.mark.parametrize(
    ("edit", "flag"),
    [
        (lambda c: dataclasses.replace(c, max_rate_hz=-3.0), "--config.max-rate-hz"),
        (lambda c: dataclasses.replace(c, max_rate_hz=float("nan")), "--config.max-rate-hz"),
        (lambda c: _with_horizon(c, 0), "--config.train.labels.footprint.horizon"),
        (
            lambda c: dataclasses.replace(
                c, train=dataclasses.replace(c.train, loss=dataclasses.replace(c.train.loss, tau=0))
            ),
            "--config.train.loss.tau",
        ),
        (
            lambda c: dataclasses.replace(
                c,
                train=dataclasses.replace(c.train, optim=dataclasses.replace(c.train.optim, lr=-1)),
            ),
            "--config.train.optim.lr",
        ),
    ],
    ids=["max-rate-hz -3", "max-rate-hz nan", "horizon 0", "tau 0", "lr -1"],
)
def test_check_refuses_what_would_fail_minutes_in(edit, flag) -> None:
    from vstrong.utils.errors import ConfigError

    with pytest.raises(ConfigError, match=flag.replace(".", r"\.")):
        edit(OnlineExperimentConfig()).check()
    with pytest.raises(ConfigError, match=flag.replace(".", r"\.")):
        OnlineExperimentConfig.quick(edit(OnlineExperimentConfig())).check()
