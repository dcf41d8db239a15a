from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from vstrong.models import ModelConfig, TraversabilityModel, save_model
from vstrong.models.encoders import DEFAULT_ENCODER, Encoder, create_encoder


@pytest.fixture(scope="session")
def effnet_inf() -> Encoder:
    return create_encoder(DEFAULT_ENCODER)


@pytest.fixture
def model(effnet_inf) -> TraversabilityModel:
    torch.manual_seed(0)
    m = TraversabilityModel(ModelConfig(input_width=96, input_height=64), encoder=effnet_inf)
    m.update_z(F.normalize(torch.randn(4, 64), dim=1))
    return m.eval()


@pytest.fixture
def checkpoint(model, tmp_path) -> Path:
    save_model(model, tmp_path / "run")
    return tmp_path / "run"


@pytest.fixture
def rgb() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (120, 180, 3), dtype=np.uint8)
