"""``TraversabilityModel``: frozen encoder ``g``, trainable decoder ``h``, EMA vector ``z``."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from torch import Tensor, nn

from vstrong.models.calibration import LEGACY, Calibration
from vstrong.models.decoder import (
    DecoderConfig,
    TraversabilityDecoder,
    sample_points,
    upsampled_score,
)
from vstrong.models.encoders import Encoder, create_encoder
from vstrong.models.uncertainty import FeatureMemory
from vstrong.utils.config import ConfigFieldError, from_plain, to_plain


@dataclass
class ModelConfig:
    """The V-STRONG model: encoder, decoder, traversability vector and input size."""

    encoder: str = "efficientnet-lite1"
    """Encoder registry name (see ``vstrong info``). EfficientNet-Lite1 (ImageNet weights in
    a pip wheel, like Lite0): a model trained on the synthetic forest-trail world ranked a
    real RELLIS-3D frame at AUROC 0.86 / 0.91 / 0.87 over three training worlds, against
    0.75 / 0.69 / 0.73 with Lite0, at about 10 % more inference time
    (docs/real-images.md)."""
    encoder_weights: str | None = None
    """Encoder weights file/folder; None for the default location."""
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    """Decoder settings."""
    ema_alpha: float = 0.999
    """EMA factor of the traversability vector z (paper: 0.999)."""
    input_width: int = 320
    """Model input width. 320x240 (half of a 640x480 camera) keeps image-to-cost above
    10 frames/s on 2 CPU cores with EfficientNet-Lite1 while the stride-8 decoder still
    gives a 40x30 feature grid; SAM encoders resize internally to 1024 anyway."""
    input_height: int = 240
    """Model input height (see input_width)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form, as written into ``model.yaml`` (``vstrong.utils.config.to_plain``)."""
        return to_plain(self)

    @classmethod
    def from_dict(
        cls, data: dict[str, Any], source: str | os.PathLike[str] | None = None, key: str = ""
    ) -> ModelConfig:
        """Inverse of :meth:`to_dict`, strict (``vstrong.utils.config.from_plain``): unknown
        keys, wrongly typed values (``input_width: "320"``) and impossible ones (a size or
        ``ema_alpha`` out of range) raise ``ConfigError`` naming ``source`` and the key.

        Whether the input size suits the encoder's stride needs the encoder, so
        :func:`encoder_for` checks that, with the same kind of error.
        """
        doc = data
        if isinstance(data, Mapping):
            doc = dict(data)
            dec = doc.get("decoder", {})
            if isinstance(dec, Mapping) and "scales" not in dec:
                # Checkpoints written before `scales` existed fused every encoder scale.
                doc["decoder"] = {**dec, "scales": 0}
        config = from_plain(cls, doc, source=source, key=key)
        d = config.decoder
        checks = [
            ("input_width", config.input_width >= 1, "must be a positive integer"),
            ("input_height", config.input_height >= 1, "must be a positive integer"),
            ("ema_alpha", 0.0 < config.ema_alpha <= 1.0, "must be in (0, 1]"),
            ("decoder.dim", d.dim >= 1, "must be a positive integer"),
            ("decoder.hidden", d.hidden >= 1, "must be a positive integer"),
            ("decoder.groups", d.groups >= 0, "must be >= 0 (0: no normalisation)"),
            (
                "decoder.groups",
                d.groups == 0 or d.hidden % d.groups == 0,
                f"must divide decoder.hidden ({d.hidden})",
            ),
            ("decoder.head_layers", d.head_layers >= 0, "must be >= 0"),
            ("decoder.scales", d.scales >= 0, "must be >= 0 (0: every scale)"),
        ]
        for name, ok, problem in checks:
            if not ok:
                value = config.decoder if name.startswith("decoder.") else config
                got = getattr(value, name.rsplit(".", 1)[-1])
                err = ConfigFieldError(name, f"{problem}, got {got!r}").with_prefix(key)
                raise err.with_source(source)
        return config


def encoder_for(config: ModelConfig, encoder: Encoder | None = None) -> Encoder:
    """The frozen encoder of a model config (created unless given), checked against the
    config's encoder name and input size. Shared by V-STRONG and the baselines."""
    if encoder is None:
        encoder = create_encoder(config.encoder, config.encoder_weights)
    elif encoder.meta.name != config.encoder:
        raise ValueError(
            f"encoder {encoder.meta.name!r} given for a config with encoder {config.encoder!r}"
        )
    m = encoder.meta.input_multiple
    for name in ("input_width", "input_height"):
        value = getattr(config, name)
        if value % m:
            # A config error (one line, no traceback), not a crash in the first convolution.
            raise ConfigFieldError(
                name,
                f"{value} is not a multiple of {m}, which encoder {config.encoder!r} "
                f"needs (input size {config.input_width}x{config.input_height})",
            )
    return encoder


class TraversabilityModel(nn.Module):
    """``f(x) = normalise(h(g(x)))`` and the traversability vector ``z``.

    A plain module working on tensors: ``x`` is a ``(B, 3, H, W)`` image normalised with
    ``encoder.meta`` (see ``encoder.normalise``), H x W the configured input size.

    Buffers ``z`` (D,) and ``z_initialised`` (bool scalar) travel with ``state_dict`` and
    the checkpoint. Until :meth:`update_z` has been called, ``z`` is zero, so the score is
    0 (cost 0.5) everywhere.
    """

    z: Tensor
    z_initialised: Tensor

    def __init__(self, config: ModelConfig | None = None, encoder: Encoder | None = None) -> None:
        """Build the model; ``encoder`` overrides ``create_encoder(config.encoder, ...)``
        (its ``meta.name`` must equal ``config.encoder``)."""
        super().__init__()
        self.config = config = config if config is not None else ModelConfig()
        self.encoder = encoder = encoder_for(config, encoder)
        self.decoder = TraversabilityDecoder(
            encoder.meta.channels, encoder.meta.strides, config.decoder
        )
        self.register_buffer("z", torch.zeros(config.decoder.dim))
        self.register_buffer("z_initialised", torch.tensor(False))
        self.calibration: Calibration = LEGACY
        """Score -> calibrated cost (``vstrong.models.calibration``): fitted after
        training and stored in the checkpoint; the old ``(1 - s) / 2`` until then."""
        self.memory: FeatureMemory | None = None
        """Familiar encoder features and their distance scale
        (``vstrong.models.uncertainty``): fitted after training and stored in the
        checkpoint; None (no uncertainty) until then."""

    @property
    def dim(self) -> int:
        """Feature dimension D."""
        return self.config.decoder.dim

    @property
    def input_size(self) -> tuple[int, int]:
        """``(W, H)`` of the model input."""
        return (self.config.input_width, self.config.input_height)

    @torch.no_grad()
    def encode(self, x: Tensor, levels: int | None = None) -> list[Tensor]:
        """Frozen encoder features (no autograd graph; cacheable).

        ``(B, 3, H, W)`` normalised → one ``(B, C_i, ceil(H/s_i), ceil(W/s_i))`` per stride
        (only the finest ``levels`` of them if given; the cache stores all).
        """
        return self.encoder(x, levels=levels)

    def decode(self, features: list[Tensor]) -> Tensor:
        """Encoder features → ``(B, D, H/output_stride, W/output_stride)`` raw features."""
        return self.decoder(features)

    def point_features(
        self, features: list[Tensor], uv: Tensor, image_size: tuple[int, int]
    ) -> Tensor:
        """Unit features at pixel coordinates (training path; see ``sample_points``).

        Args:
            features: encoder output for the batch.
            uv: ``(B, N, 2)`` pixel coordinates (u = col, v = row) in the model input.
            image_size: ``(W, H)`` of the model input.

        Returns:
            ``(B, N, D)`` L2-normalised features.
        """
        return sample_points(self.decode(features), uv, image_size)

    def dense_features(self, x: Tensor) -> Tensor:
        """``(B, 3, H, W)`` normalised image → ``(B, D, H, W)`` unit features at input size.

        Bilinear upsampling of the raw map then normalisation: the same features
        ``point_features`` reads at integer pixels.
        """
        # Only the scales the decoder reads: the encoder skips the coarser stages.
        raw = self.decode(self.encode(x, levels=self.decoder.used))
        raw = F.interpolate(raw, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return F.normalize(raw, dim=1, eps=1e-6)

    @torch.no_grad()
    def update_z(self, positive_features: Tensor, alpha: float | None = None) -> None:
        """EMA update of ``z`` with trajectory-positive features.

        ``m = normalise(mean_k F_k)``; the first call sets ``z = m`` (initialising from
        zeros would leave z almost at zero after one epoch with alpha 0.999); later calls
        ``z = normalise(alpha * normalise(z) + (1 - alpha) * m)``. An empty batch (K = 0)
        changes nothing.

        Args:
            positive_features: ``(K, D)`` (unit) features of trajectory positives; any
                leading dims are flattened.
            alpha: this update's EMA coefficient (default ``config.ema_alpha``); the
                trainer's optional warm-up passes smaller values early on.
        """
        f = positive_features.detach().reshape(-1, self.dim).to(self.z)
        if f.shape[0] == 0:
            return
        m = F.normalize(F.normalize(f, dim=-1, eps=1e-6).mean(0), dim=0, eps=1e-6)
        if not bool(self.z_initialised):
            self.z.copy_(m)
            self.z_initialised.fill_(True)
            return
        a = self.config.ema_alpha if alpha is None else float(alpha)
        z = F.normalize(self.z, dim=0, eps=1e-6)
        self.z.copy_(F.normalize(a * z + (1.0 - a) * m, dim=0, eps=1e-6))

    def score(self, dense: Tensor) -> Tensor:
        """``(B, D, H, W)`` unit features → ``(B, H, W)`` score ``F . z`` in [-1, 1]
        (high = traversable)."""
        s = torch.einsum("bdhw,d->bhw", dense, self.z.to(dense.dtype))
        return s.clamp(-1.0, 1.0)

    def cost(self, dense: Tensor) -> Tensor:
        """``(B, D, H, W)`` unit features → ``(B, H, W)`` calibrated cost in [0, 1],
        P(not traversable) (``self.calibration`` of the score)."""
        return self.calibration.cost_torch(self.score(dense))

    def score_raw(self, raw: Tensor, size: tuple[int, int]) -> Tensor:
        """``(B, D, h, w)`` raw decoder features → ``(B, H, W)`` score at ``size`` in
        [-1, 1]: ``score(dense features)`` without forming the ``(B, D, H, W)`` maps
        (:func:`vstrong.models.decoder.upsampled_score`, equal to float rounding)."""
        return upsampled_score(raw, self.z, size).clamp(-1.0, 1.0)

    def forward(self, x: Tensor) -> Tensor:
        """``(B, 3, H, W)`` normalised image → ``(B, H, W)`` score. No side effects.

        ``score(dense_features(x))``, computed by :meth:`score_raw`.
        """
        raw = self.decode(self.encode(x, levels=self.decoder.used))
        return self.score_raw(raw, tuple(x.shape[-2:]))

    def trainable_state_dict(self) -> dict[str, Tensor]:
        """What a checkpoint stores: ``decoder.*`` weights, ``z`` and ``z_initialised``
        (the frozen encoder is rebuilt from its own weights)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("encoder.")}
