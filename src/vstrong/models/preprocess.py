"""Image and coordinate preparation shared by training (feature cache) and inference.

Lives in ``models/`` so that ``training/`` and ``inference/`` both use the same resize and
normalisation (training must not import inference).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor


def resize_images(images: Sequence[NDArray[np.uint8]], size: tuple[int, int]) -> NDArray[np.uint8]:
    """Resize uint8 ``(H, W, 3)`` RGB images to ``size = (W, H)`` and stack them.

    Area interpolation when shrinking (no aliasing), bilinear when enlarging.

    Returns:
        ``(B, H, W, 3)`` uint8.
    """
    W, H = size
    out = []
    for img in images:
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"expected a uint8 (H, W, 3) RGB image, got {img.dtype} {img.shape}")
        if img.shape[:2] != (H, W):
            shrink = img.shape[0] > H or img.shape[1] > W
            img = cv2.resize(
                img, (W, H), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            )
        out.append(img)
    return np.stack(out)


def prepare_images(
    images: Sequence[NDArray[np.uint8]],
    size: tuple[int, int],
    mean: tuple[float, float, float],
    std: tuple[float, float, float],
    device: torch.device | str = "cpu",
    channels_last: bool = False,
) -> Tensor:
    """uint8 RGB images → ``(B, 3, H, W)`` float32 model input (resized, normalised).

    Args:
        images: ``(H_i, W_i, 3)`` uint8 RGB images (sizes may differ).
        size: model input ``(W, H)``.
        mean, std: the encoder's normalisation (``encoder.meta``), for images in [0, 1].
        device: where the tensor goes (the uint8 batch is moved, then converted).
        channels_last: return a channels-last tensor (faster CPU convolutions).
    """
    batch = torch.from_numpy(resize_images(images, size)).to(device)
    x = batch.permute(0, 3, 1, 2).float()  # NHWC memory viewed as NCHW: channels-last
    m = torch.tensor(mean, device=x.device).view(1, 3, 1, 1) * 255.0
    inv = 1.0 / (torch.tensor(std, device=x.device).view(1, 3, 1, 1) * 255.0)
    x = (x - m) * inv
    return x.contiguous(
        memory_format=torch.channels_last if channels_last else torch.contiguous_format
    )


def scale_uv(uv: Tensor, from_size: tuple[int, int], to_size: tuple[int, int]) -> Tensor:
    """Pixel coordinates in an image of ``from_size = (W, H)`` → the same points in that
    image resized to ``to_size``. Pixel centres are at integers, so the map is
    ``u' = (u + 0.5) * W' / W - 0.5`` (and likewise for v).

    Args:
        uv: ``(..., 2)`` (u = column, v = row).
    """
    s = torch.tensor(
        [to_size[0] / from_size[0], to_size[1] / from_size[1]], dtype=uv.dtype, device=uv.device
    )
    return (uv + 0.5) * s - 0.5
