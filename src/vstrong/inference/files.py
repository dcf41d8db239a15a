"""Write predictions as files: cost as 16-bit PNG and float32 NPY, plus colour overlays.

Unknown cost (NaN: a pixel the model cannot score) is never written as a real cost, and
never as 0, the cheapest one:

- ``<stem>_cost.png`` (uint16): a known cost c in [0, 1] is ``round(c * 65534)``
  (:data:`COST_PNG_SCALE`), so real costs lie in 0..65534; **65535**
  (:data:`COST_PNG_UNKNOWN`) means unknown. :func:`cost_from_png16` reads it back.
- ``<stem>_cost.npy`` (float32): the cost as computed, NaN stays NaN.
- ``<stem>_overlay.png``: unknown pixels are drawn in neutral grey (a colour the TURBO
  map never produces), not in a cost colour.

A model with a feature memory also gets its uncertainty (``Prediction.uncertainty``):

- ``<stem>_uncertainty.npy`` (float32, H x W, in [0, 1], 1 = unfamiliar; NaN unknown);
- ``<stem>_uncertainty.png``: the uncertainty in the MAGMA colour map (black = familiar,
  light yellow = unfamiliar) over the image in grey, unknown pixels grey.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.inference.predictor import Prediction, Predictor
from vstrong.logs.imageio import read_rgb
from vstrong.utils.atomic import atomic_write_bytes

COST_PNG_SCALE = 65534
"""A 16-bit cost PNG stores a known cost as ``round(cost * 65534)``; divide by 65534 to
read it back. One below the uint16 maximum, which is reserved for unknown."""
COST_PNG_UNKNOWN = 65535
"""The 16-bit cost PNG value of an unknown (NaN) cost."""
UNKNOWN_RGB = (128, 128, 128)
"""Overlay colour of unknown (NaN) cost pixels."""


def cost_to_png16(cost: NDArray[np.floating]) -> NDArray[np.uint16]:
    """Cost in [0, 1] (NaN unknown) to 16-bit PNG values: 0..65534, 65535 unknown."""
    c = np.asarray(cost, dtype=np.float64)
    unknown = np.isnan(c)
    # nan_to_num before the cast: NaN cast to an integer is undefined (0 on x86), which
    # would mark unknown ground as the cheapest.
    out = np.round(np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0) * COST_PNG_SCALE)
    out = out.astype(np.uint16)
    out[unknown] = COST_PNG_UNKNOWN
    return out


def cost_from_png16(values: NDArray[np.integer]) -> NDArray[np.float32]:
    """16-bit cost PNG values back to float32 cost, 65535 (unknown) as NaN."""
    v = np.asarray(values)
    cost = v.astype(np.float32) / COST_PNG_SCALE
    cost[v == COST_PNG_UNKNOWN] = np.nan
    return cost


def _png(array: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", array)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def cost_overlay(
    rgb: NDArray[np.uint8], cost: NDArray[np.float32], alpha: float = 0.5
) -> NDArray[np.uint8]:
    """``(H, W, 3)`` RGB blended with the cost in the TURBO colour map (blue = low cost,
    red = high), unknown (NaN) cost in grey (:data:`UNKNOWN_RGB`); returns RGB uint8."""
    c = np.asarray(cost, dtype=np.float32)
    unknown = np.isnan(c)
    u8 = np.round(np.clip(np.nan_to_num(c, nan=0.0), 0, 1) * 255).astype(np.uint8)
    cmap = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)[..., ::-1].copy()  # BGR → RGB
    cmap[unknown] = UNKNOWN_RGB
    return cv2.addWeighted(rgb, 1.0 - alpha, cmap, alpha, 0.0)


def uncertainty_overlay(
    rgb: NDArray[np.uint8], uncertainty: NDArray[np.float32], alpha: float = 0.6
) -> NDArray[np.uint8]:
    """``(H, W, 3)`` RGB: the image in grey blended with the uncertainty in the MAGMA map
    (black = familiar, light yellow = unfamiliar), unknown (NaN) in grey; RGB uint8."""
    u = np.asarray(uncertainty, dtype=np.float32)
    unknown = np.isnan(u)
    u8 = np.round(np.clip(np.nan_to_num(u, nan=0.0), 0, 1) * 255).astype(np.uint8)
    cmap = cv2.applyColorMap(u8, cv2.COLORMAP_MAGMA)[..., ::-1].copy()  # BGR → RGB
    cmap[unknown] = UNKNOWN_RGB
    grey = cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    return cv2.addWeighted(grey, 1.0 - alpha, cmap, alpha, 0.0)


def _npy(array: NDArray[np.float32]) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array, dtype=np.float32))
    return buf.getvalue()


def write_prediction(pred: Prediction, rgb: NDArray[np.uint8], out: Path, stem: str) -> list[Path]:
    """Write ``{stem}_cost.png`` (uint16, 65535 unknown), ``{stem}_cost.npy`` (float32,
    NaN unknown) and ``{stem}_overlay.png`` under ``out``, and with an uncertainty
    ``{stem}_uncertainty.npy`` and ``{stem}_uncertainty.png``, each atomically; returns
    the paths (see the module doc for the encoding)."""
    out = Path(out)
    files = {
        f"{stem}_cost.png": _png(cost_to_png16(pred.cost)),
        f"{stem}_cost.npy": _npy(pred.cost),
        f"{stem}_overlay.png": _png(cost_overlay(rgb, pred.cost)[..., ::-1]),
    }
    if pred.uncertainty is not None:
        files[f"{stem}_uncertainty.npy"] = _npy(pred.uncertainty)
        files[f"{stem}_uncertainty.png"] = _png(
            uncertainty_overlay(rgb, pred.uncertainty)[..., ::-1]
        )
    for name, data in files.items():
        atomic_write_bytes(out / name, data)
    return [out / name for name in files]


def compiled_line(encoder: Any) -> str:
    """One line saying what a compiled encoder's first use cost (``Predictor.encoder_backend``,
    a :class:`vstrong.models.backends.CompiledEncoder`): converted, or read from the
    cache, and compiled in how many seconds. Every command that compiles one prints it."""
    what = "read from the cache" if encoder.from_cache else "converted (first use)"
    return f"{encoder.backend} encoder {what} and compiled in {encoder.compile_seconds:.1f} s"


def predict_images(
    checkpoint: Path,
    images: list[Path],
    out: Path,
    autocast: bool = False,
    backend: str = "auto",
    on_compiled: Callable[[Any], object] | None = None,
) -> list[Path]:
    """Predict cost for image files and write them (see :func:`write_prediction`).

    Output names come from the image file stems; repeated stems get ``-1``, ``-2``...
    suffixes so nothing is overwritten. Returns every written path, in image order.
    ``backend`` runs the frozen encoder (``vstrong.models.backends``); with a compiled
    one, ``on_compiled`` is called once with ``Predictor.encoder_backend`` (what its first
    use cost).
    """
    predictor = Predictor.from_checkpoint(Path(checkpoint), autocast=autocast, backend=backend)
    if on_compiled is not None and predictor.encoder_backend is not None:
        on_compiled(predictor.encoder_backend)
    written: list[Path] = []
    seen: dict[str, int] = {}
    for path in images:
        rgb = read_rgb(Path(path))
        stem = Path(path).stem
        n = seen.get(stem, 0)
        seen[stem] = n + 1
        pred = predictor(rgb)
        assert isinstance(pred, Prediction)
        written += write_prediction(pred, rgb, out, stem if n == 0 else f"{stem}-{n}")
    return written
