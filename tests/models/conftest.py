"""Shared model fixtures: one real EfficientNet-Lite0 encoder (loading it takes ~0.3 s)
and tiny random SAM / DINOv2 folders written with ``save_pretrained``."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tests.support.models import SMALL, save_tiny_dinov2, save_tiny_sam
from vstrong.models import ModelConfig, TraversabilityModel
from vstrong.models.encoders import DEFAULT_ENCODER, Encoder, create_encoder


@pytest.fixture(scope="session")
def effnet() -> Encoder:
    return create_encoder(DEFAULT_ENCODER)


@pytest.fixture
def small_model(effnet) -> TraversabilityModel:
    """A fresh model on the shared (frozen, so safely shared) encoder, 96x64 input."""
    torch.manual_seed(0)
    return TraversabilityModel(ModelConfig(**SMALL), encoder=effnet)


@pytest.fixture(scope="session")
def tiny_sam_dir(tmp_path_factory) -> Path:
    return save_tiny_sam(tmp_path_factory.mktemp("weights") / "sam-vit-b")


@pytest.fixture(scope="session")
def tiny_dinov2_dir(tmp_path_factory) -> Path:
    return save_tiny_dinov2(tmp_path_factory.mktemp("weights") / "dinov2-small")
