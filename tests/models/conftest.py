"""Shared model fixtures: one real EfficientNet-Lite0 encoder (loading it takes ~0.3 s)
and tiny random SAM / DINOv2 folders written with ``save_pretrained``."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vstrong.models import ModelConfig, TraversabilityModel
from vstrong.models.encoders import Encoder, create_encoder

SMALL = {"input_width": 96, "input_height": 64}


@pytest.fixture(scope="session")
def effnet() -> Encoder:
    return create_encoder("efficientnet-lite0")


@pytest.fixture
def small_model(effnet) -> TraversabilityModel:
    """A fresh model on the shared (frozen, so safely shared) encoder, 96x64 input."""
    torch.manual_seed(0)
    return TraversabilityModel(ModelConfig(**SMALL), encoder=effnet)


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


@pytest.fixture(scope="session")
def tiny_sam_dir(tmp_path_factory) -> Path:
    return save_tiny_sam(tmp_path_factory.mktemp("weights") / "sam-vit-b")


@pytest.fixture(scope="session")
def tiny_dinov2_dir(tmp_path_factory) -> Path:
    return save_tiny_dinov2(tmp_path_factory.mktemp("weights") / "dinov2-small")
