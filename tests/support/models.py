"""Model test helpers: the small model input size and tiny random SAM / DINOv2 folders
written with ``save_pretrained``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch


def save_tiny_sam(folder: Path) -> Path:
    transformers = pytest.importorskip("transformers")
    vision = {
        "hidden_size": 32,
        "output_channels": 16,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "image_size": 64,
        "patch_size": 16,
        "mlp_dim": 64,
        "window_size": 2,
        "global_attn_indexes": [1],
    }
    torch.manual_seed(0)
    transformers.SamModel(transformers.SamConfig(vision_config=vision)).save_pretrained(folder)
    return folder


def save_tiny_dinov2(folder: Path) -> Path:
    transformers = pytest.importorskip("transformers")
    cfg = transformers.Dinov2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        image_size=28,
        patch_size=14,
    )
    torch.manual_seed(0)
    transformers.Dinov2Model(cfg).save_pretrained(folder)
    return folder


SMALL = {"input_width": 96, "input_height": 64}


def save_tiny_checkpoint(folder: Path, width: int = 96, height: int = 64) -> Path:
    """A small real model (the default encoder, random decoder and z) as a run folder."""
    import torch
    import torch.nn.functional as F  # noqa: N812

    from vstrong.models import ModelConfig, TraversabilityModel, save_model
    from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder

    torch.manual_seed(0)
    model = TraversabilityModel(
        ModelConfig(input_width=width, input_height=height),
        encoder=create_encoder(DEFAULT_ENCODER),
    )
    model.update_z(F.normalize(torch.randn(4, 64), dim=1))
    save_model(with_calibration(model).eval(), folder)
    return folder


def with_calibration(model: Any) -> Any:
    """``model`` with a fitted-looking calibration (as every trained checkpoint has), so a
    test's hand-made checkpoint loads without the uncalibrated-model warning line."""
    from vstrong.models.calibration import Calibration

    model.calibration = Calibration((-0.5, 0.0, 0.5), (0.9, 0.5, 0.1), 1e-3, "isotonic", {})
    return model
