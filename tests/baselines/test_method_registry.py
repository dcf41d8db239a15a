"""A fourth method, registered inside this test (no library file edited): it trains,
saves, loads and predicts through the public API, as the built-in ones do."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from vstrong.inference.predictor import Predictor
from vstrong.logs import Log
from vstrong.methods import (
    Method,
    MethodModel,
    get_method,
    load_checkpoint,
    method_names,
    method_of,
    register_method,
    save_checkpoint,
    train_method,
    unregister_method,
)
from vstrong.models import CheckpointError, ModelConfig
from vstrong.models.encoders import normalise_images
from vstrong.models.model import encoder_for
from vstrong.models.preprocess import resize_images
from vstrong.training import TrainConfig, TrainResult


@dataclass
class ColourSettings:
    scale: float = 2.0
    """Colour distance (in normalised units) that gives score -1."""


class ColourModel(nn.Module):
    """Score = 1 - 2 min(1, |x - c| / scale): how close a pixel's colour is to the mean
    colour ``c`` of the training images."""

    colour: Tensor

    def __init__(self, model_config: ModelConfig, config: ColourSettings) -> None:
        super().__init__()
        self.model_config, self.config = model_config, config
        self.encoder = encoder_for(model_config)
        self.register_buffer("colour", torch.zeros(3))

    @property
    def input_size(self) -> tuple[int, int]:
        return (self.model_config.input_width, self.model_config.input_height)

    def forward(self, x: Tensor) -> Tensor:
        d = (x - self.colour.view(1, 3, 1, 1)).norm(dim=1) / self.config.scale
        return 1.0 - 2.0 * d.clamp(max=1.0)

    def trainable_state_dict(self) -> dict[str, Tensor]:
        return {k: v for k, v in self.state_dict().items() if not k.startswith("encoder.")}


def _fit(
    config: tuple[TrainConfig, ColourSettings],
    logs: Sequence[str | Path | Log],
    out: Path,
    resume: bool = True,
    progress: bool = True,
) -> TrainResult:
    tc, settings = config
    model = ColourModel(tc.model, settings)
    meta = model.encoder.meta
    pixels = []
    for path in logs:
        log = Log.open(path)
        for i in range(len(log)):
            img = resize_images([log.load_image(i)], model.input_size)[0]
            pixels.append(normalise_images(img, meta.mean, meta.std)[0].flatten(1))
    model.colour.copy_(torch.cat(pixels, dim=1).mean(1))
    save_checkpoint(model, out)
    return TrainResult(Path(out), steps=1, frames=len(pixels))


COLOUR = Method(
    name="colour",
    label="Mean colour",
    model_class=ColourModel,
    config_class=TrainConfig,
    fit=_fit,
    from_train_config=lambda tc, s: (tc, s or ColourSettings()),
    build=ColourModel,
    settings_class=ColourSettings,
)


@pytest.fixture
def colour_method() -> Iterator[Method]:
    register_method(COLOUR)
    try:
        yield COLOUR
    finally:
        unregister_method("colour")


@pytest.mark.slow
def test_a_registered_method_trains_saves_loads_and_predicts(
    colour_method: Method, tiny_forest_log: Path, tmp_path: Path
) -> None:
    assert "colour" in method_names() and get_method("colour") is colour_method
    out = tmp_path / "run"
    tc = TrainConfig(model=ModelConfig(input_width=128, input_height=96))
    result = train_method("colour", tc, [tiny_forest_log], out, colour=ColourSettings(scale=3.0))
    assert result.frames == len(Log.open(tiny_forest_log))
    assert method_of(out) == "colour"

    model = load_checkpoint(out)
    assert isinstance(model, ColourModel) and isinstance(model, MethodModel)
    assert model.config == ColourSettings(scale=3.0) and model.input_size == (128, 96)
    assert float(model.colour.abs().sum()) > 0  # fitted, and read back

    image = Log.open(tiny_forest_log).load_image(0)
    pred = Predictor.from_checkpoint(out)(image)
    assert pred.score.shape == image.shape[:2]
    assert -1.0 <= float(pred.score.min()) <= float(pred.score.max()) <= 1.0
    # the fitted colour itself scores 1 (a known answer through the whole Predictor path)
    x = model.colour.view(1, 3, 1, 1).expand(1, 3, 96, 128)
    with torch.no_grad():
        assert torch.allclose(model(x), torch.ones(1, 96, 128))
    np.testing.assert_allclose(pred.cost, (1 - pred.score) / 2, atol=1e-6)


@pytest.mark.slow
def test_the_generic_reader_refuses_a_broken_model_of_any_method(
    colour_method: Method, tiny_forest_log: Path, tmp_path: Path
) -> None:
    model = ColourModel(ModelConfig(input_width=128, input_height=96), ColourSettings())
    save_checkpoint(model, tmp_path / "ok")
    assert torch.equal(load_checkpoint(tmp_path / "ok").colour, model.colour)
    model.colour.fill_(float("nan"))
    with pytest.raises(CheckpointError, match="refusing to save a broken model"):
        save_checkpoint(model, tmp_path / "bad")
    unregister_method("colour")
    with pytest.raises(CheckpointError, match=r"ok/model\.yaml.*unknown method 'colour'"):
        load_checkpoint(tmp_path / "ok")


def test_every_built_in_model_follows_the_protocol_and_is_found_by_class(effnet) -> None:
    from vstrong.baselines import SchmidConfig, SchmidModel, SeoConfig, SeoModel
    from vstrong.methods import METHODS, method_of_model
    from vstrong.models import TraversabilityModel

    mc = ModelConfig(input_width=128, input_height=96)
    models = [
        TraversabilityModel(mc, encoder=effnet),
        SchmidModel(mc, SchmidConfig(), encoder=effnet),
        SeoModel(mc, SeoConfig(), encoder=effnet),
    ]
    for name, model in zip(METHODS, models, strict=True):
        assert isinstance(model, MethodModel)
        assert method_of_model(model).name == name
        assert get_method(name).model_class is type(model)
    with pytest.raises(TypeError, match="not the model of a registered method"):
        method_of_model(nn.Linear(2, 2))
