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

from vstrong.inference.backends import (
    BackendError,
    CompiledEncoder,
    compile_encoder,
    resolve_backend,
)
from vstrong.models.calibration import Calibration, model_calibration
from vstrong.models.preprocess import prepare_images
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
    """

    score: NDArray[np.float32]
    cost: NDArray[np.float32]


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
            :func:`vstrong.inference.backends.compile_encoder`; V-STRONG models on the CPU
            only) or ``"auto"`` (openvino where it can run and is installed, else torch:
            :func:`vstrong.inference.backends.resolve_backend`; ``self.backend`` says
            which). The decoder, ``z``, score and calibration always run in torch, read
            from the model at every call, so a swapped decoder or ``z`` is followed.
        cache_dir: compiled-encoder cache root for ``"openvino"`` (default
            ``$XDG_CACHE_HOME/vstrong/compiled``).
        compiled: an encoder already compiled for this model's encoder, input size and
            decoder levels (another predictor's ``encoder_backend``): reused instead of
            compiling again, so predictors of successive models on one frozen encoder
            (online learning swaps them) share one compiled graph; its backend is used.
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

    @torch.no_grad()
    def scores(self, x: Tensor) -> Tensor:
        """``(B, 3, h, w)`` normalised input → ``(B, h, w)`` float32 score."""
        ctx = (
            torch.autocast(self.device.type, dtype=torch.bfloat16)
            if self.autocast
            else contextlib.nullcontext()
        )
        with ctx:
            s = self._forward(x) if self.encoder_backend is None else self._split_forward(x)
        return s.float()

    def _split_forward(self, x: Tensor) -> Tensor:
        """``TraversabilityModel.forward`` with the encoder replaced by the compiled one:
        decode, then the score of the upsampled unit features (``score_raw``)."""
        assert self.encoder_backend is not None
        feats = self.encoder_backend(x)
        if self.channels_last:
            feats = [f.contiguous(memory_format=torch.channels_last) for f in feats]
        model = self.model
        return model.score_raw(model.decode(feats), tuple(x.shape[-2:]))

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
            s = self.scores(self.preprocess(chunk))
            out.extend(self._to_image_size(s, [img.shape[:2] for img in chunk]))
        return out[0] if single else out

    predict = __call__

    def _to_image_size(self, score: Tensor, sizes: list[tuple[int, ...]]) -> list[Prediction]:
        calibration = self.calibration
        preds = []
        same = all(sz == sizes[0] for sz in sizes)
        if same and tuple(score.shape[-2:]) != sizes[0]:
            score = F.interpolate(
                score[:, None], size=sizes[0], mode="bilinear", align_corners=False
            )[:, 0]
        for b, sz in enumerate(sizes):
            s = score[b]
            if tuple(s.shape) != tuple(sz):
                s = F.interpolate(
                    s[None, None], size=tuple(sz), mode="bilinear", align_corners=False
                )[0, 0]
            s_np = s.clamp(-1.0, 1.0).cpu().numpy().astype(np.float32, copy=False)
            preds.append(Prediction(score=s_np, cost=calibration.cost(s_np)))
        return preds
