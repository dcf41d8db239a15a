"""Hugging Face transformers encoders (SAM ViT, DINOv2) loaded from local folders.

Nothing is downloaded: each encoder reads a ``save_pretrained`` folder (``config.json``
plus weights) as downloaded from the hub, by default ``weights_dir() / <name>``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from safetensors import SafetensorError
from torch import Tensor

from vstrong.models.encoders.base import IMAGENET_MEAN, IMAGENET_STD, Encoder, EncoderMeta
from vstrong.models.errors import EncoderWeightsFormatError, EncoderWeightsNotFoundError
from vstrong.utils.optional import require
from vstrong.utils.paths import WEIGHTS_ENV, weights_dir

# registry name -> hub repository to download into weights_dir() / name
HUB_IDS: dict[str, str] = {
    "sam-vit-b": "facebook/sam-vit-base",
    "sam-vit-l": "facebook/sam-vit-large",
    "sam-vit-h": "facebook/sam-vit-huge",
    "dinov2-small": "facebook/dinov2-small",
    "dinov2-base": "facebook/dinov2-base",
    "dinov2-large": "facebook/dinov2-large",
}


def weights_folder(name: str, weights: str | Path | None) -> Path:
    """The folder an HF encoder loads from, or a clear error saying what to put where."""
    folder = Path(weights).expanduser() if weights is not None else weights_dir() / name
    if not (folder / "config.json").is_file():
        hub = HUB_IDS.get(name, "<hub id>")
        state = "has no config.json" if folder.is_dir() else "does not exist"
        raise EncoderWeightsNotFoundError(
            f"encoder {name!r} needs pretrained weights in {folder} (a save_pretrained folder "
            f"with config.json and model.safetensors), which {state}. Download them with e.g. "
            f"`huggingface-cli download {hub} --local-dir {weights_dir() / name}` (or set "
            f"{WEIGHTS_ENV} to the folder holding {name}/, or pass the folder as the encoder "
            "weights)."
        )
    return folder


SAFETENSORS_FILES = ("model.safetensors", "model.safetensors.index.json")
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")


def _from_pretrained(cls: Any, name: str, folder: Path) -> Any:
    """``cls.from_pretrained(folder)`` reading safetensors only.

    Pickled weights (``pytorch_model.bin``) are never opened: unpickling runs code from
    the file, and torch's weights-only unpickler fails on some of them with a traceback.
    """
    if not any((folder / f).is_file() for f in SAFETENSORS_FILES):
        pickles = sorted(p.name for p in folder.iterdir() if p.suffix in PICKLE_SUFFIXES)
        found = f" (it has {', '.join(pickles)}: pickled weights)" if pickles else ""
        raise EncoderWeightsFormatError(
            f"encoder {name!r}: {folder} holds no model.safetensors{found}; vstrong loads "
            "only safetensors weights, which cannot run code. Download the hub folder with "
            f"its model.safetensors (`huggingface-cli download {HUB_IDS.get(name, '<hub id>')}"
            f" --local-dir {folder}`), or convert the file with transformers' "
            "save_pretrained(..., safe_serialization=True) where you trust it"
        )
    try:
        return cls.from_pretrained(str(folder), use_safetensors=True)
    except (OSError, ValueError, SafetensorError) as e:
        detail = " ".join(str(e).split())  # the CLI prints errors on one line
        raise EncoderWeightsFormatError(
            f"encoder {name!r}: the weights in {folder} do not load: {detail}"
        ) from e


def _normalisation(folder: Path) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Mean/std from the folder's ``preprocessor_config.json``, ImageNet's if absent."""
    pre = folder / "preprocessor_config.json"
    if pre.is_file():
        cfg = json.loads(pre.read_text())
        mean, std = cfg.get("image_mean"), cfg.get("image_std")
        if mean and std and len(mean) == 3 and len(std) == 3:
            return tuple(float(v) for v in mean), tuple(float(v) for v in std)  # type: ignore[return-value]
    return IMAGENET_MEAN, IMAGENET_STD


class SamEncoder(Encoder):
    """The SAM ViT image encoder (with its neck): one stride-16 map of 256 channels.

    SAM's absolute position embedding fixes the input at ``image_size`` squared (1024).
    As SAM's own processor does, the input is resized so its longer side is
    ``image_size``, padded at the bottom/right with zeros (the mean colour after
    normalisation), encoded, and the valid part of the embedding is cropped and resized
    to ``(ceil(H/16), ceil(W/16))``, so any input size multiple of 16 works.
    """

    def __init__(self, name: str, weights: str | Path | None = None) -> None:
        super().__init__()
        # The weights folder first: it is the more likely thing to be missing, and its
        # message says what to download.
        folder = weights_folder(name, weights)
        transformers = require("transformers", f"the {name} encoder")
        # .float(): transformers may keep a half-precision checkpoint's dtype
        sam = _from_pretrained(transformers.SamModel, name, folder).float()
        self.vision = sam.vision_encoder
        cfg = self.vision.config
        self.image_size = int(cfg.image_size)
        self.patch = int(cfg.patch_size)
        mean, std = _normalisation(folder)
        self.meta = EncoderMeta(
            name=name,
            mean=mean,
            std=std,
            strides=(self.patch,),
            channels=(int(cfg.output_channels),),
            input_multiple=self.patch,
        )
        self.freeze()

    def forward(self, x: Tensor, levels: int | None = None) -> list[Tensor]:
        """``(B, 3, H, W)`` normalised → ``[(B, 256, H/16, W/16)]`` (one level, so
        ``levels`` changes nothing)."""
        self.check_input(x)
        H, W = x.shape[-2:]
        S = self.image_size
        scale = S / max(H, W)
        h, w = min(S, round(H * scale)), min(S, round(W * scale))
        if (h, w) != (H, W):
            x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        x = F.pad(x, (0, S - w, 0, S - h))
        emb = self.vision(pixel_values=x).last_hidden_state  # (B, C, S/p, S/p)
        emb = emb[:, :, : math.ceil(h / self.patch), : math.ceil(w / self.patch)]
        out_size = (math.ceil(H / self.patch), math.ceil(W / self.patch))
        if tuple(emb.shape[-2:]) != out_size:
            emb = F.interpolate(emb, size=out_size, mode="bilinear", align_corners=False)
        return [emb]


class Dinov2Encoder(Encoder):
    """DINOv2 ViT patch tokens (after the final layer norm) as one stride-14 map.

    DINOv2 interpolates its position embedding to any grid, so the input is only resized
    up to the next multiple of 14 (a stretch of at most 13 pixels); the output grid is
    ``(ceil(H/14), ceil(W/14))``. ``input_multiple`` is therefore 1.
    """

    def __init__(self, name: str, weights: str | Path | None = None) -> None:
        super().__init__()
        # The weights folder first: it is the more likely thing to be missing, and its
        # message says what to download.
        folder = weights_folder(name, weights)
        transformers = require("transformers", f"the {name} encoder")
        self.vit = _from_pretrained(transformers.Dinov2Model, name, folder).float()
        cfg = self.vit.config
        self.patch = int(cfg.patch_size)
        mean, std = _normalisation(folder)
        self.meta = EncoderMeta(
            name=name,
            mean=mean,
            std=std,
            strides=(self.patch,),
            channels=(int(cfg.hidden_size),),
            input_multiple=1,
        )
        self.freeze()

    def forward(self, x: Tensor, levels: int | None = None) -> list[Tensor]:
        """``(B, 3, H, W)`` normalised → ``[(B, C, ceil(H/14), ceil(W/14))]`` (one level,
        so ``levels`` changes nothing)."""
        self.check_input(x)
        B, _, H, W = x.shape
        h, w = math.ceil(H / self.patch), math.ceil(W / self.patch)
        if (h * self.patch, w * self.patch) != (H, W):
            x = F.interpolate(
                x, size=(h * self.patch, w * self.patch), mode="bilinear", align_corners=False
            )
        tokens = self.vit(pixel_values=x).last_hidden_state  # (B, 1 + h*w, C), CLS first
        patches = tokens[:, tokens.shape[1] - h * w :, :]
        return [patches.transpose(1, 2).reshape(B, -1, h, w)]
