"""The feature memory: novelty high off the training distribution and low on it, the
projection against a naive reference, the checkpoint round trip and the refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from tests.support.models import SMALL
from vstrong.inference import Predictor
from vstrong.models import ModelConfig, TraversabilityModel
from vstrong.models.checkpoint import CheckpointError, load_model, save_model
from vstrong.models.uncertainty import (
    MAX_MEMORY,
    FeatureMemory,
    UncertaintyConfig,
    UncertaintyError,
    combine,
    fit_memory,
    stacked_cells,
)
from vstrong.utils.errors import ConfigError

C0, C1 = 6, 4  # channels of a fine (6x8) and a coarse (3x4) level


def frame(rng: np.random.Generator, centres: list[np.ndarray]) -> list[torch.Tensor]:
    """Two feature levels whose cells are drawn around the given cluster centres (each
    centre is a (C0 + C1,) vector; the left half of the image gets the first, the right
    half the last), with a little noise."""
    fine = np.zeros((C0, 6, 8))
    coarse = np.zeros((C1, 3, 4))
    for half, c in ((slice(0, 4), centres[0]), (slice(4, 8), centres[-1])):
        fine[:, :, half] = c[:C0, None, None]
    for half, c in ((slice(0, 2), centres[0]), (slice(2, 4), centres[-1])):
        coarse[:, :, half] = c[C0:, None, None]
    fine += rng.normal(0, 0.05, fine.shape)
    coarse += rng.normal(0, 0.05, coarse.shape)
    return [torch.tensor(fine, dtype=torch.float32), torch.tensor(coarse, dtype=torch.float32)]


@pytest.fixture(scope="module")
def clusters() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    return {k: rng.normal(0, 1, C0 + C1) * 3 for k in ("grass", "trail", "alien")}


@pytest.fixture(scope="module")
def memory(clusters) -> FeatureMemory:
    rng = np.random.default_rng(0)
    train = [frame(rng, [clusters["grass"], clusters["trail"]]) for _ in range(12)]
    ref = [frame(rng, [clusters["trail"], clusters["grass"]]) for _ in range(4)]
    cfg = UncertaintyConfig(size=32, dim=5, candidates=200)
    return fit_memory(train, ref, cfg, levels=2)


def test_novelty_is_high_off_the_training_distribution_and_low_on_it(memory, clusters):
    rng = np.random.default_rng(1)
    familiar = frame(rng, [clusters["grass"], clusters["trail"]])
    strange = frame(rng, [clusters["trail"], clusters["alien"]])
    n_fam = memory.novelty([f[None] for f in familiar])[0]
    n_new = memory.novelty([f[None] for f in strange])[0]
    assert n_fam.shape == (6, 8)
    assert float(n_fam.max()) < 0.5  # familiar cells stay under the 99th-percentile mark
    # the left half is familiar trail, the right half the unseen cluster; the column at
    # the boundary mixes the two through the coarse level's upsampling
    assert float(n_new[:, :3].max()) < 0.5
    assert float(n_new[:, 5:].min()) > 0.95


def test_distance_matches_a_naive_reference(memory, clusters):
    rng = np.random.default_rng(2)
    feats = frame(rng, [clusters["alien"], clusters["grass"]])
    got = memory.distance([f[None] for f in feats])[0].double()
    # naive: upsample and concatenate every level, apply the concatenated projection,
    # then the nearest bank entry by brute force
    cells = stacked_cells(feats).double()  # (48, C0 + C1)
    a = torch.cat([w.double() for w in memory.level_weights()], dim=1)  # (dim, C)
    y = cells @ a.T + memory.bias.double()
    bank = memory.bank.double()
    want = torch.tensor([min(float(torch.linalg.norm(q - m)) for m in bank) for q in y])
    np.testing.assert_allclose(got.flatten(), want, rtol=1e-4, atol=1e-4)


def test_a_bank_entry_is_at_distance_zero(clusters):
    rng = np.random.default_rng(3)
    train = [frame(rng, [clusters["grass"], clusters["trail"]]) for _ in range(2)]
    # every cell a candidate and in the memory (a reference frame sets the scale, so no
    # cell is kept out of the candidates for it)
    n = 2 * (48 + 0)
    cfg = UncertaintyConfig(size=n, dim=C0 + C1, candidates=n)
    mem = fit_memory(train, train[1:], cfg, levels=1)
    d = mem.distance([train[0][0][None]])
    assert float(d.max()) < 1e-3


def test_combine_known_values():
    nov = np.array([0.0, 0.0, 0.5, 1.0, 0.2], np.float32)
    cost = np.array([0.0, 0.5, 0.0, 0.9, np.nan], np.float32)
    u = combine(nov, cost, 1.0)
    np.testing.assert_allclose(u[:4], [0.0, 1.0, 0.5, 1.0], atol=1e-6)
    assert np.isnan(u[4])
    np.testing.assert_allclose(combine(nov, cost, 0.0)[:4], nov[:4])
    # half weight: 1 - (1 - 0) (1 - 0.5 * 0.2) at cost 0.9
    np.testing.assert_allclose(combine(np.float32([0.0]), np.float32([0.9]), 0.5), [0.1], atol=1e-6)


def test_refusals(memory):
    w = memory.level_weights()
    with pytest.raises(UncertaintyError, match="non-finite values in bank"):
        FeatureMemory(w, memory.bias, memory.bank * float("nan"), 0.1, 1.0)
    with pytest.raises(UncertaintyError, match="at most"):
        big = torch.zeros(MAX_MEMORY + 1, memory.dim)
        FeatureMemory(w, memory.bias, big, 0.1, 1.0)
    with pytest.raises(UncertaintyError, match="d50 < d99"):
        FeatureMemory(w, memory.bias, memory.bank, 1.0, 1.0)
    with pytest.raises(UncertaintyError, match="inconsistent shapes"):
        FeatureMemory(w, memory.bias[:-1], memory.bank, 0.1, 1.0)
    with pytest.raises(UncertaintyError, match="reads 2 encoder levels"):
        memory.distance([torch.zeros(1, C0, 6, 8)])
    with pytest.raises(ConfigError, match=r"--config\.uncertainty\.size .*key uncertainty\.size"):
        UncertaintyConfig(size=0).validate()
    with pytest.raises(ConfigError, match=r"uncertainty\.candidates must be an integer >= size"):
        UncertaintyConfig(size=100, candidates=10).validate()
    with pytest.raises(ConfigError, match=r"--config\.uncertainty\.ambiguity-weight"):
        UncertaintyConfig(ambiguity_weight=True).validate()


@pytest.fixture
def vmodel_with_memory(effnet) -> TraversabilityModel:
    torch.manual_seed(0)
    model = TraversabilityModel(ModelConfig(**SMALL), encoder=effnet).eval()
    model.update_z(F.normalize(torch.randn(3, model.dim), dim=1))
    x = torch.randn(4, 3, SMALL["input_height"], SMALL["input_width"])
    feats = model.encode(x, levels=model.decoder.used)
    frames = [[f[i] for f in feats] for i in range(4)]
    cfg = UncertaintyConfig(size=16, dim=8, candidates=100)
    model.memory = fit_memory(frames[:3], frames[3:], cfg, levels=model.decoder.used)
    return model


@pytest.mark.parametrize("writer", ["save_model", "save_checkpoint"])
def test_checkpoint_round_trip(vmodel_with_memory, tmp_path, writer):
    # both writers (the trainer's and the method registry's, which the online learner uses)
    # must keep the memory's record with its tensors
    from vstrong.methods import save_checkpoint

    model = vmodel_with_memory
    {"save_model": save_model, "save_checkpoint": save_checkpoint}[writer](model, tmp_path / "run")
    back = load_model(tmp_path / "run")
    assert back.memory is not None
    for a, b in zip(
        model.memory.state_dict().values(), back.memory.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(a, b)
    img = np.random.default_rng(1).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    p1, p2 = Predictor(model)(img), Predictor(back)(img)
    assert p1.uncertainty is not None and p1.uncertainty.shape == (64, 96)
    assert p1.uncertainty.dtype == np.float32
    np.testing.assert_allclose(p1.uncertainty, p2.uncertainty, atol=1e-6)
    assert Predictor(back, uncertainty=False)(img).uncertainty is None


def test_a_model_without_memory_predicts_no_uncertainty(small_model):
    small_model.update_z(F.normalize(torch.randn(2, small_model.dim), dim=1))
    img = np.zeros((64, 96, 3), np.uint8)
    assert Predictor(small_model.eval())(img).uncertainty is None


def test_a_half_written_or_broken_memory_is_refused(vmodel_with_memory, tmp_path):
    import yaml

    save_model(vmodel_with_memory, tmp_path / "run")
    doc = yaml.safe_load((tmp_path / "run" / "model.yaml").read_text())
    doc.pop("uncertainty")
    (tmp_path / "run" / "model.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(CheckpointError, match="half there"):
        load_model(tmp_path / "run")
    save_model(vmodel_with_memory, tmp_path / "run2")
    doc = yaml.safe_load((tmp_path / "run2" / "model.yaml").read_text())
    doc["uncertainty"]["d50"] = 5.0
    doc["uncertainty"]["ambiguity_weight"] = 3.0
    (tmp_path / "run2" / "model.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(CheckpointError, match="ambiguity_weight"):
        load_model(tmp_path / "run2")


def _bank_memory(bank: list[list[float]], d50: float = 0.5, d99: float = 2.0) -> FeatureMemory:
    """A 2-d memory with an identity projection of one 2-channel level."""
    return FeatureMemory([torch.eye(2)], torch.zeros(2), torch.tensor(bank), d50, d99)


def test_new_entries_continue_k_center_from_the_bank() -> None:
    mem = _bank_memory([[0.0, 0.0], [10.0, 0.0]])
    cells = torch.tensor(
        [
            [0.1, 0.0],  # familiar: within d50 of an entry
            [5.0, 5.0],  # far from both entries
            [5.2, 5.0],  # next to the cell above: one pick describes both
            [0.0, -8.0],  # far, and the farthest of all
        ]
    )
    picked = mem.new_entries(cells, limit=10)
    # farthest first ([0, -8] is 8 from the bank, [5, 5] 7.07, [5.2, 5] 6.93 from [10, 0]),
    # then [5.2, 5] is 0.2 from the pick [5, 5], within d50: stop
    torch.testing.assert_close(picked, torch.tensor([[0.0, -8.0], [5.0, 5.0]]))
    torch.testing.assert_close(mem.new_entries(cells, limit=1), torch.tensor([[0.0, -8.0]]))
    assert mem.new_entries(cells[:1], limit=10).shape == (0, 2)


def test_appended_entries_make_cells_familiar_and_the_oldest_go_first() -> None:
    mem = _bank_memory([[0.0, 0.0], [10.0, 0.0]])
    far = torch.tensor([[3.0, 3.0]])

    def novelty_at(p: torch.Tensor) -> float:
        return float(mem.novelty([p.reshape(1, 2, 1, 1)]))

    before = novelty_at(far)
    assert mem.append(torch.tensor([[3.0, 3.0], [6.0, 6.0]]), online_cap=3) == 2
    assert novelty_at(far) < 1e-6 < before  # the driven-over cell is now familiar
    assert mem.size == 4 and mem.info["online_entries"] == 2
    # past the cap the oldest added entry goes; the trained ones stay
    mem.append(torch.tensor([[7.0, 7.0], [8.0, 8.0]]), online_cap=3)
    expect = [[0.0, 0.0], [10.0, 0.0], [8.0, 8.0], [6.0, 6.0], [7.0, 7.0]]
    torch.testing.assert_close(mem.bank, torch.tensor(expect))
    torch.testing.assert_close(mem.bank_sq, (mem.bank**2).sum(1))
    assert mem.info == {"trained_entries": 2, "online_entries": 3, "online_added": 4}
    assert mem.append(torch.zeros(0, 2), online_cap=3) == 0


def test_a_memory_larger_than_its_frames_still_gets_a_scale(clusters) -> None:
    # One frame of 48 cells and room for 64 entries: the memory could hold every cell,
    # and a scale measured on those cells would be 0 and call all else unfamiliar.
    rng = np.random.default_rng(3)
    one = frame(rng, [clusters["grass"], clusters["trail"]])
    mem = fit_memory([one], [], UncertaintyConfig(size=64, dim=5, candidates=64), levels=2)
    assert mem.size < 48 and float(mem.scale[0]) > 0
    again = frame(rng, [clusters["grass"], clusters["trail"]])  # the same scene, new noise
    strange = frame(rng, [clusters["alien"]])
    assert float((mem.novelty([f[None] for f in again]) >= 0.5).float().mean()) < 0.2
    assert float(mem.novelty([f[None] for f in strange]).min()) > 0.9
