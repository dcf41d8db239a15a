from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from tests.support.models import SMALL
from vstrong.losses import pixel_contrastive_loss
from vstrong.models import ModelConfig, TraversabilityModel


def test_config_defaults_are_the_papers():
    cfg = ModelConfig()
    assert cfg.encoder == "efficientnet-lite1"
    assert cfg.ema_alpha == 0.999 and cfg.decoder.dim == 64
    assert (cfg.input_width, cfg.input_height) == (320, 240)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="bogus"):
        ModelConfig.from_dict({"bogus": 1})
    # every encoder scale by default; a model.yaml from before `scales` existed describes
    # a decoder over every scale too, and a two-scale one keeps its two
    assert cfg.decoder.scales == 0
    old = cfg.to_dict()
    del old["decoder"]["scales"]
    assert ModelConfig.from_dict(old).decoder.scales == 0
    old["decoder"]["scales"] = 2
    assert ModelConfig.from_dict(old).decoder.scales == 2


def test_input_size_must_fit_the_encoder(effnet):
    from vstrong.utils.errors import ConfigError

    with pytest.raises(ConfigError, match="input_width: 100 is not a multiple of 16"):
        TraversabilityModel(ModelConfig(input_width=100, input_height=64), encoder=effnet)
    with pytest.raises(ConfigError, match="input_height: 66 is not a multiple of 16"):
        TraversabilityModel(ModelConfig(input_width=96, input_height=66), encoder=effnet)
    with pytest.raises(ValueError, match="encoder"):
        TraversabilityModel(ModelConfig(encoder="sam-vit-h"), encoder=effnet)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("input_width", "320", "input_width: expected an integer, got '320'"),
        ("input_width", 320.0, "input_width: expected an integer, got 320.0"),
        ("input_width", 0, "input_width: must be a positive integer, got 0"),
        ("ema_alpha", 1.5, "ema_alpha: must be in (0, 1], got 1.5"),
        ("ema_alpha", "0.999", "ema_alpha: expected a finite number, got '0.999'"),
        ("encoder_weights", 3, "encoder_weights: expected a string or null, got 3"),
        ("decoder", {"hiden": 8}, "decoder.hiden: unknown key (did you mean hidden?"),
        ("decoder", {"groups": 3}, "decoder.groups: must divide decoder.hidden (128), got 3"),
        ("decoder", {"head": "deep"}, "decoder.head: expected one of 'conv', 'separable'"),
    ],
)
def test_model_yaml_is_read_strictly(key, value, message):
    from vstrong.utils.errors import ConfigError

    doc = ModelConfig().to_dict()
    doc[key] = value
    with pytest.raises(ConfigError) as e:
        ModelConfig.from_dict(doc, source="model.yaml", key="model")
    assert str(e.value).startswith(f"model.yaml: model.{message}"), str(e.value)


def test_shapes_and_score_range(small_model):
    x = torch.randn(2, 3, 64, 96)
    feats = small_model.encode(x)
    assert all(not f.requires_grad for f in feats)
    raw = small_model.decode(feats)
    assert raw.shape == (2, 64, 8, 12)
    dense = small_model.dense_features(x)
    assert dense.shape == (2, 64, 64, 96)
    torch.testing.assert_close(dense.norm(dim=1), torch.ones(2, 64, 96))
    uv = torch.tensor([[[0.0, 0.0], [95.0, 63.0], [40.0, 20.0]]]).expand(2, 3, 2)
    pts = small_model.point_features(feats, uv, (96, 64))
    torch.testing.assert_close(pts[:, 2], dense[:, :, 20, 40], rtol=1e-5, atol=1e-5)
    small_model.update_z(pts.reshape(-1, 64))
    s, c = small_model.score(dense), small_model.cost(dense)
    assert s.shape == (2, 64, 96) and s.min() >= -1 and s.max() <= 1
    torch.testing.assert_close(c, (1 - s) / 2)
    torch.testing.assert_close(small_model(x), s)


def test_uninitialised_z_gives_score_zero(small_model):
    assert not bool(small_model.z_initialised)
    s = small_model(torch.randn(1, 3, 64, 96))
    assert torch.count_nonzero(s) == 0


def test_forward_has_no_side_effects(small_model):
    small_model.update_z(F.normalize(torch.randn(5, 64), dim=1))
    before = {k: v.clone() for k, v in small_model.state_dict().items()}
    small_model.train()
    small_model(torch.randn(1, 3, 64, 96))
    after = small_model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_update_z_initialises_then_follows_the_ema(small_model):
    g = torch.Generator().manual_seed(0)
    a = F.normalize(torch.randn(10, 64, generator=g), dim=1)
    b = F.normalize(torch.randn(7, 64, generator=g), dim=1)
    small_model.update_z(torch.empty(0, 64))  # no positives: nothing happens
    assert not bool(small_model.z_initialised) and torch.count_nonzero(small_model.z) == 0
    small_model.update_z(a)
    m_a = F.normalize(a.mean(0), dim=0)
    assert bool(small_model.z_initialised)
    torch.testing.assert_close(small_model.z, m_a)  # from the first batch, not from zero
    small_model.update_z(b)
    expected = F.normalize(0.999 * m_a + 0.001 * F.normalize(b.mean(0), dim=0), dim=0)
    torch.testing.assert_close(small_model.z, expected)
    assert abs(float(small_model.z.norm()) - 1) < 1e-6
    # repeated updates with one direction converge to it
    small_model.config.ema_alpha = 0.5
    for _ in range(40):
        small_model.update_z(b)
    torch.testing.assert_close(small_model.z, F.normalize(b.mean(0), dim=0), atol=1e-5, rtol=1e-5)


def test_gradients_flow_only_into_the_decoder(small_model):
    small_model.train()
    assert not small_model.encoder.training
    x = torch.randn(2, 3, 64, 96)
    feats = small_model.encode(x)
    uv_pos = torch.rand(2, 8, 2) * torch.tensor([95.0, 63.0])
    uv_neg = torch.rand(2, 16, 2) * torch.tensor([95.0, 63.0])
    pos = small_model.point_features(feats, uv_pos, (96, 64))
    neg = small_model.point_features(feats, uv_neg, (96, 64))
    loss = sum(pixel_contrastive_loss(pos[b], neg[b]) for b in range(2))
    loss.backward()
    assert all(p.grad is None for p in small_model.encoder.parameters())
    grads = [p.grad for p in small_model.decoder.parameters()]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0


def test_trainable_state_dict_excludes_the_encoder(small_model):
    keys = set(small_model.trainable_state_dict())
    assert {"z", "z_initialised"} <= keys
    assert keys and all(k.startswith("decoder.") or k in ("z", "z_initialised") for k in keys)


def test_dense_features_skip_unread_scales_without_changing_the_result(effnet):
    from dataclasses import replace

    torch.manual_seed(0)
    cfg = ModelConfig(**SMALL)
    m = TraversabilityModel(replace(cfg, decoder=replace(cfg.decoder, scales=2)), encoder=effnet)
    assert m.decoder.used == 2 < len(m.encoder.meta.strides)
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        full = m.encode(x)  # every scale, as the feature cache stores them
        ref = F.normalize(
            F.interpolate(m.decode(full), size=(64, 96), mode="bilinear", align_corners=False),
            dim=1,
            eps=1e-6,
        )
        assert len(m.encode(x, levels=m.decoder.used)) == 2
        torch.testing.assert_close(m.dense_features(x), ref)
