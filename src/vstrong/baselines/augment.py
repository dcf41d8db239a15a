"""Image augmentations for the SimCLR term, in plain torch (no torchvision): random
resized crop, horizontal flip, colour jitter (brightness, contrast, saturation)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from torch import Tensor


def random_resized_crop(
    img: Tensor,
    size: tuple[int, int],
    scale: tuple[float, float],
    g: torch.Generator,
    ratio: tuple[float, float] = (3 / 4, 4 / 3),
) -> Tensor:
    """Crop a random box of area fraction in ``scale`` and aspect ratio in ``ratio``
    (log-uniform), resized bilinearly to ``size``.

    Args:
        img: ``(3, H, W)`` float image in [0, 1].
        size: output ``(W, H)``.
        g: the generator (augmentations are reproducible from the run seed).

    Returns:
        ``(3, size[1], size[0])``.
    """
    _, h, w = img.shape
    area = h * w
    for _ in range(10):  # as torchvision: try a few boxes, else fall back to the whole image
        a = area * float(torch.empty(1).uniform_(scale[0], scale[1], generator=g))
        r = math.exp(
            float(torch.empty(1).uniform_(math.log(ratio[0]), math.log(ratio[1]), generator=g))
        )
        cw, ch = round(math.sqrt(a * r)), round(math.sqrt(a / r))
        if 0 < cw <= w and 0 < ch <= h:
            x0 = int(torch.randint(0, w - cw + 1, (1,), generator=g))
            y0 = int(torch.randint(0, h - ch + 1, (1,), generator=g))
            break
    else:
        x0, y0, cw, ch = 0, 0, w, h
    crop = img[:, y0 : y0 + ch, x0 : x0 + cw]
    return F.interpolate(crop[None], size=(size[1], size[0]), mode="bilinear", align_corners=False)[
        0
    ]


def colour_jitter(img: Tensor, strength: float, g: torch.Generator) -> Tensor:
    """Brightness, contrast and saturation factors drawn from
    ``[1 - strength, 1 + strength]``, applied in a random order, clamped to [0, 1].

    Args:
        img: ``(3, H, W)`` RGB in [0, 1].
    """
    if strength <= 0:
        return img
    factors = torch.empty(3).uniform_(1 - strength, 1 + strength, generator=g)
    grey_w = torch.tensor([0.299, 0.587, 0.114], dtype=img.dtype).view(3, 1, 1)
    for k in torch.randperm(3, generator=g).tolist():
        f = float(factors[k])
        if k == 0:  # brightness
            img = img * f
        elif k == 1:  # contrast: blend with the mean grey level
            img = (img - (img * grey_w).sum(0).mean()) * f + (img * grey_w).sum(0).mean()
        else:  # saturation: blend with the grey image
            grey = (img * grey_w).sum(0, keepdim=True)
            img = (img - grey) * f + grey
        img = img.clamp(0.0, 1.0)
    return img


def augment_view(
    img: Tensor,
    size: tuple[int, int],
    scale: tuple[float, float],
    jitter: float,
    g: torch.Generator,
) -> Tensor:
    """One SimCLR view: crop + flip (p = 0.5) + colour jitter. ``(3, H, W)`` in [0, 1] →
    ``(3, size[1], size[0])`` in [0, 1]."""
    v = random_resized_crop(img, size, scale, g)
    if float(torch.rand(1, generator=g)) < 0.5:
        v = v.flip(-1)
    return colour_jitter(v, jitter, g)
