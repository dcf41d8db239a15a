"""Bad configuration read from files (``log.yaml``, ``model.yaml``) and bad cache / output
flags: each is one line on stderr naming the file or flag and the key, exit 1, no
traceback. Before the strict config builder, a quoted ``lethal: 'false'`` made a class
lethal, negative vehicle sizes and a misspelt key were accepted, and the rest tracebacked."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support.logs import write_small_log

from .bad_input import assert_one_line_error, run_vstrong


@dataclass
class Files:
    log: Path
    """A valid 4-frame 32x24 log."""
    checkpoint: Path
    """A valid V-STRONG model folder (64x48 input)."""
    afile: Path
    """A plain file, where a folder is expected."""


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Files:
    import torch

    from vstrong.models import ModelConfig, TraversabilityModel
    from vstrong.models.checkpoint import save_model
    from vstrong.models.decoder import DecoderConfig

    root = tmp_path_factory.mktemp("configs")
    log = write_small_log(root / "log")
    torch.manual_seed(0)
    cfg = ModelConfig(input_width=64, input_height=48, decoder=DecoderConfig(dim=8, hidden=16))
    model = TraversabilityModel(cfg)
    model.update_z(torch.randn(4, 8))  # a usable (initialised, non-zero) z
    save_model(model, root / "model")
    afile = root / "notes.txt"
    afile.write_text("not a folder\n")
    return Files(log, root / "model", afile)


def _edited(src: Path, dst: Path, name: str, old: str, new: str) -> Path:
    shutil.copytree(src, dst)
    path = dst / name
    text = path.read_text()
    assert old in text, (old, text)
    path.write_text(text.replace(old, new, 1))
    return dst


def _log_yaml(old: str, new: str) -> Callable[[Files, Path], list[str]]:
    def make(f: Files, tmp: Path) -> list[str]:
        log = _edited(f.log, tmp / "log", "log.yaml", old, new)
        return ["labels", "--log", log, "--out", tmp / "out", "--quiet"]

    return make


def _model_yaml(old: str, new: str) -> Callable[[Files, Path], list[str]]:
    def make(f: Files, tmp: Path) -> list[str]:
        ckpt = _edited(f.checkpoint, tmp / "model", "model.yaml", old, new)
        return [
            "predict",
            "--checkpoint",
            ckpt,
            "--images",
            f.log / "images" / "000000.png",
            "--out",
            tmp / "pred",
        ]

    return make


def _plan_on(old: str, new: str) -> Callable[[Files, Path], list[str]]:
    def make(f: Files, tmp: Path) -> list[str]:
        log = _edited(f.log, tmp / "log", "log.yaml", old, new)
        return [
            "plan",
            "--checkpoint",
            f.checkpoint,
            "--log",
            log,
            "--frame",
            "0",
            "--out",
            tmp / "plan.png",
        ]

    return make


def _labels(*extra: str | Path) -> Callable[[Files, Path], list[str]]:
    def make(f: Files, tmp: Path) -> list[str]:
        args = [str(a).replace("AFILE", str(f.afile)) for a in extra]
        return ["labels", "--log", f.log, "--out", tmp / "out", "--quiet", *args]

    return make


@dataclass
class Case:
    id: str
    args: Callable[[Files, Path], list[str]]
    names: tuple[str, ...]
    """Strings the one stderr line must contain ("AFILE": the plain file's path)."""


GRASS = "name: tall grass, traversability: non_traversable, lethal: false"
CASES = [
    Case("lethal 'false'", _log_yaml(GRASS, GRASS.replace("false", "'false'")),
         ("log.yaml", "ontology[3].lethal", "'false'", "tall grass")),
    Case("lethal 0", _log_yaml("lethal: true}", "lethal: 0}"), ("log.yaml", "ontology[2].lethal")),
    Case("negative wheelbase", _log_yaml("wheelbase: 2.5", "wheelbase: -2.5"),
         ("log.yaml", "vehicle.wheelbase", "-2.5")),
    Case("negative length", _log_yaml("length: 3.5", "length: -3.5"),
         ("log.yaml", "vehicle.length", "-3.5")),
    Case("plan, negative wheelbase", _plan_on("wheelbase: 2.5", "wheelbase: -2.5"),
         ("log.yaml", "vehicle.wheelbase")),
    Case("plan, negative length", _plan_on("length: 3.5", "length: -3.5"),
         ("log.yaml", "vehicle.length")),
    Case("track_widht typo", _log_yaml("track_width: 1.6", "track_widht: 0.4"),
         ("log.yaml", "vehicle.track_widht", "unknown key", "track_width")),
    Case("ontology color [red, 1]", _log_yaml("color: [140, 110, 80]", "color: [red, 1]"),
         ("log.yaml", "ontology[1].color", "dirt")),
    Case("camera width '32'", _log_yaml("width: 32", "width: '32'"),
         ("log.yaml", "camera.width", "'32'")),
    Case("unknown top-level key", _log_yaml("name: tiny", "nmae: tiny"),
         ("log.yaml", "nmae", "unknown key")),
    Case("model.yaml input_width 321", _model_yaml("input_width: 64", "input_width: 321"),
         ("input_width", "321", "multiple of 16")),
    Case("model.yaml input_width '320'", _model_yaml("input_width: 64", "input_width: '320'"),
         ("model.yaml", "input_width", "'320'")),
    Case("model.yaml ema_alpha 2", _model_yaml("ema_alpha: 0.999", "ema_alpha: 2"),
         ("model.yaml", "ema_alpha")),
    Case("model.yaml decoder typo", _model_yaml("hidden: 16", "hiden: 16"),
         ("model.yaml", "decoder.hiden", "unknown key")),
    Case("--cache-dir a file", _labels("--cache-dir", "AFILE"), ("--cache-dir", "AFILE")),
    Case("--cache-dir below a file", _labels("--cache-dir", "AFILE/sub"),
         ("--cache-dir", "AFILE")),
    Case("--out a file", _labels("--out", "AFILE"), ("--out", "AFILE")),
    Case("--frames out of range", _labels("--frames", "2", "99"), ("frame positions", "99")),
]  # fmt: skip


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
@pytest.mark.slow
def test_bad_config_is_one_line(case: Case, files: Files, tmp_path: Path) -> None:
    result = run_vstrong(case.args(files, tmp_path))
    names = [str(files.afile) if n == "AFILE" else n for n in case.names]
    assert_one_line_error(result, *names)


# --- flags tyro cannot parse, and experiment configs ----------------------------------
#
# tyro reports a flag it cannot parse with a multi-line box and exit 2; the CLI turns it
# into one line naming the flag, exit 1. The experiments check their whole config before
# any work (a zero horizon or a negative rate used to fail minutes into the run, and
# --quick silently replaced the user's --config values).

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@dataclass
class FlagCase:
    id: str
    args: Callable[[Files, Path], list[str | Path]]
    names: tuple[str, ...]
    timeout: float = 300


FLAG_CASES = [
    FlagCase("replay --steps-per-frame abc",
             lambda f, tmp: ["replay", "--source", f.log, "--run", f.checkpoint, "--out",
                             tmp / "bag", "--steps-per-frame", "abc"],
             ("--steps-per-frame", "'abc'")),
    FlagCase("train --vehicle.track-width -1 (no such flag)",
             lambda f, tmp: ["train", "--log", f.log, "--out", tmp / "run",
                             "--vehicle.track-width", "-1"],
             ("Unrecognized options", "--vehicle.track-width")),
    FlagCase("train --epochs abc",
             lambda f, tmp: ["train", "--log", f.log, "--out", tmp / "run", "--epochs", "abc"],
             ("--config.optim.epochs", "'abc'")),
    FlagCase("train --lr without a value",
             lambda f, tmp: ["train", "--log", f.log, "--out", tmp / "run", "--lr"],
             ("--config.optim.lr",)),
    FlagCase("labels --frames x",
             lambda f, tmp: ["labels", "--log", f.log, "--out", tmp / "out", "--frames", "x"],
             ("--frames", "'x'")),
    FlagCase("logs check without the log", lambda f, tmp: ["logs", "check"],
             ("missing required", "PATH")),
    FlagCase("import folder --image-format gif",
             lambda f, tmp: ["import", "folder", "--images", tmp, "--camera-info", f.afile,
                             "--extrinsics", f.afile, "--poses", f.afile, "--out", tmp / "o",
                             "--image-format", "gif"],
             ("--image-format", "'gif'")),
    FlagCase("experiment online --config.max-rate-hz -3",
             lambda f, tmp: ["experiment", "online", "--out", tmp / "x", "--quiet",
                             "--config.max-rate-hz", "-3"],
             ("--config.max-rate-hz", "-3"), timeout=60),
    FlagCase("experiment online --config.train.labels.footprint.horizon 0",
             lambda f, tmp: ["experiment", "online", "--out", tmp / "x", "--quiet",
                             "--config.train.labels.footprint.horizon", "0"],
             ("--config.train.labels.footprint.horizon", "positive"), timeout=60),
    FlagCase("experiment online --quick keeps --config (horizon 0 refused, not replaced)",
             lambda f, tmp: ["experiment", "online", "--out", tmp / "x", "--quiet", "--quick",
                             "--config.train.labels.footprint.horizon", "0"],
             ("--config.train.labels.footprint.horizon", "positive"), timeout=60),
    FlagCase("experiment online --config.train.optim.lr -1",
             lambda f, tmp: ["experiment", "online", "--out", tmp / "x", "--quiet",
                             "--config.train.optim.lr", "-1"],
             ("--config.train.optim.lr", "-1"), timeout=60),
]  # fmt: skip


@pytest.mark.parametrize("case", FLAG_CASES, ids=[c.id for c in FLAG_CASES])
@pytest.mark.slow
def test_bad_flag_is_one_line(case: FlagCase, files: Files, tmp_path: Path) -> None:
    result = run_vstrong(case.args(files, tmp_path), timeout=case.timeout)
    line = assert_one_line_error(result, *case.names)
    assert "╭" not in result.stderr and "│" not in line
    assert not (tmp_path / "x").exists()  # the experiments wrote nothing


@pytest.mark.slow
def test_experiment_real_refuses_a_zero_import_size(tmp_path: Path) -> None:
    if not (DATA / "rellis3d-example").is_dir():
        pytest.skip(f"the RELLIS-3D example frame is not available at {DATA}")
    result = run_vstrong(
        ["experiment", "real", "--data", DATA, "--out", tmp_path / "x", "--quiet",
         "--config.resize", "0", "0"],
        timeout=120,
    )  # fmt: skip
    assert_one_line_error(result, "--config.resize 0 0", "16 pixels")
    assert not (tmp_path / "x").exists()
