"""Baselines on the V-STRONG pipeline: Schmid et al. 2022 (reconstruct safe terrain) and
Seo et al. 2023 (PU learning with a normalising flow + SimCLR).

Every method's model follows the model protocol of :mod:`vstrong.methods`
(``.encoder``, ``.input_size``, ``forward(x) -> score (B, H, W)`` in [-1, 1], high =
traversable, ``trainable_state_dict()``), so ``vstrong.inference.Predictor`` runs any of
them; the method registry (:mod:`vstrong.methods`) trains, saves and loads them by name.
See ``docs/baselines.md``.
"""

from vstrong.baselines.config import BaselineConfig, SchmidConfig, SeoConfig
from vstrong.baselines.flow import RealNVP
from vstrong.baselines.losses import nnpu_risk, nt_xent
from vstrong.baselines.schmid import SchmidModel
from vstrong.baselines.seo import SeoModel
from vstrong.baselines.train import BaselineTrainer, save_baseline, train_baseline

__all__ = [
    "BaselineConfig",
    "BaselineTrainer",
    "RealNVP",
    "SchmidConfig",
    "SchmidModel",
    "SeoConfig",
    "SeoModel",
    "nnpu_risk",
    "nt_xent",
    "save_baseline",
    "train_baseline",
]
