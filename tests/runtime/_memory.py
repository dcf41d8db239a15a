"""Fixtures of the uncertainty tests of the runtime, replay and the ROS 1 node: a predictor
with a scripted uncertainty, and a small real checkpoint with a feature memory."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from tests.runtime._helpers import HEIGHT, F, H, W

ArrayFn = Callable[[np.ndarray], np.ndarray]


class UncertainPredictor:
    """``cost_fn(image)`` as the cost and ``unc_fn(image)`` as the uncertainty (None: the
    prediction has none, as a model without a feature memory)."""

    def __init__(self, cost_fn: ArrayFn | None = None, unc_fn: ArrayFn | None = None) -> None:
        self.cost_fn = cost_fn or (lambda img: np.full(img.shape[:2], 0.3, np.float32))
        self.unc_fn = unc_fn

    def __call__(self, image: np.ndarray) -> SimpleNamespace:
        unc = None if self.unc_fn is None else np.asarray(self.unc_fn(image), np.float32)
        return SimpleNamespace(cost=np.asarray(self.cost_fn(image), np.float32), uncertainty=unc)


def down_footprint(
    origin: tuple[float, float], resolution: float, w: int = W, h: int = H
) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) row and column of the cell each pixel of the downward camera of
    :mod:`tests.runtime._helpers` (HEIGHT m above the base origin, the robot at the odom
    origin, yaw 0) falls in, by hand: pixel (col, row) looks at x = (cy - row) HEIGHT / F,
    y = (cx - col) HEIGHT / F (image rows along -x, columns along -y)."""
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    cx, cy = (w - 1) / 2, (h - 1) / 2
    x = (cy - rows) * HEIGHT / F
    y = (cx - cols) * HEIGHT / F
    cell_r = np.floor((y - origin[1]) / resolution).astype(int)
    cell_c = np.floor((x - origin[0]) / resolution).astype(int)
    return cell_r, cell_c


def model_with_memory(
    width: int = 64, height: int = 48, z: bool = True, encoder: Any = None
) -> Any:
    """A small real model (the default encoder or ``encoder``, random decoder, z set
    unless ``z`` is False) with a feature memory fitted on random inputs, in eval mode:
    its predictions carry an uncertainty."""
    import torch
    import torch.nn.functional as TF  # noqa: N812

    from vstrong.models import ModelConfig, TraversabilityModel
    from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
    from vstrong.models.uncertainty import UncertaintyConfig, fit_memory

    torch.manual_seed(0)
    model = TraversabilityModel(
        ModelConfig(input_width=width, input_height=height),
        encoder=encoder if encoder is not None else create_encoder(DEFAULT_ENCODER),
    ).eval()
    if z:
        model.update_z(TF.normalize(torch.randn(4, model.dim), dim=1))
    with torch.no_grad():
        feats = model.encode(torch.randn(4, 3, height, width), levels=model.decoder.used)
    frames = [[f[i] for f in feats] for i in range(4)]
    cfg = UncertaintyConfig(size=16, dim=8, candidates=100)
    model.memory = fit_memory(frames[:3], frames[3:], cfg, levels=model.decoder.used)
    return model


def save_checkpoint_with_memory(folder: Path, width: int = 64, height: int = 48) -> Path:
    """:func:`model_with_memory` with a fitted-looking calibration, as a run folder."""
    from tests.support.models import with_calibration
    from vstrong.models import save_model

    save_model(with_calibration(model_with_memory(width, height)).eval(), folder)
    return folder
