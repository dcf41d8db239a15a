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
