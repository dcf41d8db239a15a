"""Configuration of the self-supervision labels, with the paper's defaults.

Every field is a plain Python value so that :meth:`LabelConfig.to_dict` is
YAML-serialisable; :meth:`LabelConfig.cache_key` hashes exactly the fields that change
the labels, so cached labels are reused only when they would come out the same.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from typing import Any, Literal

from vstrong.utils.config import from_plain, to_plain
from vstrong.utils.errors import UserError

HorizonUnit = Literal["samples", "metres", "seconds"]
UnknownDepthRule = Literal["visible", "occluded"]
ProposerName = Literal["classical", "sam", "none"]
ClassicalMethod = Literal["superpixels", "grabcut"]

# Bump when the label algorithm changes in a way the config does not capture, so old
# caches are not reused.
LABELS_ALGORITHM_VERSION = 4


@dataclass(frozen=True)
class FootprintConfig:
    """Footprint projection and occlusion filtering: the pixels the vehicle's future wheel
    contacts cover, keeping only those the camera sees (not hidden behind nearer depth)."""

    horizon: float = 300
    """Length of the future trajectory that is projected, in ``horizon_unit``."""
    horizon_unit: HorizonUnit = "samples"
    """samples: the next ``horizon`` pose-table samples after the frame time (the paper's
    T = 300); metres: path length travelled; seconds: time after the frame."""
    max_pose_gap_s: float = 1.0
    """The horizon stops at the first pose-table gap longer than this (a pose dropout):
    the trace is not interpolated across missing poses. A gap around the frame time
    itself makes the frame fail with HorizonError."""
    min_depth_m: float = 0.3
    """Trace points closer than this to the camera plane (z) count as behind the camera."""
    occlusion_abs_tol_m: float = 0.2
    """Absolute part of the occlusion tolerance: keep p where p_z <= D(p) + tol."""
    occlusion_rel_tol: float = 0.03
    """Relative part: tol = max(abs_tol, rel_tol * D(p)), for depth noise growing with range."""
    unknown_depth: UnknownDepthRule = "visible"
    """Rule for trace points whose pixel has unknown depth (NaN / <= 0): "visible" keeps
    them (unknown depth is treated as unoccluded, right for sparse LiDAR depth), "occluded"
    drops them."""
    longitudinal_offset_m: float = 0.0
    """x offset (vehicle frame) of the wheel contact points from the vehicle origin."""
    past_horizon_s: float = 0.0
    """Also project the wheel track driven in this many seconds before the frame time
    (0: none, the paper). The ground just driven over is drivable and the cameras that
    look back see it; a frame near the start of its log gets the shorter track the pose
    table has. Off until measured on more rigs (docs/labels.md "Rigs")."""

    def validate(self, prefix: str = "--config.labels") -> None:
        """Refuse what labels nothing or nonsense (a horizon or pose gap <= 0, a negative
        depth limit or tolerance) before any work, naming the flag: ``prefix`` is the flag
        of the :class:`LabelConfig` holding this (``--config.labels`` in ``vstrong
        train``).

        Raises:
            ConfigError: one line, the flag, the value and the config key.
        """
        from vstrong.utils.errors import ConfigError

        rules = [("horizon", True), ("max_pose_gap_s", True)]
        rules += [
            (k, False)
            for k in ("min_depth_m", "occlusion_abs_tol_m", "occlusion_rel_tol", "past_horizon_s")
        ]
        for key, positive in rules:
            v = getattr(self, key)
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            if not (ok and (v > 0 if positive else v >= 0)):
                flag = f"{prefix}.footprint.{key.replace('_', '-')}"
                what = "a positive finite number" if positive else "a finite number >= 0"
                config_key = f"{prefix.removeprefix('--config.')}.footprint.{key}"
                raise ConfigError(f"{flag} must be {what}, got {v!r} (config key {config_key})")


@dataclass(frozen=True)
class ProposerConfig:
    """Mask proposals: regions grown from the trajectory pixels that look like the driven
    ground, which extend the positives beyond the footprint itself."""

    name: ProposerName = "classical"
    """classical: superpixel region growing, offline, no weights (default); sam: Segment
    Anything from a local folder; none: trajectory labels only."""
    sam_weights: str | None = None
    """Folder holding a transformers SAM checkpoint (config.json, model weights and
    preprocessor_config.json), e.g. a downloaded facebook/sam-vit-huge; None means
    <weights dir>/sam-vit-h ($VSTRONG_WEIGHTS, default ~/.cache/vstrong/weights)."""
    sam_device: str = "cpu"
    """torch device for SAM."""
    num_prompt_points: int = 8
    """How many trajectory positives prompt the segmenter."""
    min_area_fraction: float = 0.01
    """A proposal must cover at least this fraction of the image to be kept."""
    max_area_fraction: float = 0.9
    """Proposals covering more of the image than this are rejected (they are 'everything')."""
    classical_method: ClassicalMethod = "superpixels"
    """superpixels: SLIC superpixels grown from the seeds by colour / texture similarity;
    grabcut: OpenCV GrabCut initialised from the trajectory mask (see docs/labels.md for
    the measured comparison)."""
    classical_long_side: int = 320
    """The classical proposer works on the image resized so that its longer side has this
    many pixels (never enlarged): its cost does not grow with the camera resolution."""
    classical_segments: int = 600
    """Number of SLIC superpixels (at the working resolution)."""
    classical_thresholds: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0)
    """Region-growing thresholds, in units of the seed region's own feature spread; one
    proposal per threshold."""
    ground_bounded: bool = True
    """Bound proposals by the driven ground where the frame has depth: a superpixel that
    stands up from the plane of the future wheel positions (see ``obstacle_height_m``) or
    lies above the horizon is never part of a proposal, and superpixels that lie on the
    ground join it even when their colour differs from the trail's (grass beside a muddy
    track); appearance alone decides only where depth is unknown. Measured on a real
    RELLIS-3D frame: proposal precision 0.38 -> 0.93 (docs/real-images.md)."""
    obstacle_height_m: float = 0.2
    """A pixel whose 3-D point lies more than this above the driven-ground plane stands
    up from the ground (bush, trunk, person, rock)."""
    obstacle_fraction: float = 0.2
    """A superpixel is an obstacle when more than this fraction of its known-depth pixels
    stand up from the ground."""
    ground_colour_threshold: float = 5.0
    """Ground superpixels (known depth, not obstacles) join a proposal only within this
    colour / texture distance of the seed model (seed spread units): flat ground that
    looks nothing like the trail (open water) stays out."""


class SamplingConfigError(UserError):
    """A sampling setting is out of range."""


@dataclass(frozen=True)
class SamplingConfig:
    """Point samples for the contrastive loss: positives and negatives drawn from the
    trajectory mask and from the selected mask proposal."""

    traj_positives: int = 256
    """Positives inside the trajectory mask."""
    traj_negatives: int = 1024
    """Negatives outside the trajectory mask."""
    mask_positives: int = 512
    """Positives inside the selected mask proposal."""
    mask_negatives: int = 1024
    """Negatives outside the selected mask proposal (and outside the trajectory mask)."""
    traj_negatives_outside_mask: float = 0.8
    """On frames with an accepted mask, the share of the trajectory negatives drawn outside
    the mask too (the rest anywhere outside the footprint, as in the paper; 0 = the paper).
    The mask says its region looks like the driven ground, and with w = 0.05 the trajectory
    term pushes whatever negatives fall in it away from the trajectory. Measured
    (docs/real-images.md), three training seeds: the demo recipe's synthetic model scored
    on a real RELLIS-3D frame 0.785 at 0 and 0.829 at 0.8; V-STRONG trained on that frame
    (5 seeds) 0.960 at 0 and 0.961 at 0.8. All of them outside (1) drives the cost of
    off-trail ground to the planner's lethal threshold on the synthetic worlds."""

    def __post_init__(self) -> None:
        share = self.traj_negatives_outside_mask
        if isinstance(share, bool) or not 0.0 <= share <= 1.0:
            # Not a ValueError: tyro would turn that into a usage box instead of one line.
            raise SamplingConfigError(
                "labels.sampling.traj_negatives_outside_mask must be a share in [0, 1], "
                f"got {share!r}"
            )

    min_positive_pixels: int = 64
    """A frame whose trajectory mask has fewer usable pixels is skipped (and counted)."""
    exclude_unknown_depth: bool = True
    """Never sample on pixels of unknown depth (set False for sparse-depth logs)."""
    seed: int = 0
    """Samples of frame i come from default_rng([seed, i]): reproducible in any order."""


@dataclass(frozen=True)
class LabelConfig:
    """Everything that determines a frame's self-supervision labels."""

    footprint: FootprintConfig = field(default_factory=FootprintConfig)
    proposer: ProposerConfig = field(default_factory=ProposerConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (lists for tuples), safe for YAML / JSON
        (``vstrong.utils.config.to_plain``)."""
        return to_plain(self)

    @staticmethod
    def from_dict(
        doc: dict[str, Any], source: str | os.PathLike[str] | None = None, key: str = ""
    ) -> LabelConfig:
        """Inverse of :meth:`to_dict`, strict (``vstrong.utils.config.from_plain``):
        unknown keys and wrongly typed values raise ``ConfigError`` naming ``source``
        and the dotted key."""
        return from_plain(LabelConfig, doc, source=source, key=key)

    def cache_key(self) -> str:
        """Stable 12-hex-digit hash of the fields that change the labels.

        The SAM device does not change results meaningfully and is left out; the SAM
        weights folder is included by its path here, and by its content in the cache
        folder's data key (``vstrong.labels.cache.cache_folder``), which also covers the
        log the labels come from.
        """
        # Canonical types first: horizon 300 (the default, an int) and 300.0 (a flag, or
        # the value read back from YAML) are the same config and must give one key.
        doc = LabelConfig.from_dict(self.to_dict()).to_dict()
        doc["proposer"].pop("sam_device", None)
        if doc["footprint"]["past_horizon_s"] == 0:
            # Without a past track the labels are those of before the option existed:
            # the caches written then stay valid.
            doc["footprint"].pop("past_horizon_s")
        if doc["proposer"]["name"] != "sam":
            doc["proposer"]["sam_weights"] = None
        doc["version"] = LABELS_ALGORITHM_VERSION
        blob = json.dumps(doc, sort_keys=True, separators=(",", ":"))
        name = doc["proposer"]["name"]
        return f"{name}-{hashlib.sha256(blob.encode()).hexdigest()[:12]}"
