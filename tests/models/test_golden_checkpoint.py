"""A checkpoint written before camera rigs loads and predicts exactly as it did."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.support.models import save_tiny_checkpoint
from vstrong.inference import Predictor

GOLDEN = Path(__file__).parent / "golden"


def test_old_checkpoint_predicts_the_stored_costs() -> None:
    predictor = Predictor.from_checkpoint(GOLDEN / "checkpoint-v1", backend="torch")
    image = np.load(GOLDEN / "checkpoint-v1-input.npy")
    cost = predictor.predict(image).cost
    want = np.load(GOLDEN / "checkpoint-v1-cost.npy")
    assert cost.shape == want.shape == image.shape[:2]
    # Float kernels may differ in the last bits between CPUs; a changed model or
    # preprocessing moves costs by far more.
    np.testing.assert_allclose(cost, want, atol=1e-4)


def test_a_new_one_camera_checkpoint_is_written_as_before(tmp_path: Path) -> None:
    save_tiny_checkpoint(tmp_path / "run")
    assert (tmp_path / "run" / "model.yaml").read_bytes() == (
        GOLDEN / "checkpoint-v1" / "model.yaml"
    ).read_bytes()
