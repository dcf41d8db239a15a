"""Baselines on the V-STRONG pipeline: Schmid et al. 2022 (reconstruct safe terrain) and
Seo et al. 2023 (PU learning with a normalising flow + SimCLR).

Every method's model follows the V-STRONG model interface (``.encoder``, ``.input_size``,
``forward(x) -> score (B, H, W)`` in [-1, 1], high = traversable), so
``vstrong.inference.Predictor`` runs any of them; :func:`load_checkpoint` loads any
method's run folder. See ``docs/baselines.md``.
"""

from vstrong.baselines.checkpoint import (
    METHODS,
    UnknownMethodError,
    load_checkpoint,
    method_of,
    save_baseline,
)
from vstrong.baselines.config import BaselineConfig, SchmidConfig, SeoConfig
from vstrong.baselines.flow import RealNVP
from vstrong.baselines.losses import nnpu_risk, nt_xent
from vstrong.baselines.schmid import SchmidModel
from vstrong.baselines.seo import SeoModel
from vstrong.baselines.train import train_baseline, train_method

__all__ = [
    "METHODS",
    "BaselineConfig",
    "RealNVP",
    "SchmidConfig",
    "SchmidModel",
    "SeoConfig",
    "SeoModel",
    "UnknownMethodError",
    "load_checkpoint",
    "method_of",
    "nnpu_risk",
    "nt_xent",
    "save_baseline",
    "train_baseline",
    "train_method",
]
