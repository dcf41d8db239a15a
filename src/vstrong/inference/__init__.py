"""Inference: :class:`Predictor` (numpy images in, score/cost out), files, ONNX export."""

from vstrong.inference.export import CostModule, export_onnx
from vstrong.inference.files import COST_PNG_SCALE, cost_overlay, predict_images, write_prediction
from vstrong.inference.predictor import Prediction, Predictor

__all__ = [
    "COST_PNG_SCALE",
    "CostModule",
    "Prediction",
    "Predictor",
    "cost_overlay",
    "export_onnx",
    "predict_images",
    "write_prediction",
]
