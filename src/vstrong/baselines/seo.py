"""Seo et al. 2023, "Learning off-road terrain traversability with self-supervisions
only": per-pixel features (frozen encoder + a small trainable projection), a normalising
flow over them trained with a positive-unlabelled (PU) objective from trajectory
positives vs unlabelled pixels, and an image-level SimCLR term for the representation.

Score: the flow's per-dimension log-likelihood ``l(f) = log p(f) / D`` goes through the
PU classifier ``g = exp(a) (l - b)`` (a, b learnt by the PU risk, so the calibration is
the PU decision itself) and ``score = 2 sigmoid(g) - 1 = tanh(g / 2)`` in (-1, 1).
"""

from __future__ import annotations

from typing import ClassVar

import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from torch import Tensor, nn

from vstrong.baselines.config import SeoConfig
from vstrong.baselines.flow import RealNVP
from vstrong.models.decoder import DecoderConfig, TraversabilityDecoder, pixel_to_grid
from vstrong.models.encoders import Encoder
from vstrong.models.model import ModelConfig, encoder_for


def sample_raw(feature_map: Tensor, uv: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Bilinear features at pixel coordinates, not normalised (the flow models raw
    features; unit features would lie on a sphere, where a density is degenerate).

    Args:
        feature_map: ``(B, D, h, w)``; uv: ``(B, N, 2)`` model-input pixels.

    Returns:
        ``(B, N, D)``, equal to ``F.interpolate(feature_map, (H, W))`` at integer pixels.
    """
    grid = pixel_to_grid(uv.to(feature_map.dtype), image_size).unsqueeze(2)
    out = F.grid_sample(
        feature_map, grid, mode="bilinear", padding_mode="border", align_corners=False
    )
    return out.squeeze(-1).transpose(1, 2)


class SeoModel(nn.Module):
    """The PU + flow baseline behind the V-STRONG model interface.

    ``forward(x)``: ``(B, 3, H, W)`` image normalised with ``encoder.meta`` → ``(B, H, W)``
    score in (-1, 1), high = traversable.

    Parts: ``projection`` (an FPN like V-STRONG's decoder, to ``dim`` channels at the
    finest encoder stride), ``flow`` (RealNVP over ``dim``), ``pu_log_gain`` / ``pu_bias``
    (the PU classifier on the flow's per-dimension log-likelihood) and ``contrastive_head``
    (SimCLR's MLP projection head, used only in training but kept in the checkpoint).
    """

    method: ClassVar[str] = "seo"
    """The method's registry name (recorded in its checkpoints)."""

    def __init__(
        self, model_config: ModelConfig, config: SeoConfig, encoder: Encoder | None = None
    ) -> None:
        super().__init__()
        self.config, self.model_config = config, model_config
        self.encoder = encoder = encoder_for(model_config, encoder)
        self.projection = TraversabilityDecoder(
            encoder.meta.channels,
            encoder.meta.strides,
            DecoderConfig(dim=config.dim, hidden=config.hidden, groups=8, head_layers=1, scales=0),
        )
        self.flow = RealNVP(config.dim, config.flow_layers, config.flow_hidden)
        self.pu_log_gain = nn.Parameter(torch.tensor(0.0))
        self.pu_bias = nn.Parameter(torch.tensor(0.0))
        self.contrastive_head = nn.Sequential(
            nn.Linear(config.dim, 64), nn.ReLU(), nn.Linear(64, 32)
        )

    @property
    def input_size(self) -> tuple[int, int]:
        """``(W, H)`` of the model input."""
        return (self.model_config.input_width, self.model_config.input_height)

    def project(self, features: list[Tensor]) -> Tensor:
        """Encoder features → ``(B, dim, h_0, w_0)`` raw per-pixel features."""
        return self.projection(features)

    def log_likelihood(self, f: Tensor) -> Tensor:
        """``(..., dim)`` features → ``(...)`` flow log-likelihood per dimension."""
        return self.flow.log_prob(f) / self.config.dim

    def logit(self, ll: Tensor) -> Tensor:
        """Per-dimension log-likelihood → PU classifier logit ``exp(a) (ll - b)``."""
        return torch.exp(self.pu_log_gain) * (ll - self.pu_bias)

    def embed(self, features: list[Tensor]) -> Tensor:
        """Image-level SimCLR embedding: mean-pooled projection → MLP head, ``(B, 32)``."""
        return self.contrastive_head(self.project(features).mean(dim=(-2, -1)))

    def forward(self, x: Tensor) -> Tensor:
        """``(B, 3, H, W)`` normalised image → ``(B, H, W)`` score. No side effects."""
        with torch.no_grad():
            feats = self.encoder(x)
        raw = F.interpolate(
            self.project(feats), size=x.shape[-2:], mode="bilinear", align_corners=False
        )
        f = raw.permute(0, 2, 3, 1).float()  # (B, H, W, D)
        # the flow runs in float32 even under the Predictor's bf16 autocast: log-dets and
        # squared norms summed over D lose too much in bf16
        with torch.autocast(device_type=x.device.type, enabled=False):
            return torch.tanh(0.5 * self.logit(self.log_likelihood(f))).clamp(-1.0, 1.0)

    def trainable_state_dict(self) -> dict[str, Tensor]:
        """Everything but the frozen encoder (rebuilt from its own weights on load)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("encoder.")}
