"""Bad input to ``vstrong train / adapt / predict / export``, one row per mistake: exit 1,
one stderr line naming the flag or file, no traceback, and nothing written where a broken
model could be mistaken for a good one (see ``bad_input.py`` for the harness)."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from .bad_input import assert_one_line_error, run_vstrong

SMALL_INPUT = ["--config.model.input-width", "128", "--config.model.input-height", "96"]


@pytest.fixture(scope="module")
def log(tiny_forest_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A private copy of the tiny log: training caches labels and features inside it."""
    out = tmp_path_factory.mktemp("cli-train") / "log"
    shutil.copytree(tiny_forest_log, out)
    return out


@pytest.fixture(scope="module")
def run(log: Path) -> Path:
    """One tiny trained run (in-process; same config as ``SMALL_INPUT`` on the CLI, so the
    CLI rows below reuse its label and feature caches)."""
    from vstrong.models import ModelConfig
    from vstrong.training import TrainConfig, train

    out = log.parent / "run"
    cfg = TrainConfig(model=ModelConfig(input_width=128, input_height=96))
    train(cfg, [log], out, progress=False)
    return out


def _nan_first(t: torch.Tensor) -> torch.Tensor:
    t.view(-1)[0] = float("nan")
    return t


BROKEN: dict[str, tuple[str, Callable[[torch.Tensor], torch.Tensor], str]] = {
    # name: (tensor, edit, what the error says)
    "nan-weight": ("decoder", _nan_first, "NaN"),
    "nan-z": ("z", lambda t: t.fill_(float("nan")), "NaN"),
    "zero-z": ("z", torch.zeros_like, "z is zero"),
    "untrained": ("z_initialised", torch.zeros_like, "never initialised"),
}


@pytest.fixture(scope="module")
def broken(run: Path) -> dict[str, Path]:
    """Copies of ``run`` whose model is broken in each way of :data:`BROKEN`."""
    out = {}
    for name, (tensor, edit, _) in BROKEN.items():
        folder = run.parent / f"broken-{name}"
        shutil.copytree(run, folder)
        path = folder / "model.safetensors"
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata()
        tensors = load_file(str(path))
        if tensor == "decoder":
            tensor = next(k for k in tensors if k.startswith("decoder.") and "weight" in k)
        tensors[tensor] = edit(tensors[tensor].clone())
        save_file(tensors, str(path), metadata=meta)
        out[name] = folder
    return out


# --- train: hyper-parameters that make no sense are refused before any work ----------

TRAIN_FLAGS = [
    (["--epochs", "0"], "--epochs"),
    (["--epochs", "-1"], "--epochs"),
    (["--batch-size", "0"], "--batch-size"),
    (["--batch-size", "-2"], "--batch-size"),
    (["--lr", "nan"], "--lr"),
    (["--lr", "-1"], "--lr"),
    (["--config.optim.lr", "inf"], "--lr"),
    (["--config.checkpoint-every", "0"], "--config.checkpoint-every"),
    (["--max-frames", "0"], "--max-frames"),
    (["--mask-weight", "1.5"], "--mask-weight"),
    (["--mask-weight", "-0.1"], "--mask-weight"),
    (["--mask-weight", "nan"], "--mask-weight"),
    (["--config.loss.tau", "0"], "--config.loss.tau"),
    (["--config.loss.tau", "-0.05"], "--config.loss.tau"),
    (["--config.loss.form", "nope"], "--config.loss.form"),
    (["--device", "banana"], "--device"),
    (["--proposer", "nope"], "--proposer"),
]


@pytest.mark.parametrize(("args", "flag"), TRAIN_FLAGS, ids=[" ".join(a) for a, _ in TRAIN_FLAGS])
@pytest.mark.slow
def test_train_refuses_nonsense_flags(args: list[str], flag: str, log: Path, tmp_path: Path):
    out = tmp_path / "run"
    result = run_vstrong(["train", "--log", log, "--out", out, "--quiet", *args])
    line = assert_one_line_error(result, flag)
    # ours say "must be ..."; tyro's, for a word that is none of a Literal's, "Expected one of"
    assert "must be" in line or "Expected one of" in line
    assert not out.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.slow
def test_train_refuses_cuda_without_cuda(log: Path, tmp_path: Path):
    out = tmp_path / "run"
    result = run_vstrong(["train", "--log", log, "--out", out, "--device", "cuda"])
    assert_one_line_error(result, "--device cuda", "CUDA is not available")
    assert not out.exists()


@pytest.mark.slow
def test_train_refuses_no_logs(tmp_path: Path):
    out = tmp_path / "run"
    result = run_vstrong(["train", "--log", "--out", out])
    assert_one_line_error(result, "at least one log", "--log")
    assert not out.exists()


@pytest.mark.slow
def test_train_stops_on_divergence_and_saves_no_model(log: Path, run: Path, tmp_path: Path):
    out = tmp_path / "run"
    result = run_vstrong(
        ["train", "--log", log, "--out", out, "--quiet", "--lr", "1e12", *SMALL_INPUT]
    )
    assert_one_line_error(result, "training diverged at step", "--lr")
    assert not (out / "model.safetensors").exists()
    assert not (out / "state").exists()


@pytest.mark.slow
def test_train_refuses_pickled_dinov2_weights(log: Path, tmp_path: Path):
    import pickle

    from tests.support.models import save_tiny_dinov2

    weights = save_tiny_dinov2(tmp_path / "dinov2-small")
    (weights / "model.safetensors").unlink()
    (weights / "pytorch_model.bin").write_bytes(pickle.dumps({"not": "safetensors"}))
    out = tmp_path / "run"
    args = ["--encoder", "dinov2-small", "--config.model.encoder-weights", weights]
    result = run_vstrong(["train", "--log", log, "--out", out, "--quiet", *args])
    assert_one_line_error(result, str(weights), "pytorch_model.bin", "safetensors")
    assert not (out / "model.safetensors").exists()


# --- adapt ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "flag"),
    [(["--epochs", "0"], "--epochs"), (["--frames", "0"], "--frames"), (["--lr", "nan"], "--lr")],
)
@pytest.mark.slow
def test_adapt_refuses_nonsense_flags(
    args: list[str], flag: str, run: Path, log: Path, tmp_path: Path
):
    out = tmp_path / "fs"
    result = run_vstrong(["adapt", "--checkpoint", run, "--log", log, "--out", out, *args])
    assert_one_line_error(result, flag)
    assert not out.exists()


@pytest.mark.slow
def test_adapt_stops_on_divergence(run: Path, log: Path, tmp_path: Path):
    out = tmp_path / "fs"
    result = run_vstrong(
        [
            "adapt",
            "--checkpoint",
            run,
            "--log",
            log,
            "--out",
            out,
            "--quiet",
            "--frames",
            "4",
            "--lr",
            "1e12",
        ]
    )
    assert_one_line_error(result, "training diverged at step")
    assert not (out / "model.safetensors").exists()


# adapt loads through the same checks as predict (every kind is a predict row below)
@pytest.mark.parametrize("kind", ["nan-weight", "untrained"])
@pytest.mark.slow
def test_adapt_refuses_a_broken_checkpoint(
    kind: str, broken: dict[str, Path], log: Path, tmp_path: Path
):
    out = tmp_path / "fs"
    result = run_vstrong(["adapt", "--checkpoint", broken[kind], "--log", log, "--out", out])
    assert_one_line_error(result, str(broken[kind] / "model.safetensors"), BROKEN[kind][2])
    assert not out.exists()


# --- predict / export -------------------------------------------------------------------


@pytest.mark.slow
def test_predict_refuses_no_images(run: Path, tmp_path: Path):
    out = tmp_path / "pred"
    result = run_vstrong(["predict", "--checkpoint", run, "--images", "--out", out])
    assert_one_line_error(result, "--images")
    assert not out.exists()


@pytest.mark.parametrize("kind", list(BROKEN))
@pytest.mark.slow
def test_predict_refuses_a_broken_checkpoint(
    kind: str, broken: dict[str, Path], log: Path, tmp_path: Path
):
    out = tmp_path / "pred"
    image = sorted((log / "images").iterdir())[0]
    result = run_vstrong(["predict", "--checkpoint", broken[kind], "--images", image, "--out", out])
    assert_one_line_error(result, str(broken[kind] / "model.safetensors"), BROKEN[kind][2])
    assert not out.exists()


@pytest.mark.parametrize("kind", ["nan-weight", "zero-z"])
@pytest.mark.slow
def test_export_refuses_a_broken_checkpoint(kind: str, broken: dict[str, Path], tmp_path: Path):
    onnx = tmp_path / "model.onnx"
    result = run_vstrong(["export", "--checkpoint", broken[kind], "--onnx", onnx])
    assert_one_line_error(result, str(broken[kind] / "model.safetensors"), BROKEN[kind][2])
    assert not onnx.exists()
