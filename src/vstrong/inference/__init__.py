"""Inference: :class:`Predictor` (numpy images in, score/cost out), files, ONNX export."""

from vstrong.inference.export import CostModule, export_onnx
from vstrong.inference.files import (
    COST_PNG_SCALE,
    COST_PNG_UNKNOWN,
    cost_from_png16,
    cost_overlay,
    cost_to_png16,
    predict_images,
    write_prediction,
)
from vstrong.inference.predictor import Prediction, Predictor

__all__ = [
    "COST_PNG_SCALE",
    "COST_PNG_UNKNOWN",
    "CostModule",
    "Prediction",
    "Predictor",
    "cost_from_png16",
    "cost_overlay",
    "cost_to_png16",
    "export_onnx",
    "predict_images",
    "write_prediction",
]
