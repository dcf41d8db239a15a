"""``vstrong predict`` and ``vstrong export``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import tyro


def predict(
    checkpoint: Path,
    images: Annotated[list[Path], tyro.conf.arg(help="image files (PNG / JPEG)")],
    out: Path,
    autocast: bool = False,
    backend: Literal["auto", "torch", "openvino"] = "auto",
) -> int:
    """Predict traversability cost for image files.

    For each image writes <stem>_cost.png (16-bit, cost x 65534; 65535 = unknown),
    <stem>_cost.npy (float32 cost in [0, 1], NaN = unknown) and <stem>_overlay.png (cost in
    colour over the image, unknown in grey) into --out. A model trained with its feature
    memory (the default) also writes <stem>_uncertainty.npy (float32 in [0, 1], 1 =
    unfamiliar or doubtful) and <stem>_uncertainty.png (dark = familiar, bright =
    unfamiliar); the baselines and older checkpoints have none. A checkpoint with NaN
    weights or an untrained z is refused.

    Args:
        checkpoint: run folder of the trained model.
        images: image files (PNG / JPEG).
        out: output folder.
        autocast: bf16 autocast (faster on CPUs with AVX-512 / AMX and on GPUs).
        backend: who runs the frozen encoder: auto (openvino for a V-STRONG model on the
            CPU when it is installed, else torch; VSTRONG_ENCODER_BACKEND pins it), torch,
            or openvino (compiled once for this CPU and cached; pip install
            'vstrong[openvino]'). The first openvino run converts the encoder and says how
            long it took.
    """
    from vstrong.utils.errors import ConfigError

    if not images:
        # tyro accepts a bare --images; writing nothing and exiting 0 would look like success
        raise ConfigError("--images needs at least one image file (PNG / JPEG)")
    from vstrong.inference import predict_images
    from vstrong.inference.files import compiled_line

    def compiled(enc: Any) -> None:
        print(compiled_line(enc))

    written = predict_images(
        checkpoint, images, out, autocast=autocast, backend=backend, on_compiled=compiled
    )
    print(f"wrote {len(written)} files for {len(images)} images into {out}")
    return 0


def export(checkpoint: Path, onnx: Path, opset: int = 17) -> int:
    """Export encoder + decoder + traversability vector as one ONNX graph (image -> cost).

    Input: a normalised (1, 3, H, W) float32 image at the model input size (mean / std of
    the encoder, see docs/model.md); output: (1, H, W) cost in [0, 1]. A checkpoint with
    NaN / infinite weights or an untrained (zero) z is refused.

    Args:
        checkpoint: run folder of the trained model.
        onnx: the .onnx file to write.
        opset: ONNX opset version.
    """
    from vstrong.inference import export_onnx
    from vstrong.methods import load_checkpoint

    export_onnx(load_checkpoint(checkpoint), onnx, opset=opset)
    print(f"wrote {onnx}")
    return 0
