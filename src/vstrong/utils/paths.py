"""Where vstrong looks for pretrained weights that do not ship inside a package."""

from __future__ import annotations

import os
from pathlib import Path

WEIGHTS_ENV = "VSTRONG_WEIGHTS"


def weights_dir() -> Path:
    """The weights folder: ``$VSTRONG_WEIGHTS`` if set, else ``~/.cache/vstrong/weights``.

    Hugging Face models are looked up as sub-folders named after the model
    (``sam-vit-h/``, ``dinov2-small/`` ...), each a ``save_pretrained`` folder as
    downloaded from the hub (config.json + weights).
    """
    env = os.environ.get(WEIGHTS_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "vstrong" / "weights"
