"""The frozen-encoder interface: metadata plus a module that returns multi-scale features."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class EncoderMeta:
    """What the rest of vstrong needs to know about an encoder (nothing else hard-codes it).

    Attributes:
        name: registry name, e.g. ``"efficientnet-lite0"``.
        mean: per-channel RGB mean of the input normalisation (images in [0, 1]).
        std: per-channel RGB standard deviation of the input normalisation.
        strides: output stride of each returned feature map, finest first.
        channels: number of channels of each returned feature map (same order as strides).
        input_multiple: the model input height and width must be multiples of this.
            Feature map ``i`` has size ``(ceil(H / strides[i]), ceil(W / strides[i]))``.
    """

    name: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    strides: tuple[int, ...]
    channels: tuple[int, ...]
    input_multiple: int

    def __post_init__(self) -> None:
        if len(self.strides) != len(self.channels) or not self.strides:
            raise ValueError(
                f"{self.name}: strides {self.strides} and channels {self.channels} "
                "must be non-empty and of equal length"
            )
        if list(self.strides) != sorted(self.strides):
            raise ValueError(f"{self.name}: strides {self.strides} must be finest first")

    @property
    def num_features(self) -> int:
        """Channels of the deepest (last, coarsest) feature map, as timm's ``num_features``.

        The total over all scales is :attr:`total_features`.
        """
        return self.channels[-1]

    @property
    def total_features(self) -> int:
        """Sum of the channels over all returned scales."""
        return sum(self.channels)


def normalise_images(
    images: Tensor | np.ndarray, mean: tuple[float, float, float], std: tuple[float, float, float]
) -> Tensor:
    """Convert images to the normalised float input of an encoder.

    Args:
        images: uint8 RGB in [0, 255] or float RGB in [0, 1]; either channels-first
            ``(B, 3, H, W)`` / ``(3, H, W)`` tensors, or numpy ``(H, W, 3)`` / ``(B, H, W, 3)``
            arrays (numpy is taken as channels-last, the way images come from OpenCV/PIL).
        mean, std: per-channel normalisation.

    Returns:
        ``(B, 3, H, W)`` float32 tensor, ``(x - mean) / std``.
    """
    if isinstance(images, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(images))
        t = t.unsqueeze(0) if t.ndim == 3 else t
        t = t.permute(0, 3, 1, 2)
    else:
        t = images.unsqueeze(0) if images.ndim == 3 else images
    if t.ndim != 4 or t.shape[1] != 3:
        raise ValueError(f"expected RGB images with 3 channels, got shape {tuple(t.shape)}")
    x = t.float() / 255.0 if t.dtype == torch.uint8 else t.float()
    m = torch.tensor(mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - m) / s


class Encoder(nn.Module):
    """A frozen pretrained image encoder returning one feature map per stride.

    Subclasses set :attr:`meta`, build their network and call :meth:`freeze` at the end
    of ``__init__``. The encoder never trains: its parameters do not require grad and it
    stays in eval mode even when ``.train()`` is called on a parent module (BatchNorm
    statistics and dropout of a pretrained trunk must not change).
    """

    meta: EncoderMeta

    def freeze(self) -> None:
        """Stop gradients and fix eval mode."""
        for p in self.parameters():
            p.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True) -> Encoder:
        """Ignore ``mode``: a frozen encoder is always in eval mode."""
        return super().train(False)

    def normalise(self, images: Tensor | np.ndarray) -> Tensor:
        """Images (uint8 in [0, 255] or float in [0, 1]) to this encoder's normalised input.

        See :func:`normalise_images` for the accepted layouts; the result is on this
        encoder's device.
        """
        x = normalise_images(images, self.meta.mean, self.meta.std)
        try:
            device = next(self.parameters()).device
        except StopIteration:
            device = x.device
        return x.to(device)

    def check_input(self, x: Tensor) -> None:
        """Raise a clear error for a wrongly shaped input."""
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"{self.meta.name}: expected (B, 3, H, W), got {tuple(x.shape)}")
        m = self.meta.input_multiple
        if x.shape[-2] % m or x.shape[-1] % m:
            raise ValueError(
                f"{self.meta.name}: input height and width must be multiples of "
                f"{m}, got {x.shape[-2]}x{x.shape[-1]}"
            )

    def forward(self, x: Tensor, levels: int | None = None) -> list[Tensor]:
        """Multi-scale features.

        Args:
            x: ``(B, 3, H, W)`` float, RGB in [0, 1] normalised with ``meta.mean/std``.
            levels: return only the finest this many maps (None: all); an encoder may
                then skip the work of the coarser ones.

        Returns:
            one ``(B, C_i, ceil(H / s_i), ceil(W / s_i))`` tensor per ``s_i`` in
            ``meta.strides``, in that order.
        """
        raise NotImplementedError
