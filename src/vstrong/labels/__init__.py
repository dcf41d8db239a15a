"""Self-supervision labels: footprint projection with occlusion
handling, promptable mask proposals, point sampling, and their cache.

Typical use::

    from vstrong.labels import LabelConfig, ensure_labels
    labels = ensure_labels(log, LabelConfig())          # cached under <log>/cache/labels
    for fl in labels:                                     # FrameLabels of labelled frames
        fl.traj_pos, fl.traj_neg, fl.mask_pos, fl.mask_neg
    labels.skipped                                        # {frame: SkipInfo(reason, detail)}

See docs/labels.md for every rule and default.
"""

from vstrong.labels.cache import (
    LabelSet,
    LazyLabels,
    SkipInfo,
    cache_folder,
    check_cache_root,
    data_key,
    ensure_labels,
    load_config,
)
from vstrong.labels.config import FootprintConfig, LabelConfig, ProposerConfig, SamplingConfig
from vstrong.labels.errors import (
    CacheDirError,
    DepthShapeError,
    FrameIndexError,
    HorizonError,
    LabelError,
    ProposerWeightsError,
    SkipFrame,
)
from vstrong.labels.footprint import (
    BEHIND,
    OCCLUDED,
    OUTSIDE,
    VISIBLE,
    Footprint,
    Traces,
    fill_trace_segments,
    footprint_labels,
    horizon_poses,
    occlusion_test,
    past_poses,
    project_traces,
    rasterize_triangles,
    segment_validity,
)
from vstrong.labels.frame import (
    FrameFootprints,
    FrameLabels,
    allowed_pixels,
    compute_frame_labels,
    frame_footprints,
)
from vstrong.labels.geometric import (
    GROUND,
    IGNORED,
    OBSTACLE,
    GeometricTruth,
    GeometricTruthConfig,
    GroundSurface,
    TruthAgreement,
    frame_geometric_truth,
    geometric_truth,
    local_ground_surface,
    slope_envelope,
    truth_agreement,
)
from vstrong.labels.overlay import overlay_panels, write_overlays
from vstrong.labels.proposers import (
    ClassicalProposer,
    NoneProposer,
    Proposer,
    SamProposer,
    available_proposers,
    check_sam_folder,
    create_proposer,
    select_mask,
)
from vstrong.labels.quality import label_quality
from vstrong.labels.rig import (
    EgoFootprintCheck,
    camera_label_stats,
    ego_footprint_check,
    ego_mask_warning,
)
from vstrong.labels.sampling import frame_rng, sample_inside_outside, sample_pixels

__all__ = [
    "BEHIND",
    "GROUND",
    "IGNORED",
    "OBSTACLE",
    "OCCLUDED",
    "OUTSIDE",
    "VISIBLE",
    "CacheDirError",
    "ClassicalProposer",
    "DepthShapeError",
    "EgoFootprintCheck",
    "Footprint",
    "FootprintConfig",
    "FrameFootprints",
    "FrameIndexError",
    "FrameLabels",
    "GeometricTruth",
    "GeometricTruthConfig",
    "GroundSurface",
    "HorizonError",
    "LabelConfig",
    "LabelError",
    "LabelSet",
    "LazyLabels",
    "NoneProposer",
    "Proposer",
    "ProposerConfig",
    "ProposerWeightsError",
    "SamProposer",
    "SamplingConfig",
    "SkipFrame",
    "SkipInfo",
    "Traces",
    "TruthAgreement",
    "allowed_pixels",
    "available_proposers",
    "cache_folder",
    "camera_label_stats",
    "check_cache_root",
    "check_sam_folder",
    "compute_frame_labels",
    "create_proposer",
    "data_key",
    "ego_footprint_check",
    "ego_mask_warning",
    "ensure_labels",
    "fill_trace_segments",
    "footprint_labels",
    "frame_footprints",
    "frame_geometric_truth",
    "frame_rng",
    "geometric_truth",
    "horizon_poses",
    "label_quality",
    "load_config",
    "local_ground_surface",
    "occlusion_test",
    "overlay_panels",
    "past_poses",
    "project_traces",
    "rasterize_triangles",
    "sample_inside_outside",
    "sample_pixels",
    "segment_validity",
    "select_mask",
    "slope_envelope",
    "truth_agreement",
    "write_overlays",
]
