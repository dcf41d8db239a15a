"""Baseline fixtures: the shared real EfficientNet-Lite0 encoder."""

from __future__ import annotations

import pytest

from vstrong.models.encoders import DEFAULT_ENCODER, Encoder, create_encoder


@pytest.fixture(scope="session")
def effnet() -> Encoder:
    return create_encoder(DEFAULT_ENCODER)
