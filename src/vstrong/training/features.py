"""The feature cache: the encoder is frozen, so its features are computed once per frame
and stored; later epochs, ablations and few-shot runs cost only the decoder.

Layout: ``<cache root>/features/<key>-<images>/<frame index>.safetensors`` with one tensor
per encoder scale (``s0``, ``s1``, ...) stored as float16. ``key`` (:func:`feature_key`)
names the encoder, the *content* of its weights (a SHA-256 of the weights file or folder,
computed once per file and remembered: ``vstrong.utils.hashing``) and the model input size;
``images`` digests the log's image files (index, path, size, modification time;
``vstrong.logs.log_fingerprint``). Changing any of them gives a new folder, so stale
features are never reused: not for other weights saved under the same name, nor for an
edited image. Old folders are left alone and can be deleted. Each file is written
atomically; an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from vstrong.labels import check_cache_root
from vstrong.logs import Log, log_fingerprint
from vstrong.models.encoders import Encoder
from vstrong.models.encoders.efficientnet import VARIANTS, default_weights_file
from vstrong.models.encoders.hf import HUB_IDS
from vstrong.models.preprocess import prepare_images
from vstrong.training.distributed import DistContext
from vstrong.utils.atomic import atomic_write_bytes
from vstrong.utils.hashing import tree_digest
from vstrong.utils.paths import weights_dir
from vstrong.utils.progress import progress as progress_bar

# Bump when the way features are computed or stored changes (preprocessing, dtype), so
# old caches are not reused.
FEATURES_VERSION = 1


def feature_key(
    encoder_name: str, encoder_weights: str | Path | None, width: int, height: int
) -> str:
    """``<encoder>-<12 hex digits of the weights' content>-<W>x<H>``.

    The weights are found as :func:`vstrong.models.encoders.create_encoder` finds them
    (``encoder_weights``, else the file in the pip package for EfficientNet, else
    ``<weights dir>/<encoder>`` for Hugging Face models) and hashed by content, so other
    weights saved under the same path never reuse these features.
    """
    return f"{encoder_name}-{weights_digest(encoder_name, encoder_weights)[:12]}-{width}x{height}"


def weights_location(encoder_name: str, encoder_weights: str | Path | None) -> Path | None:
    """The weights file / folder an encoder loads (None: an encoder registered without
    one, e.g. a test's random encoder)."""
    if encoder_weights is not None:
        return Path(encoder_weights).expanduser()
    if encoder_name in VARIANTS:
        return default_weights_file(encoder_name)
    if encoder_name in HUB_IDS:
        return weights_dir() / encoder_name
    return None


def weights_digest(encoder_name: str, encoder_weights: str | Path | None) -> str:
    """SHA-256 (hex) of the encoder name, the feature format version and the content of
    the encoder's weights (see :func:`weights_location`)."""
    path = weights_location(encoder_name, encoder_weights)
    h = hashlib.sha256(f"vstrong-features-{FEATURES_VERSION}\n{encoder_name}\n".encode())
    if path is None:
        h.update(b"no weights file")
    elif path.exists():
        h.update(tree_digest(path).encode())
    else:  # the encoder cannot be built either; keep the key well defined
        h.update(f"missing {path}".encode())
    return h.hexdigest()


class FeatureCache:
    """Per-frame cached encoder features of one log."""

    def __init__(self, log: Log, key: str, cache_root: Path | None = None) -> None:
        self.log = log
        if cache_root is not None:
            check_cache_root(cache_root)
        root = (cache_root / _log_id(log)) if cache_root is not None else log.root / "cache"
        images = log_fingerprint(log, ("images",))[:12]
        self.key = f"{key}-{images}"
        """The folder name: the encoder key and the digest of the log's image files."""
        self.folder = root / "features" / self.key

    def path(self, position: int) -> Path:
        return self.folder / f"{self.log.records[position].index:06d}.safetensors"

    def has(self, position: int) -> bool:
        return self.path(position).is_file()

    def load(self, position: int) -> list[torch.Tensor]:
        """Features of frame ``position``: one (C_i, h_i, w_i) float32 tensor per scale."""
        p = self.path(position)
        try:
            tensors = st_load(p.read_bytes())
        except (OSError, SafetensorError) as e:
            raise RuntimeError(
                f"{p}: unreadable feature cache file ({e}); delete it and rerun"
            ) from e
        return [tensors[f"s{i}"].float() for i in range(len(tensors))]

    def store(self, position: int, features: Sequence[torch.Tensor]) -> None:
        data = {
            f"s{i}": f.detach().to("cpu", torch.float16).contiguous()
            for i, f in enumerate(features)
        }
        atomic_write_bytes(self.path(position), st_save(data))

    def ensure(
        self,
        encoder: Encoder,
        positions: Sequence[int],
        width: int,
        height: int,
        device: str = "cpu",
        batch_size: int = 4,
        ctx: DistContext | None = None,
        progress: bool = True,
    ) -> None:
        """Compute the missing features of ``positions`` (this rank's shard of them)."""
        ctx = ctx or DistContext()
        todo = [p for p in ctx.shard(list(positions)) if not self.has(p)]
        bar = progress_bar(
            total=len(todo),
            desc=f"features {self.log.root.name}",
            unit="frame",
            enabled=progress and bool(todo),
            leave=False,
        )
        encoder = encoder.to(device)
        for start in range(0, len(todo), batch_size):
            chunk = todo[start : start + batch_size]
            feats = encode_images(
                encoder, [self.log.load_image(p) for p in chunk], (width, height), device
            )
            for j, p in enumerate(chunk):
                self.store(p, [f[j] for f in feats])
            bar.update(len(chunk))
        bar.close()
        ctx.barrier()


def encode_images(
    encoder: Encoder,
    images: Sequence[np.ndarray],
    size: tuple[int, int],
    device: str = "cpu",
    levels: int | None = None,
) -> list[torch.Tensor]:
    """uint8 ``(H, W, 3)`` RGB images → the frozen encoder's features at model input
    ``size`` = ``(W, H)``: one ``(B, C_i, h_i, w_i)`` float32 tensor per scale (the finest
    ``levels`` only, if given; the cache stores all of them).

    The cache's (and the cache benchmark's) one way of running the encoder. Inputs go in
    channels-last, which oneDNN convolutions run about 20% faster on CPU; the encoder's
    weights are converted in place the first time (a no-op afterwards).
    """
    x = prepare_images(list(images), size, encoder.meta.mean, encoder.meta.std).to(device)
    if x.device.type == "cpu":
        encoder.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        return [f.contiguous() for f in encoder(x, levels=levels)]


def _log_id(log: Log) -> str:
    resolved = str(log.root.resolve())
    return f"{log.root.name}-{hashlib.sha1(resolved.encode()).hexdigest()[:8]}"
