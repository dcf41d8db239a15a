"""``Predictor``: uint8 RGB images in, score and cost maps at the image size out."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from numpy.typing import NDArray
from torch import Tensor, nn

from vstrong.models.backends import (
    BackendError,
    CompiledEncoder,
    compile_encoder,
    resolve_backend,
)
from vstrong.models.calibration import Calibration, model_calibration
from vstrong.models.preprocess import prepare_images
from vstrong.models.uncertainty import FeatureMemory, combine
from vstrong.utils.allocator import tune_allocator


@dataclass
class Prediction:
    """Per-pixel outputs for one image, at the image's own size.

    Attributes:
        score: ``(H, W)`` float32 traversability score ``F . z`` in [-1, 1] (high =
            traversable).
        cost: ``(H, W)`` float32 calibrated cost in [0, 1]: the probability that the
            pixel is not traversable (the model's calibration of ``score``; the old
            ``(1 - score) / 2`` for a model without one).
        uncertainty: see the attribute.
    """

    score: NDArray[np.float32]
    cost: NDArray[np.float32]
    uncertainty: NDArray[np.float32] | None = None
    """``(H, W)`` float32 in [0, 1], 1 = unfamiliar or doubtful
    (:mod:`vstrong.models.uncertainty`); None for a model without a feature memory (the
    baselines, checkpoints written before it) or a predictor built with
    ``uncertainty=False``."""


class Predictor:
    """Wraps a traversability model (V-STRONG or a baseline) for camera images.

    Each image is resized to the model input size (area interpolation when shrinking),
    normalised with the encoder's mean/std, batched; the score is computed at the model
    input size and bilinearly upsampled to the image size; the cost is the model's
    calibration of it (``model.calibration``, see :mod:`vstrong.models.calibration`). On
    the CPU, building one raises glibc's allocator thresholds for the process
    (:func:`vstrong.utils.allocator.tune_allocator`; ``VSTRONG_MALLOC_TUNING=0`` opts out).

    Args:
        model: the model (moved to ``device``, put in eval mode).
        device: torch device string.
        autocast: run encoder and decoder under bf16 autocast (CPU with AVX-512/AMX, or
            GPU); the normalisation, score and outputs stay float32.
        compile: wrap the model in ``torch.compile`` (first call is slow).
        channels_last: use the channels-last memory format (faster convolutions on CPU).
        batch_size: images per forward pass.
        backend: who runs the frozen encoder: ``"torch"`` (the model as a module),
            ``"openvino"`` (compiled once for this CPU and cached,
            :func:`vstrong.models.backends.compile_encoder`; V-STRONG models on the CPU
            only) or ``"auto"`` (openvino where it can run and is installed, else torch:
            :func:`vstrong.models.backends.resolve_backend`; ``self.backend`` says
            which). The decoder, ``z``, score and calibration always run in torch, read
            from the model at every call, so a swapped decoder or ``z`` is followed.
        cache_dir: compiled-encoder cache root for ``"openvino"`` (default
            ``$XDG_CACHE_HOME/vstrong/compiled``).
        compiled: an encoder already compiled for this model's encoder, input size and
            decoder levels (another predictor's ``encoder_backend``): reused instead of
            compiling again, so predictors of successive models on one frozen encoder
            (online learning swaps them) share one compiled graph; its backend is used.
        uncertainty: compute ``Prediction.uncertainty`` when the model has a feature
            memory (``model.memory``); False skips it. With ``compile=True`` the encoder
            then runs eagerly (the compiled module returns the score only).
    """

    def __init__(
        self,
        model: nn.Module,
        device: str = "cpu",
        autocast: bool = False,
        compile: bool = False,
        channels_last: bool = True,
        batch_size: int = 8,
        backend: str = "auto",
        cache_dir: str | Path | None = None,
        compiled: CompiledEncoder | None = None,
        uncertainty: bool = True,
    ) -> None:
        # torch.compile wraps the whole module, so it keeps the encoder in torch
        backend = "torch" if compile and backend == "auto" else backend
        backend = compiled.backend if compiled is not None else backend
        backend = resolve_backend(backend, model, device)
        self.backend = backend
        if compile and backend != "torch":
            raise BackendError(
                f"compile=True (torch.compile) needs backend 'torch', not {backend!r}"
            )
        self.device = torch.device(device)
        if self.device.type == "cpu":
            # the per-frame activations would otherwise be page-faulted in anew every
            # frame (about a third of the torch path's time; vstrong.utils.allocator)
            tune_allocator()
        self.model = model.to(self.device).eval()
        self.channels_last = channels_last
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.autocast = autocast
        self.batch_size = max(1, int(batch_size))
        self._forward = torch.compile(self.model) if compile else self.model
        self.uncertainty = bool(uncertainty)
        self.encoder_backend: CompiledEncoder | None = None
        """The compiled encoder (``backend="openvino"``; its ``compile_seconds`` and
        ``from_cache`` say what the first use cost); None for torch."""
        if backend != "torch":
            self._check_splittable(backend)
            if compiled is not None:
                self._check_compiled(compiled)
                self.encoder_backend = compiled
            else:
                self.encoder_backend = self._compile_encoder(backend, cache_dir)

    def _check_compiled(self, compiled: CompiledEncoder) -> None:
        used = getattr(getattr(self.model, "decoder", None), "used", None)
        if tuple(compiled.input_size) != tuple(self.input_size) or compiled.levels != used:
            raise BackendError(
                f"the compiled encoder is for input {compiled.input_size} with "
                f"{compiled.levels} levels; this model needs {self.input_size} with {used}"
            )

    def _check_splittable(self, backend: str) -> None:
        model = self.model
        # The split forward below is TraversabilityModel's (encode, decode, score); the
        # baselines use their encoder features in their own ways.
        if not all(hasattr(model, a) for a in ("decode", "score_raw", "decoder")):
            raise BackendError(
                f"backend {backend!r} runs V-STRONG models only; a "
                f"{type(model).__name__} runs with backend 'torch'"
            )
        if self.device.type != "cpu":
            raise BackendError(f"backend {backend!r} runs on the CPU, not {self.device}")

    def _compile_encoder(self, backend: str, cache_dir: str | Path | None) -> CompiledEncoder:
        model = self.model
        return compile_encoder(
            model.encoder,
            self.input_size,
            backend,
            levels=model.decoder.used,
            cache_dir=cache_dir,
        )

    @property
    def calibration(self) -> Calibration:
        """The score -> cost map of the wrapped model (read at every call, so a model
        whose calibration is replaced is followed at once)."""
        return model_calibration(self.model)

    @classmethod
    def from_checkpoint(
        cls, folder: Path, encoder_weights: str | Path | None = None, **kwargs: object
    ) -> Predictor:
        """Load a checkpoint folder of any method (V-STRONG or a baseline) and wrap it."""
        from vstrong.methods import load_checkpoint

        model = load_checkpoint(Path(folder), encoder_weights=encoder_weights)
        return cls(model, **kwargs)  # type: ignore[arg-type]

    @property
    def input_size(self) -> tuple[int, int]:
        """``(W, H)`` the images are resized to."""
        return self.model.input_size

    def preprocess(self, images: Sequence[NDArray[np.uint8]]) -> Tensor:
        """uint8 ``(H, W, 3)`` RGB images → ``(B, 3, h, w)`` normalised model input."""
        for img in images:
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ValueError(
                    f"expected a uint8 (H, W, 3) RGB image, got {img.dtype} {img.shape}"
                )
        # The same resize + normalisation as the training feature cache (one function).
        meta = self.model.encoder.meta
        return prepare_images(
            images,
            self.input_size,
            meta.mean,
            meta.std,
            device=self.device,
            # the compiled encoder takes a plain (contiguous) array
            channels_last=self.channels_last and self.encoder_backend is None,
        )

    @property
    def memory(self) -> FeatureMemory | None:
        """The model's feature memory when uncertainty is on (read at every call, so a
        swapped model or memory is followed)."""
        return getattr(self.model, "memory", None) if self.uncertainty else None

    @torch.no_grad()
    def scores(self, x: Tensor) -> Tensor:
        """``(B, 3, h, w)`` normalised input → ``(B, h, w)`` float32 score."""
        return self.maps(x, novelty=False)[0]

    @torch.no_grad()
    def maps(self, x: Tensor, novelty: bool = True) -> tuple[Tensor, Tensor | None]:
        """``(B, 3, h, w)`` normalised input → ``(B, h, w)`` float32 score and the
        ``(B, h_0, w_0)`` novelty at the finest encoder stride (None without a memory, or
        when ``novelty`` is False)."""
        ctx = (
            torch.autocast(self.device.type, dtype=torch.bfloat16)
            if self.autocast
            else contextlib.nullcontext()
        )
        memory = self.memory if novelty else None
        with ctx:
            if self.encoder_backend is None and memory is None:
                return self._forward(x).float(), None
            model = self.model
            feats = self._encode(x)
            s = model.score_raw(model.decode(feats), tuple(x.shape[-2:]))
            n = memory.novelty(feats) if memory is not None else None
        return s.float(), n

    def _encode(self, x: Tensor) -> list[Tensor]:
        """The encoder levels the decoder reads, from the compiled encoder or torch."""
        model = self.model
        if self.encoder_backend is None:
            return model.encode(x, levels=model.decoder.used)
        feats = self.encoder_backend(x)
        if self.channels_last:
            feats = [f.contiguous(memory_format=torch.channels_last) for f in feats]
        return feats

    def __call__(
        self, images: NDArray[np.uint8] | Sequence[NDArray[np.uint8]]
    ) -> Prediction | list[Prediction]:
        """Predict.

        Args:
            images: one ``(H, W, 3)`` uint8 RGB image, a ``(B, H, W, 3)`` array, or a list
                of images (sizes may differ).

        Returns:
            a :class:`Prediction` for a single image, else a list of them.
        """
        single = isinstance(images, np.ndarray) and images.ndim == 3
        batch = [images] if single else list(images)  # type: ignore[list-item]
        out: list[Prediction] = []
        for start in range(0, len(batch), self.batch_size):
            chunk = batch[start : start + self.batch_size]
            s, n = self.maps(self.preprocess(chunk))
            out.extend(self._to_image_size(s, [img.shape[:2] for img in chunk], n))
        return out[0] if single else out

    predict = __call__

    def _to_image_size(
        self, score: Tensor, sizes: list[tuple[int, ...]], novelty: Tensor | None = None
    ) -> list[Prediction]:
        calibration = self.calibration
        memory = self.memory
        score = _resize_all(score, sizes)
        nov = _resize_all(novelty, sizes) if novelty is not None else None
        preds = []
        for b, sz in enumerate(sizes):
            s_np = _image_map(score[b], sz).clamp(-1.0, 1.0).cpu().numpy()
            s_np = s_np.astype(np.float32, copy=False)
            cost = calibration.cost(s_np)
            u = None
            if nov is not None and memory is not None:
                n_np = _image_map(nov[b], sz).cpu().numpy().astype(np.float32, copy=False)
                u = combine(n_np, cost, memory.ambiguity_weight)
            preds.append(Prediction(score=s_np, cost=cost, uncertainty=u))
        return preds


def _resize_all(maps: Tensor, sizes: list[tuple[int, ...]]) -> Tensor:
    """``(B, h, w)`` → ``(B, H, W)`` in one call when every image has the same size."""
    same = all(sz == sizes[0] for sz in sizes)
    if same and tuple(maps.shape[-2:]) != tuple(sizes[0]):
        return F.interpolate(
            maps[:, None].float(), size=tuple(sizes[0]), mode="bilinear", align_corners=False
        )[:, 0]
    return maps


def _image_map(m: Tensor, size: tuple[int, ...]) -> Tensor:
    """One ``(h, w)`` map bilinearly resized to ``size`` (unchanged when it fits)."""
    if tuple(m.shape) == tuple(size):
        return m
    return F.interpolate(
        m[None, None].float(), size=tuple(size), mode="bilinear", align_corners=False
    )[0, 0]
