"""The trainable decoder ``h``: multi-scale encoder features → D-dim per-pixel features."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from torch import Tensor, nn


@dataclass
class DecoderConfig:
    """Traversability decoder (a light FPN)."""

    dim: int = 64
    """Feature dimension D of the output (the paper's embedding size is not stated; 64)."""
    hidden: int = 128
    """Channels of the FPN lateral/top-down path and the head."""
    groups: int = 8
    """GroupNorm groups in the 3x3 layers (0: no normalisation). GroupNorm, not BatchNorm,
    because the paper's batch size is 2 images."""
    head_layers: int = 2
    """Number of 3x3 conv + norm + ReLU layers after the fusion, before the 1x1 projection."""
    head: Literal["conv", "separable"] = "conv"
    """3x3 layers of the head: full convolutions, or depthwise 3x3 + pointwise 1x1."""
    scales: int = 0
    """Fuse only the finest this many encoder scales (0: all of them, strides 8, 16 and 32
    of EfficientNet-Lite0). All three, because the stride-32 features are the ones that
    transfer across a real image: on a real RELLIS-3D frame a linear probe on frozen
    features scored AUROC 0.755 with strides 8+16 and 0.904 with 8+16+32, and V-STRONG
    trained on that frame 0.872 -> 0.911 (docs/real-images.md). Two scales (strides 8+16)
    had been chosen on the synthetic worlds, where the stride-32 context let the decoder
    learn image position in the desert (docs/model.md); with the ground-bounded labels the
    synthetic biomes stay high with three (in-domain 0.994 / 0.958 / 0.988). Single-scale
    encoders (SAM, DINOv2) are unaffected."""


def _conv_block(cin: int, cout: int, groups: int, kind: str = "conv") -> nn.Sequential:
    if kind == "separable":
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cin, 3, padding=1, groups=cin, bias=False),
            nn.Conv2d(cin, cout, 1, bias=groups == 0),
        ]
    else:
        layers = [nn.Conv2d(cin, cout, 3, padding=1, bias=groups == 0)]
    if groups:
        layers.append(nn.GroupNorm(groups, cout))
    layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class TraversabilityDecoder(nn.Module):
    """FPN-style fusion of the encoder's scales into a D-dim map at the finest stride.

    Each scale gets a 1x1 lateral projection to ``hidden`` channels; coarser scales are
    upsampled (bilinear, to the exact size of the finer one, so ceil-sized coarse maps
    fit) and added top-down; then ``head_layers`` 3x3 blocks and a 1x1 projection to
    ``dim``. Output stride = the finest encoder stride (8 for EfficientNet-Lite, 16 for
    SAM, 14 for DINOv2): full resolution is obtained by bilinear sampling, which training
    does only at the sample points.
    """

    def __init__(
        self, channels: tuple[int, ...], strides: tuple[int, ...], config: DecoderConfig
    ) -> None:
        super().__init__()
        if len(channels) != len(strides) or not channels:
            raise ValueError(f"channels {channels} and strides {strides} must match in length")
        if config.groups and config.hidden % config.groups:
            raise ValueError(f"hidden={config.hidden} is not divisible by groups={config.groups}")
        if config.scales < 0:
            raise ValueError(f"scales must be >= 0, got {config.scales}")
        self.config = config
        used = len(channels) if config.scales == 0 else min(config.scales, len(channels))
        self.channels = tuple(channels)[:used]
        self.strides = tuple(strides)[:used]
        self.output_stride: int = int(min(self.strides))
        self.lateral = nn.ModuleList(nn.Conv2d(c, config.hidden, 1) for c in self.channels)
        self.head = nn.Sequential(
            *[
                _conv_block(config.hidden, config.hidden, config.groups, config.head)
                for _ in range(config.head_layers)
            ]
        )
        self.proj = nn.Conv2d(config.hidden, config.dim, 1)

    @property
    def used(self) -> int:
        """How many of the encoder's scales (finest first) the decoder reads."""
        return len(self.lateral)

    def forward(self, features: list[Tensor]) -> Tensor:
        """Fuse the scales.

        Args:
            features: one ``(B, C_i, h_i, w_i)`` map per encoder stride, finest first.

        Returns:
            ``(B, dim, h_0, w_0)`` raw (not normalised) features at ``output_stride``.
        """
        if len(features) < len(self.lateral):
            raise ValueError(f"expected {len(self.lateral)} feature maps, got {len(features)}")
        features = list(features)[: self.used]
        x = self.lateral[-1](features[-1])
        for i in range(len(features) - 2, -1, -1):
            lat = self.lateral[i](features[i])
            x = lat + F.interpolate(x, size=lat.shape[-2:], mode="bilinear", align_corners=False)
        return self.proj(self.head(x))


def pixel_to_grid(uv: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Pixel coordinates → ``grid_sample`` coordinates (``align_corners=False``).

    Pixel centres are at integers, so pixel ``u`` spans ``[u - 0.5, u + 0.5]`` and the
    image spans ``[-0.5, W - 0.5]``, which grid_sample calls ``[-1, 1]``. This holds for a
    feature map of any stride that covers the image: feature cell ``j`` of stride ``s``
    is then centred at pixel ``j*s + (s-1)/2``.

    Args:
        uv: ``(..., 2)`` (u = column, v = row) in input-image pixels.
        image_size: ``(W, H)`` of the image ``uv`` refers to.

    Returns:
        ``(..., 2)`` normalised coordinates in [-1, 1] for points inside the image.
    """
    W, H = image_size
    scale = torch.tensor([2.0 / W, 2.0 / H], dtype=uv.dtype, device=uv.device)
    return (uv + 0.5) * scale - 1.0


def sample_points(
    feature_map: Tensor, uv: Tensor, image_size: tuple[int, int], eps: float = 1e-6
) -> Tensor:
    """Bilinearly sample features at pixel coordinates and L2-normalise them.

    Args:
        feature_map: ``(B, D, h, w)`` raw decoder features covering the whole image.
        uv: ``(B, N, 2)`` float pixel coordinates in the model input image (u = column,
            v = row, pixel centres at integers). Points outside the image take the value
            at the nearest border (``padding_mode="border"``, as ``F.interpolate`` does).
        image_size: ``(W, H)`` of the model input image.
        eps: guards the normalisation of an all-zero feature.

    Returns:
        ``(B, N, D)`` unit-norm features. Identical to reading
        ``F.normalize(F.interpolate(feature_map, (H, W), mode="bilinear"), dim=1)`` at the
        integer pixels, so training and dense inference see the same features.
    """
    if uv.ndim != 3 or uv.shape[-1] != 2 or uv.shape[0] != feature_map.shape[0]:
        raise ValueError(
            f"uv must be (B, N, 2) with B={feature_map.shape[0]}, got {tuple(uv.shape)}"
        )
    grid = pixel_to_grid(uv.to(feature_map.dtype), image_size).unsqueeze(2)  # (B, N, 1, 2)
    out = F.grid_sample(
        feature_map, grid, mode="bilinear", padding_mode="border", align_corners=False
    )  # (B, D, N, 1)
    return F.normalize(out.squeeze(-1).transpose(1, 2), dim=-1, eps=eps)


def _bilinear_taps(n_in: int, n_out: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """First source index ``(n_out,)`` long and the second tap's weight ``(n_out,)``
    float64 of ``F.interpolate(mode="bilinear", align_corners=False)`` along one axis.

    As PyTorch computes them: source ``(i + 0.5) * n_in / n_out - 0.5`` clamped at 0, taps
    ``floor`` and ``floor + 1`` (the last row or column stands in for the one past it).
    """
    src = (torch.arange(n_out, dtype=torch.float64, device=device) + 0.5) * (n_in / n_out) - 0.5
    src = src.clamp(min=0.0)
    i0 = src.floor().clamp(max=n_in - 1)
    return i0.long(), src - i0


def upsampled_score(raw: Tensor, z: Tensor, size: tuple[int, int], eps: float = 1e-6) -> Tensor:
    """The score of unit features at ``size`` without building them.

    Equal (to float rounding) to ``einsum(F.normalize(F.interpolate(raw, size,
    mode="bilinear", align_corners=False), dim=1, eps=eps), z)``, the definition of the
    dense score, but the ``(B, D, H, W)`` upsampled and normalised maps are never formed:
    bilinear upsampling is linear, so the numerator ``up . z`` is the upsampled ``raw . z``,
    and the squared norm of a bilinear mix of four corner features is the same mix of
    their pairwise dot products. Those Gram terms (self, right, down and the two
    diagonals) are computed once per low-resolution cell and mixed separably, columns
    then rows, in float64 so the expansion of a short vector (corners that cancel) keeps
    its precision. At the default size that replaces two 64-channel full-resolution
    tensors (20 MB each, allocated per frame) by a handful of one-channel maps.

    Args:
        raw: ``(B, D, h, w)`` raw decoder features.
        z: ``(D,)`` traversability vector.
        size: ``(H, W)`` output size.
        eps: the normalisation's lower bound on the norm.

    Returns:
        ``(B, H, W)`` score in ``raw``'s dtype (not clamped).
    """
    H, W = size
    h, w = raw.shape[-2:]
    r = F.pad(raw.double(), (0, 1, 0, 1), mode="replicate")  # (B, D, h+1, w+1)
    zz = z.to(device=raw.device, dtype=torch.float64)
    proj = torch.einsum("bdhw,d->bhw", r, zz)  # (B, h+1, w+1)
    self_dot = (r * r).sum(1)  # (B, h+1, w+1)
    right = (r[..., :, :-1] * r[..., :, 1:]).sum(1)  # (B, h+1, w): <r(a,b), r(a,b+1)>
    down = (r[..., :-1, :] * r[..., 1:, :]).sum(1)  # (B, h, w+1): <r(a,b), r(a+1,b)>
    diag = (r[..., :-1, :-1] * r[..., 1:, 1:]).sum(1)  # (B, h, w): <r(a,b), r(a+1,b+1)>
    anti = (r[..., :-1, 1:] * r[..., 1:, :-1]).sum(1)  # (B, h, w): <r(a,b+1), r(a+1,b)>

    x0, lx = _bilinear_taps(w, W, raw.device)
    y0, ly = _bilinear_taps(h, H, raw.device)
    a0, a1 = 1.0 - lx, lx  # column weights of taps x0 and x0 + 1

    def cols(m: Tensor, i: Tensor) -> Tensor:
        return m.index_select(-1, i)

    # along the columns: every low-resolution row (and row pair) at the W output columns
    p_x = a0 * cols(proj, x0) + a1 * cols(proj, x0 + 1)  # (B, h+1, W)
    q_self = a0 * a0 * cols(self_dot, x0) + a1 * a1 * cols(self_dot, x0 + 1)
    q_self = q_self + 2.0 * a0 * a1 * cols(right, x0)  # (B, h+1, W)
    q_pair = a0 * a0 * cols(down, x0) + a1 * a1 * cols(down, x0 + 1)
    q_pair = q_pair + a0 * a1 * (cols(diag, x0) + cols(anti, x0))  # (B, h, W)

    # along the rows
    b0, b1 = (1.0 - ly)[:, None], ly[:, None]  # (H, 1)

    def rows(m: Tensor, i: Tensor) -> Tensor:
        return m.index_select(-2, i)

    num = b0 * rows(p_x, y0) + b1 * rows(p_x, y0 + 1)  # (B, H, W)
    sq = b0 * b0 * rows(q_self, y0) + b1 * b1 * rows(q_self, y0 + 1)
    sq = sq + 2.0 * b0 * b1 * rows(q_pair, y0)
    norm = sq.clamp(min=0.0).sqrt().clamp(min=eps)
    return (num / norm).to(raw.dtype)
