from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from vstrong.models import DecoderConfig, TraversabilityDecoder, sample_points
from vstrong.models.decoder import upsampled_score


def naive_bilinear(fmap: torch.Tensor, u: float, v: float, W: int, H: int) -> torch.Tensor:
    """Per-point reference: a pixel centre u maps to feature coordinate
    (u + 0.5) * w / W - 0.5, clamped to the map (border padding)."""
    _, h, w = fmap.shape
    x = min(max((u + 0.5) * w / W - 0.5, 0.0), w - 1)
    y = min(max((v + 0.5) * h / H - 0.5, 0.0), h - 1)
    x0, y0 = math.floor(x), math.floor(y)
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    return (
        (1 - ax) * (1 - ay) * fmap[:, y0, x0]
        + ax * (1 - ay) * fmap[:, y0, x1]
        + (1 - ax) * ay * fmap[:, y1, x0]
        + ax * ay * fmap[:, y1, x1]
    )


def test_sample_points_matches_naive_bilinear():
    g = torch.Generator().manual_seed(0)
    B, D, h, w, s = 2, 5, 6, 8, 8
    W, H = w * s, h * s
    fmap = torch.randn(B, D, h, w, generator=g, dtype=torch.float64)
    uv = torch.rand(B, 40, 2, generator=g, dtype=torch.float64) * torch.tensor([W, H]) - 0.5
    uv[:, :4] = torch.tensor([[0.0, 0.0], [W - 1.0, H - 1.0], [3.5, 3.5], [W - 1.0, 0.0]])
    out = sample_points(fmap, uv, (W, H))
    assert out.shape == (B, 40, D)
    for b in range(B):
        for n in range(40):
            ref = naive_bilinear(fmap[b], float(uv[b, n, 0]), float(uv[b, n, 1]), W, H)
            torch.testing.assert_close(out[b, n], ref / ref.norm())
    torch.testing.assert_close(out.norm(dim=-1), torch.ones(B, 40, dtype=torch.float64))


def test_sample_points_known_answer_for_a_ramp():
    # feature cell j of a stride-4 map is centred at pixel 4j + 1.5
    w, s = 5, 4
    ramp = torch.arange(w, dtype=torch.float64).view(1, 1, 1, w).expand(1, 1, 2, w)
    fmap = torch.cat([ramp, torch.ones_like(ramp)], dim=1)  # (1, 2, 2, 5): [j, 1]
    u = torch.tensor([1.5, 5.5, 7.5, 0.0, 19.0], dtype=torch.float64)
    uv = torch.stack([u, torch.full_like(u, 3.0)], -1)[None]
    out = sample_points(fmap, uv, (w * s, 2 * s))
    j = torch.tensor([0.0, 1.0, 1.5, 0.0, 4.0], dtype=torch.float64)  # clamped at borders
    ref = F.normalize(torch.stack([j, torch.ones_like(j)], -1), dim=-1)
    torch.testing.assert_close(out[0], ref)


def test_sample_points_equals_dense_upsampling_at_pixels():
    fmap = torch.randn(1, 4, 3, 5)
    W, H = 40, 24
    dense = F.normalize(
        F.interpolate(fmap, size=(H, W), mode="bilinear", align_corners=False), dim=1
    )
    vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    uv = torch.stack([uu, vv], -1).reshape(1, -1, 2).float()
    out = sample_points(fmap, uv, (W, H))
    torch.testing.assert_close(out[0], dense[0].reshape(4, -1).T, rtol=1e-5, atol=1e-5)


def test_sample_points_shape_errors():
    with pytest.raises(ValueError, match="uv must be"):
        sample_points(torch.zeros(2, 4, 3, 3), torch.zeros(1, 5, 2), (24, 24))


def test_decoder_shapes_and_stride():
    cfg = DecoderConfig(dim=16, hidden=32, scales=0)
    dec = TraversabilityDecoder((40, 112, 320), (8, 16, 32), cfg)
    assert dec.output_stride == 8
    feats = [torch.randn(2, 40, 30, 40), torch.randn(2, 112, 15, 20), torch.randn(2, 320, 8, 10)]
    out = dec(feats)
    assert out.shape == (2, 16, 30, 40)
    assert out.norm(dim=1).std() > 0  # raw, not normalised
    with pytest.raises(ValueError, match="3 feature maps"):
        dec(feats[:2])
    with pytest.raises(ValueError, match="divisible"):
        TraversabilityDecoder((4,), (8,), DecoderConfig(hidden=30, groups=8))


def test_decoder_uses_every_scale():
    dec = TraversabilityDecoder((3, 5), (8, 16), DecoderConfig(dim=4, hidden=8))
    feats = [torch.randn(1, 3, 4, 4), torch.randn(1, 5, 2, 2, requires_grad=True)]
    dec(feats).sum().backward()
    assert feats[1].grad is not None and feats[1].grad.abs().sum() > 0


def test_decoder_scales_reads_only_the_finest():
    dec = TraversabilityDecoder((3, 5, 7), (8, 16, 32), DecoderConfig(dim=4, hidden=8, scales=2))
    assert dec.strides == (8, 16) and len(dec.lateral) == 2
    feats = [torch.randn(1, c, n, n, requires_grad=True) for c, n in ((3, 8), (5, 4), (7, 2))]
    dec(feats).sum().backward()
    assert feats[1].grad is not None and feats[1].grad.abs().sum() > 0
    assert feats[2].grad is None  # the coarsest scale is not read at all
    # more scales requested than the encoder has: all of them, no error
    one = TraversabilityDecoder((3,), (16,), DecoderConfig(dim=4, hidden=8, scales=2))
    assert one(feats[:1]).shape == (1, 4, 8, 8)
    with pytest.raises(ValueError, match="scales"):
        TraversabilityDecoder((3,), (8,), DecoderConfig(scales=-1))


def test_separable_head_is_depthwise_and_matches_output_shape():
    cfg = DecoderConfig(dim=16, hidden=32, head="separable")
    dec = TraversabilityDecoder((40, 112), (8, 16), cfg)
    convs = [m for m in dec.head.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [m.groups for m in convs] == [32, 1, 32, 1]
    full = TraversabilityDecoder((40, 112), (8, 16), DecoderConfig(dim=16, hidden=32))
    n_sep = sum(p.numel() for p in dec.head.parameters())
    n_full = sum(p.numel() for p in full.head.parameters())
    assert n_sep * 6 < n_full
    out = dec([torch.randn(2, 40, 30, 40), torch.randn(2, 112, 15, 20)])
    assert out.shape == (2, 16, 30, 40)


def naive_upsampled_score(raw: np.ndarray, z: np.ndarray, H: int, W: int) -> np.ndarray:
    """Per output pixel, in float64: PyTorch's bilinear taps (align_corners=False, clamped
    at the borders), the mixed feature vector, its normalisation, the dot with z."""
    B, _, h, w = raw.shape
    out = np.zeros((B, H, W))

    def taps(i: int, n_in: int, n_out: int) -> tuple[int, int, float]:
        src = max((i + 0.5) * n_in / n_out - 0.5, 0.0)
        i0 = min(int(np.floor(src)), n_in - 1)
        return i0, min(i0 + 1, n_in - 1), src - i0

    for b in range(B):
        for Y in range(H):
            y0, y1, ly = taps(Y, h, H)
            for X in range(W):
                x0, x1, lx = taps(X, w, W)
                f = (
                    (1 - ly) * (1 - lx) * raw[b, :, y0, x0]
                    + (1 - ly) * lx * raw[b, :, y0, x1]
                    + ly * (1 - lx) * raw[b, :, y1, x0]
                    + ly * lx * raw[b, :, y1, x1]
                )
                out[b, Y, X] = f @ z / max(np.linalg.norm(f), 1e-6)
    return out


@pytest.mark.parametrize("h,w,H,W", [(3, 4, 17, 23), (5, 2, 9, 9), (4, 6, 4, 6), (6, 8, 3, 5)])
def test_upsampled_score_matches_the_naive_per_pixel_definition(h, w, H, W):
    torch.manual_seed(h * 10 + w)
    raw = torch.randn(2, 8, h, w)
    z = F.normalize(torch.randn(8), dim=0)
    got = upsampled_score(raw, z, (H, W))
    assert got.shape == (2, H, W) and got.dtype == torch.float32
    want = naive_upsampled_score(raw.double().numpy(), z.double().numpy(), H, W)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-6)


def test_upsampled_score_equals_the_dense_definition_at_the_model_size():
    torch.manual_seed(1)
    raw = torch.randn(1, 64, 30, 40).contiguous(memory_format=torch.channels_last)
    z = F.normalize(torch.randn(64), dim=0)
    up = F.interpolate(raw, size=(240, 320), mode="bilinear", align_corners=False)
    dense = torch.einsum("bdhw,d->bhw", F.normalize(up, dim=1, eps=1e-6), z)
    np.testing.assert_allclose(upsampled_score(raw, z, (240, 320)), dense, atol=1e-6)


def test_upsampled_score_keeps_precision_where_corners_cancel():
    # Opposite features in neighbouring cells: halfway between them the mixed vector is
    # short (here 1e-3 of the corners), the expansion of its norm subtracts large terms.
    z = F.normalize(torch.tensor([1.0, 2.0, 0.5]), dim=0)
    a = torch.tensor([100.0, -40.0, 7.0])
    b = -a + torch.tensor([0.0, 0.0, 0.2])
    raw = torch.stack([a, b], dim=-1)[None, :, None, :]  # (1, 3, 1, 2)
    got = upsampled_score(raw, z, (1, 8))
    want = naive_upsampled_score(raw.double().numpy(), z.double().numpy(), 1, 8)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-5)


def test_model_forward_is_the_score_of_its_dense_features(small_model):
    model = small_model.eval()
    model.update_z(F.normalize(torch.randn(3, model.dim), dim=1))
    x = torch.randn(2, 3, *reversed(model.input_size))
    with torch.no_grad():
        want = model.score(model.dense_features(x))
        np.testing.assert_allclose(model(x), want, atol=1e-5)
