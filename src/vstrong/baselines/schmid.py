"""Schmid et al. 2022, "Self-supervised traversability prediction by learning to
reconstruct safe terrain": an autoencoder trained to reconstruct only the pixels the
vehicle drove over; at test time a high reconstruction error means "unlike safe terrain".

Score: per-pixel error ``e`` (squared error averaged over channels, box-filtered),
normalised by the calibration scale ``e_q`` (a quantile of ``e`` over the training
trajectory pixels): ``cost = 1 - 2**(-e / e_q)`` in [0, 1), ``score = 1 - 2 cost``.
"""

from __future__ import annotations

from typing import ClassVar

import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from torch import Tensor, nn

from vstrong.baselines.config import SchmidConfig
from vstrong.models.encoders import Encoder
from vstrong.models.model import ModelConfig, encoder_for


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c), c)


class PixelAutoencoder(nn.Module):
    """Conv autoencoder on the normalised image, no skip connections (a skip would let
    the network copy any input and the error would stop telling terrain apart).

    ``(B, 3, H, W)`` → ``(B, 3, H, W)``; the code is ``(B, bottleneck, H/2^L, W/2^L)``
    with ``L = len(channels)`` (H, W must be multiples of ``2^L``).
    """

    def __init__(self, channels: tuple[int, ...], bottleneck: int) -> None:
        super().__init__()
        enc: list[nn.Module] = []
        cin = 3
        for c in channels:
            enc += [nn.Conv2d(cin, c, 3, stride=2, padding=1), _gn(c), nn.ReLU(inplace=True)]
            cin = c
        enc += [nn.Conv2d(cin, bottleneck, 1)]
        self.encoder = nn.Sequential(*enc)
        dec: list[nn.Module] = [
            nn.Conv2d(bottleneck, channels[-1], 3, padding=1),
            _gn(channels[-1]),
            nn.ReLU(inplace=True),
        ]
        rev = list(reversed(channels))
        for i in range(len(rev)):
            cout = rev[i + 1] if i + 1 < len(rev) else None
            dec.append(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False))
            if cout is None:
                dec.append(nn.Conv2d(rev[i], 3, 3, padding=1))
            else:
                dec += [nn.Conv2d(rev[i], cout, 3, padding=1), _gn(cout), nn.ReLU(inplace=True)]
        self.decoder = nn.Sequential(*dec)

    def forward(self, x: Tensor) -> Tensor:
        return self.decoder(self.encoder(x))


class FeatureAutoencoder(nn.Module):
    """Per-cell (1x1 conv) autoencoder on standardised encoder features,
    ``(B, C, h, w)`` → ``(B, C, h, w)`` through a ``bottleneck``-channel code."""

    def __init__(self, cin: int, hidden: int, bottleneck: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(cin, hidden, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, bottleneck, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(bottleneck, hidden, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, cin, 1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def fuse_scales(features: list[Tensor]) -> Tensor:
    """Multi-scale encoder features → one ``(B, sum C_i, h_0, w_0)`` map at the finest
    stride (coarser maps bilinearly upsampled)."""
    size = features[0].shape[-2:]
    return torch.cat(
        [features[0]]
        + [F.interpolate(f, size=size, mode="bilinear", align_corners=False) for f in features[1:]],
        dim=1,
    )


class SchmidModel(nn.Module):
    """The reconstruction baseline behind the V-STRONG model interface.

    ``forward(x)``: ``(B, 3, H, W)`` image normalised with ``encoder.meta`` → ``(B, H, W)``
    score in [-1, 1] (high = traversable). The frozen ``encoder`` is always present (the
    Predictor reads its normalisation) but only used with ``input="features"``.

    Buffers (in the checkpoint): ``error_scale`` (e_q, scalar), ``feat_mean`` /
    ``feat_std`` (C,) for the features variant (ones / zeros for pixels).
    """

    method: ClassVar[str] = "schmid"
    """The method's registry name (recorded in its checkpoints)."""
    error_scale: Tensor
    feat_mean: Tensor
    feat_std: Tensor

    def __init__(
        self, model_config: ModelConfig, config: SchmidConfig, encoder: Encoder | None = None
    ) -> None:
        super().__init__()
        self.config, self.model_config = config, model_config
        self.encoder = encoder = encoder_for(model_config, encoder)
        if config.input == "pixels":
            k = 2 ** len(config.channels)
            if model_config.input_width % k or model_config.input_height % k:
                raise ValueError(
                    f"the pixel autoencoder needs the input size to be a multiple "
                    f"of {k}, got {model_config.input_width}x"
                    f"{model_config.input_height}"
                )
            self.ae: nn.Module = PixelAutoencoder(tuple(config.channels), config.bottleneck)
            nfeat = 1
        elif config.input == "features":
            nfeat = encoder.meta.total_features
            self.ae = FeatureAutoencoder(nfeat, config.channels[0] * 2, config.bottleneck)
        else:
            raise ValueError(
                f"SchmidConfig.input must be 'pixels' or 'features', got {config.input!r}"
            )
        self.register_buffer("error_scale", torch.tensor(1.0))
        self.register_buffer("feat_mean", torch.zeros(nfeat))
        self.register_buffer("feat_std", torch.ones(nfeat))

    @property
    def input_size(self) -> tuple[int, int]:
        """``(W, H)`` of the model input."""
        return (self.model_config.input_width, self.model_config.input_height)

    def target(self, x: Tensor | None = None, features: list[Tensor] | None = None) -> Tensor:
        """What is reconstructed: the image ``x`` (pixels) or the standardised fused
        features (features; from ``features`` when given, else encoded from ``x``)."""
        if self.config.input == "pixels":
            assert x is not None
            return x
        if features is None:
            assert x is not None
            with torch.no_grad():
                features = self.encoder(x)
        f = fuse_scales(features)
        return (f - self.feat_mean.view(1, -1, 1, 1)) / self.feat_std.view(1, -1, 1, 1)

    def raw_error(self, target: Tensor) -> Tensor:
        """``(B, C, h, w)`` target → ``(B, h, w)`` squared reconstruction error averaged
        over channels (the training loss is its masked mean)."""
        return (self.ae(target) - target).pow(2).mean(1)

    def error_map(self, target: Tensor, image_size: tuple[int, int]) -> Tensor:
        """``(B, H, W)`` test-time error at ``image_size`` = ``(W, H)`` (the model input
        size, the project's convention): the raw error box-filtered (pixels) or bilinearly
        upsampled from the feature grid (features)."""
        e = self.raw_error(target)[:, None]
        k = self.config.error_window
        if self.config.input == "pixels" and k > 1:
            e = F.avg_pool2d(e, k, stride=1, padding=k // 2, count_include_pad=False)
        w, h = image_size
        if tuple(e.shape[-2:]) != (h, w):
            e = F.interpolate(e, size=(h, w), mode="bilinear", align_corners=False)
        return e[:, 0]

    def score_from_error(self, e: Tensor) -> Tensor:
        """``e`` → score ``1 - 2 (1 - 2**(-e/e_q)) = 2**(1 - e/e_q) - 1`` in (-1, 1]."""
        r = e.clamp_min(0) / self.error_scale.clamp_min(1e-12)
        return (torch.exp2(1.0 - r) - 1.0).clamp(-1.0, 1.0)

    def forward(self, x: Tensor) -> Tensor:
        """``(B, 3, H, W)`` normalised image → ``(B, H, W)`` score. No side effects."""
        x = x.contiguous()
        size = (x.shape[-1], x.shape[-2])
        return self.score_from_error(self.error_map(self.target(x), size))

    def trainable_state_dict(self) -> dict[str, Tensor]:
        """Everything but the frozen encoder (rebuilt from its own weights on load)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("encoder.")}
