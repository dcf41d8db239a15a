"""ONNX export of encoder + decoder + z: normalised image in, cost map out."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import Tensor, nn

from vstrong.models.calibration import model_calibration
from vstrong.models.checkpoint import check_model
from vstrong.utils.atomic import atomic_write_bytes


class CostModule(nn.Module):
    """``(B, 3, H, W)`` normalised image → ``(B, H, W)`` calibrated cost in [0, 1] (the
    exported graph; the model's calibration is baked in as constants)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model
        self.calibration = model_calibration(model)

    def forward(self, x: Tensor) -> Tensor:
        """Cost at the input resolution: every method's forward gives the score in [-1, 1]."""
        return self.calibration.cost_torch(self.model(x))


def export_onnx(
    model: nn.Module, path: str | Path, opset: int = 17, dynamic_batch: bool = True
) -> Path:
    """Write an ONNX model computing the cost map from a normalised image.

    Input ``image``: ``(B, 3, H, W)`` float32, RGB in [0, 1] normalised with
    ``model.encoder.meta.mean/std``, H x W the model input size (fixed in the graph).
    Output ``cost``: ``(B, H, W)`` float32. ``z`` is baked in as a constant. Written
    atomically. Uses the TorchScript-based exporter (``dynamo=False``), which needs only
    the ``onnx`` package.

    Raises:
        CheckpointError: the model is broken (NaN / infinite weights, ``z`` zero or never
            initialised; see :func:`vstrong.models.checkpoint.broken_reason`): a graph
            baking it in would give NaN or 0.5 everywhere. Nothing is written.
    """
    path = Path(path)
    check_model(model, f"ONNX export to {path}")
    W, H = model.input_size
    module = CostModule(model).eval().to("cpu", memory_format=torch.contiguous_format)
    example = torch.zeros(1, 3, H, W)
    tmp = path.with_name(f".{path.name}.export.tmp")
    try:
        with warnings.catch_warnings():
            # tracing warns about Python ints computed from shapes (the SAME padding); the
            # shapes are fixed by the export, so those constants are right
            warnings.simplefilter("ignore", category=torch.jit.TracerWarning)
            warnings.simplefilter("ignore", category=DeprecationWarning)
            torch.onnx.export(
                module,
                (example,),
                str(tmp),
                dynamo=False,
                opset_version=opset,
                input_names=["image"],
                output_names=["cost"],
                dynamic_axes=(
                    {"image": {0: "batch"}, "cost": {0: "batch"}} if dynamic_batch else None
                ),
            )
        atomic_write_bytes(path, tmp.read_bytes())
    finally:
        tmp.unlink(missing_ok=True)
    return path
