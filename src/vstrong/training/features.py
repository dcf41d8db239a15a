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

The features are computed by the encoder behind a backend (:class:`FeatureEncoder`:
``torch``, or ``openvino``, which compiles the encoder once per cache build, at the model
input size with every level, the first time a frame is missing). The backend is *not* part
of the key: OpenVINO's CPU plugin runs the same oneDNN kernels as torch's channels-last
convolutions, and on EfficientNet-Lite1 at 320x240 (60 synthetic forest-trail frames) the
largest difference of any feature at any level was 0 (bitwise equal; against torch's
contiguous layout 1.8e-4 on features up to 59, 3e-6 of their size). Another CPU may pick
other kernels for either, which moves features by such a rounding-level amount, far below
the float16 they are stored in (4.9e-4 relative), so a cache filled by one backend is the
cache the other would fill; keying on it would only recompute equal files.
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

# The one import of the encoder backends in training/ (its config checks read BACKENDS and
# ENV_BACKEND from here too).
from vstrong.models.backends import BACKENDS as BACKENDS
from vstrong.models.backends import ENV_BACKEND as ENV_BACKEND
from vstrong.models.backends import (
    BackendError,
    CompiledEncoder,
    check_backend,
    compile_encoder,
    resolve_backend,
)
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


class FeatureEncoder:
    """The frozen encoder as the feature cache runs it: uint8 images → every level of its
    features at the model input size, by torch or by an OpenVINO graph compiled on first
    use (a build whose frames are all cached compiles nothing); one instance serves every
    cache it fills, so a run over several logs compiles once.

    Attributes:
        encoder: the torch encoder (the features' definition).
        size: model input ``(W, H)``.
        backend: the resolved backend, ``"torch"`` or ``"openvino"``.
        compiled: the compiled encoder once one was made (None before and for torch).
    """

    def __init__(
        self,
        encoder: Encoder,
        size: tuple[int, int],
        backend: str = "auto",
        device: str = "cpu",
        cache_dir: str | Path | None = None,
    ) -> None:
        """
        Args:
            backend: ``"auto"``, ``"torch"`` or ``"openvino"``
                (:func:`vstrong.models.backends.resolve_backend`); ``auto`` is torch
                off the CPU, where the OpenVINO graph cannot run.
            device: where torch runs the encoder.
            cache_dir: compiled-encoder cache root (default
                :func:`vstrong.models.backends.compiled_cache_dir`).

        Raises:
            UnknownBackendError: an unknown ``backend`` (or pinned value).
            BackendError: ``openvino`` asked for with a non-CPU ``device``.
        """
        check_backend(backend)
        on_cpu = torch.device(device).type == "cpu"
        resolved = "torch" if backend == "auto" and not on_cpu else resolve_backend(backend)
        if resolved != "torch" and not on_cpu:
            raise BackendError(f"backend {resolved!r} runs the encoder on the CPU, not {device}")
        self.encoder = encoder
        self.size = (int(size[0]), int(size[1]))
        self.backend = resolved
        self.device = device
        self.cache_dir = cache_dir
        self.compiled: CompiledEncoder | None = None

    def _compiled(self) -> CompiledEncoder | None:
        if self.backend == "torch":
            return None
        if self.compiled is None:
            # every level: the cache stores all of them, whatever the decoder reads
            self.compiled = compile_encoder(
                self.encoder, self.size, self.backend, levels=None, cache_dir=self.cache_dir
            )
        return self.compiled

    def __call__(self, images: Sequence[np.ndarray]) -> list[torch.Tensor]:
        """uint8 ``(H, W, 3)`` RGB images → one ``(B, C_i, h_i, w_i)`` float32 tensor per
        level (as :func:`encode_images`)."""
        return encode_images(
            self.encoder, images, self.size, self.device, compiled=self._compiled()
        )


class FeatureCache:
    """Per-frame cached encoder features of one log."""

    def __init__(
        self, log: Log, key: str, cache_root: Path | None = None, backend: str = "auto"
    ) -> None:
        """
        Args:
            key: :func:`feature_key` of the encoder and input size.
            cache_root: cache root (default ``<log>/cache``).
            backend: who fills missing features when :meth:`ensure` is given a torch
                encoder (:class:`FeatureEncoder`); not part of the folder name (the
                module docstring says why).
        """
        self.log = log
        self.backend = check_backend(backend)
        self._runner: FeatureEncoder | None = None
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
        encoder: Encoder | FeatureEncoder,
        positions: Sequence[int],
        width: int,
        height: int,
        device: str = "cpu",
        batch_size: int = 4,
        ctx: DistContext | None = None,
        progress: bool = True,
    ) -> None:
        """Compute the missing features of ``positions`` (this rank's shard of them).

        ``encoder`` is a :class:`FeatureEncoder` (used as it is, compiled or not), or the
        torch encoder, run by this cache's ``backend``: the :class:`FeatureEncoder` of an
        earlier call on the same encoder, size and device is reused, so a later call (the
        calibration's held-out frames) does not compile the encoder again.
        """
        ctx = ctx or DistContext()
        todo = [p for p in ctx.shard(list(positions)) if not self.has(p)]
        runner = self._feature_encoder(encoder, (width, height), device)
        bar = progress_bar(
            total=len(todo),
            desc=f"features {self.log.root.name}",
            unit="frame",
            enabled=progress and bool(todo),
            leave=False,
        )
        if todo:
            runner.encoder.to(runner.device)
        for start in range(0, len(todo), batch_size):
            chunk = todo[start : start + batch_size]
            feats = runner([self.log.load_image(p) for p in chunk])
            for j, p in enumerate(chunk):
                self.store(p, [f[j] for f in feats])
            bar.update(len(chunk))
        bar.close()
        ctx.barrier()

    def _feature_encoder(
        self, encoder: Encoder | FeatureEncoder, size: tuple[int, int], device: str
    ) -> FeatureEncoder:
        if isinstance(encoder, FeatureEncoder):
            if encoder.size != size:
                raise ValueError(
                    f"feature encoder made for input {encoder.size}, the cache is {size}"
                )
            self._runner = encoder
            return encoder
        r = self._runner
        if r is None or r.encoder is not encoder or r.size != size or r.device != device:
            # made lazily: nothing is compiled unless a frame is missing
            r = self._runner = FeatureEncoder(encoder, size, self.backend, device)
        return r


def encode_images(
    encoder: Encoder,
    images: Sequence[np.ndarray],
    size: tuple[int, int],
    device: str = "cpu",
    levels: int | None = None,
    compiled: CompiledEncoder | None = None,
) -> list[torch.Tensor]:
    """uint8 ``(H, W, 3)`` RGB images → the frozen encoder's features at model input
    ``size`` = ``(W, H)``: one ``(B, C_i, h_i, w_i)`` float32 tensor per scale (the finest
    ``levels`` only, if given; the cache stores all of them).

    The cache's (and the cache benchmark's) one way of running the encoder. Inputs go in
    channels-last, which oneDNN convolutions run about 20% faster on CPU; the encoder's
    weights are converted in place the first time (a no-op afterwards). With ``compiled``
    (:func:`vstrong.models.backends.compile_encoder` of ``encoder`` at ``size``, with
    at least ``levels`` levels) the compiled graph runs instead; the images are prepared
    the same way.
    """
    x = prepare_images(list(images), size, encoder.meta.mean, encoder.meta.std).to(device)
    if compiled is not None and compiled.backend != "torch":
        every = len(encoder.meta.strides)
        n = every if levels is None else max(1, min(int(levels), every))
        if n > compiled.levels:
            raise ValueError(f"compiled encoder has {compiled.levels} levels, {n} asked for")
        return [f.contiguous() for f in compiled(x)[:n]]
    if x.device.type == "cpu":
        encoder.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        return [f.contiguous() for f in encoder(x, levels=levels)]


def _log_id(log: Log) -> str:
    resolved = str(log.root.resolve())
    return f"{log.root.name}-{hashlib.sha1(resolved.encode()).hexdigest()[:8]}"
