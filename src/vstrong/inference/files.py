"""Write predictions as files: cost as 16-bit PNG and float32 NPY, plus colour overlays."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.inference.predictor import Prediction, Predictor
from vstrong.logs.imageio import read_rgb
from vstrong.utils.atomic import atomic_write_bytes

COST_PNG_SCALE = 65535
"""A 16-bit cost PNG stores ``round(cost * 65535)``; divide by 65535 to read it back."""


def _png(array: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", array)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def cost_overlay(rgb: NDArray[np.uint8], cost: NDArray[np.float32],
                 alpha: float = 0.5) -> NDArray[np.uint8]:
    """``(H, W, 3)`` RGB blended with the cost in the TURBO colour map (blue = low cost,
    red = high); returns RGB uint8."""
    cmap = cv2.applyColorMap(np.round(np.clip(cost, 0, 1) * 255).astype(np.uint8),
                             cv2.COLORMAP_TURBO)[..., ::-1]  # BGR → RGB
    return cv2.addWeighted(rgb, 1.0 - alpha, cmap, alpha, 0.0)


def write_prediction(pred: Prediction, rgb: NDArray[np.uint8], out: Path, stem: str) -> list[Path]:
    """Write ``{stem}_cost.png`` (uint16), ``{stem}_cost.npy`` (float32) and
    ``{stem}_overlay.png`` under ``out``, each atomically; returns the paths."""
    out = Path(out)
    png16 = np.round(np.clip(pred.cost, 0, 1) * COST_PNG_SCALE).astype(np.uint16)
    buf = io.BytesIO()
    np.save(buf, pred.cost.astype(np.float32))
    paths = [out / f"{stem}_cost.png", out / f"{stem}_cost.npy", out / f"{stem}_overlay.png"]
    atomic_write_bytes(paths[0], _png(png16))
    atomic_write_bytes(paths[1], buf.getvalue())
    atomic_write_bytes(paths[2], _png(cost_overlay(rgb, pred.cost)[..., ::-1]))
    return paths


def predict_images(checkpoint: Path, images: list[Path], out: Path,
                   autocast: bool = False) -> list[Path]:
    """Predict cost for image files and write them (see :func:`write_prediction`).

    Output names come from the image file stems; repeated stems get ``-1``, ``-2``...
    suffixes so nothing is overwritten. Returns every written path, in image order.
    """
    predictor = Predictor.from_checkpoint(Path(checkpoint), autocast=autocast)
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
