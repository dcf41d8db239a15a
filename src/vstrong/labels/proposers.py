"""Mask proposers: promptable segmenters behind one interface, which grow the footprint's
thin trajectory mask into the traversable region it lies in.

A proposer turns an image and prompt points into candidate masks with confidence
scores::

    masks, scores = proposer.propose(image, points, prior=traj_mask)

and :func:`select_mask` keeps the best-scoring proposal whose area is within bounds.

- ``classical`` (default): no weights, offline. SLIC superpixels, each described by its
  mean CIELAB colour and local texture (gradient energy); the superpixels under the
  trajectory mask (or the prompt points) are the seeds, and the region grows over the
  superpixel adjacency graph into neighbours whose features are within a threshold of
  the seed model (a diagonal Mahalanobis distance). One proposal per threshold; its
  score is the mean feature contrast across the proposal's boundary relative to the
  spread inside it (a mask whose boundary follows strong colour / texture edges scores
  high). ``classical_method="grabcut"`` instead runs OpenCV GrabCut initialised from the
  trajectory mask (measured slower and less precise; see docs/labels.md).
- ``sam``: transformers SamModel + SamProcessor from a local folder, multimask output,
  score = predicted IoU. Pass ``image_embeddings`` to reuse an embedding computed once.
- ``none``: proposes nothing (trajectory labels only).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from vstrong.labels.config import ProposerConfig
from vstrong.labels.errors import ProposerWeightsError
from vstrong.labels.ground import GroundContext
from vstrong.utils.paths import WEIGHTS_ENV, weights_dir

BoolArray = NDArray[np.bool_]
Masks = NDArray[np.bool_]
Scores = NDArray[np.float32]


@runtime_checkable
class Proposer(Protocol):
    """A promptable segmenter."""

    name: str

    def propose(
        self,
        image: NDArray[np.uint8],
        points: NDArray[np.floating],
        prior: BoolArray | None = None,
        ground: GroundContext | None = None,
    ) -> tuple[Masks, Scores]:
        """Candidate masks for the region containing ``points``.

        Args:
            image: (H, W, 3) uint8 RGB.
            points: (P, 2) positive prompt points (u, v), P >= 1.
            prior: optional (H, W) bool region known to be inside (the trajectory mask);
                proposers may use it as a stronger prompt.
            ground: optional per-pixel ground geometry of the frame (height above the
                driven ground, below-horizon mask); proposers may bound masks by it.

        Returns:
            masks (K, H, W) bool, scores (K,) float32 (higher is better); K may be 0.
        """
        ...


def _empty(h: int, w: int) -> tuple[Masks, Scores]:
    return np.zeros((0, h, w), dtype=bool), np.zeros(0, dtype=np.float32)


class NoneProposer:
    """Trajectory-only training: never proposes a mask."""

    name = "none"

    def propose(
        self,
        image: NDArray[np.uint8],
        points: NDArray[np.floating],
        prior: BoolArray | None = None,
        ground: GroundContext | None = None,
    ) -> tuple[Masks, Scores]:
        return _empty(*image.shape[:2])


def bound_by_ground(
    masks: Masks, scores: Scores, ground: GroundContext, config: ProposerConfig
) -> tuple[Masks, Scores]:
    """Drop proposals that climb onto what stands up from the ground, and cut every
    proposal at the horizon; for any proposer (SAM masks follow visual edges only).

    Args:
        masks: (K, H, W) proposals at the image resolution of ``ground``.
        scores: (K,) their scores.

    Returns:
        The kept masks (K', H, W), cut to ``ground.below_horizon``, and their scores.
    """
    if masks.shape[0] == 0:
        return masks, scores
    cut = masks & ground.below_horizon[None]
    known = np.isfinite(ground.height)[None] & cut
    high = known & (np.nan_to_num(ground.height, nan=0.0) > config.obstacle_height_m)[None]
    n_known = known.reshape(len(cut), -1).sum(axis=1)
    n_high = high.reshape(len(cut), -1).sum(axis=1)
    keep = n_high <= config.obstacle_fraction * np.maximum(n_known, 1)
    return cut[keep], scores[keep]


def select_mask(
    masks: Masks, scores: Scores, min_area: int, max_area: int
) -> tuple[int | None, str]:
    """Index of the highest-scoring mask with ``min_area <= area <= max_area``.

    Returns:
        (index or None, reason): reason is "" when a mask was chosen, else why not.
    """
    if masks.shape[0] == 0:
        return None, "no_proposal"
    area = masks.reshape(masks.shape[0], -1).sum(axis=1)
    ok = (area >= min_area) & (area <= max_area)
    if not np.any(ok):
        small = bool(np.all(area < min_area))
        return None, "mask_too_small" if small else "mask_area_out_of_range"
    s = np.where(ok, scores.astype(np.float64), -np.inf)
    return int(np.argmax(s)), ""


# ------------------------------------------------------------------------- classical
def superpixel_features(
    image: NDArray[np.uint8], segments: NDArray[np.integer]
) -> NDArray[np.float64]:
    """Per-superpixel features: mean L, a, b and mean gradient energy of L.

    Args:
        image: (H, W, 3) uint8 RGB.
        segments: (H, W) labels 0..S-1.

    Returns:
        (S, 4) features.
    """
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB).astype(np.float64)
    L = lab[..., 0]
    gx = cv2.Sobel(L, cv2.CV_64F, 1, 0, ksize=3)
    gy = cv2.Sobel(L, cv2.CV_64F, 0, 1, ksize=3)
    # Texture: local gradient energy, smoothed so it describes a patch, not an edge.
    tex = cv2.blur(np.sqrt(gx * gx + gy * gy), (7, 7))
    s = segments.ravel()
    n = int(s.max()) + 1
    count = np.maximum(np.bincount(s, minlength=n), 1)
    chans = [lab[..., 0], lab[..., 1], lab[..., 2], tex]
    return np.stack([np.bincount(s, weights=c.ravel(), minlength=n) / count for c in chans], 1)


def superpixel_adjacency(segments: NDArray[np.integer]) -> sparse.csr_matrix:
    """(S, S) symmetric boolean adjacency of 4-connected superpixels."""
    n = int(segments.max()) + 1
    a = np.concatenate([segments[:, :-1].ravel(), segments[:-1, :].ravel()])
    b = np.concatenate([segments[:, 1:].ravel(), segments[1:, :].ravel()])
    diff = a != b
    a, b = a[diff], b[diff]
    m = sparse.coo_matrix((np.ones(a.size, dtype=bool), (a, b)), shape=(n, n)).tocsr()
    return (m + m.T).astype(bool)


def grow_regions(
    features: NDArray[np.float64],
    adjacency: sparse.csr_matrix,
    seeds: BoolArray,
    thresholds: tuple[float, ...],
    seed_weights: NDArray[np.float64] | None = None,
    blocked: BoolArray | None = None,
    joinable: BoolArray | None = None,
    joinable_threshold: float = np.inf,
) -> tuple[BoolArray, NDArray[np.float64]]:
    """Superpixels connected to the seeds through similar superpixels.

    The seed model is the (weighted) mean and standard deviation of the seed features;
    a superpixel is similar when its diagonal Mahalanobis distance (RMS over features)
    is below the threshold. For each threshold, the accepted set is the union of the
    connected components (over the adjacency restricted to similar superpixels) that
    contain a seed; seeds are always accepted.

    Args:
        features: (S, F) superpixel features.
        adjacency: (S, S) adjacency.
        seeds: (S,) bool.
        thresholds: distances, in units of the seed spread.
        seed_weights: (S,) weights of the seeds in the model (e.g. pixel counts).
        blocked: (S,) bool superpixels that are never accepted (nor grown through).
        joinable: (S,) bool superpixels accepted at every threshold when within
            ``joinable_threshold`` of the seed model (known ground).

    Returns:
        regions (len(thresholds), S) bool, distance (S,).
    """
    w = np.ones(features.shape[0]) if seed_weights is None else seed_weights
    ws = w[seeds] / w[seeds].sum()
    mu = (features[seeds] * ws[:, None]).sum(axis=0)
    sd = np.sqrt((((features[seeds] - mu) ** 2) * ws[:, None]).sum(axis=0))
    # Floor the spread: a uniform seed region would otherwise accept nothing new.
    floor = np.array([4.0, 3.0, 3.0, 4.0])[: features.shape[1]]
    sd = np.maximum(sd, floor)
    dist = np.sqrt((((features - mu) / sd) ** 2).mean(axis=1))
    coo = adjacency.tocoo()
    regions = np.zeros((len(thresholds), features.shape[0]), dtype=bool)
    for j, thr in enumerate(thresholds):  # a few thresholds, not per superpixel
        ok = dist <= thr
        if joinable is not None:
            ok |= joinable & (dist <= joinable_threshold)
        if blocked is not None:
            ok &= ~blocked
        ok |= seeds
        keep = ok[coo.row] & ok[coo.col]
        g = sparse.coo_matrix(
            (np.ones(int(keep.sum()), dtype=bool), (coo.row[keep], coo.col[keep])),
            shape=adjacency.shape,
        )
        _, comp = connected_components(g, directed=False)
        seeded = np.unique(comp[seeds])
        regions[j] = ok & np.isin(comp, seeded)
    return regions, dist


def ground_superpixels(
    segments: NDArray[np.integer], ground: GroundContext, config: ProposerConfig
) -> tuple[BoolArray, BoolArray]:
    """Which superpixels stand up from the driven ground and which lie on it.

    Args:
        segments: (h, w) superpixel labels 0..S-1 at the working resolution.
        ground: the frame's ground geometry at any resolution (resized to ``segments``).
        config: obstacle height and fraction.

    Returns:
        blocked (S,): obstacles (more than ``obstacle_fraction`` of the known-depth pixels
        higher than ``obstacle_height_m``) or mostly above the horizon; on_ground (S,):
        enough known depth (a fifth of the pixels) and not blocked.
    """
    h, w = segments.shape
    height = cv2.resize(ground.height, (w, h), interpolation=cv2.INTER_NEAREST)
    below = cv2.resize(
        ground.below_horizon.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST
    ).astype(np.float64)
    s = segments.ravel()
    n = int(s.max()) + 1
    size = np.maximum(np.bincount(s, minlength=n), 1).astype(np.float64)
    known_px = np.isfinite(height).ravel()
    high_px = known_px & (np.nan_to_num(height, nan=0.0).ravel() > config.obstacle_height_m)
    known = np.bincount(s, weights=known_px.astype(np.float64), minlength=n)
    high = np.bincount(s, weights=high_px.astype(np.float64), minlength=n)
    below_frac = np.bincount(s, weights=below.ravel(), minlength=n) / size
    has_depth = known >= 0.2 * size
    obstacle = has_depth & (high > config.obstacle_fraction * np.maximum(known, 1.0))
    blocked = obstacle | (below_frac < 0.5)
    return blocked, has_depth & ~blocked


def boundary_contrast(
    features: NDArray[np.float64], adjacency: sparse.csr_matrix, region: BoolArray
) -> float:
    """Mean feature distance across the region boundary over the mean distance inside.

    Distances are Euclidean on features scaled by their global standard deviation.
    """
    scale = features.std(axis=0) + 1e-6
    f = features / scale
    coo = adjacency.tocoo()
    d = np.linalg.norm(f[coo.row] - f[coo.col], axis=1)
    cross = region[coo.row] != region[coo.col]
    inner = region[coo.row] & region[coo.col]
    if not np.any(cross):
        return 0.0
    inside = float(d[inner].mean()) if np.any(inner) else 1.0
    return float(d[cross].mean() / (inside + 1e-6))


class ClassicalProposer:
    """Superpixel region growing (default) or GrabCut; needs no weights.

    Args:
        config: proposer settings (working size, superpixel count, thresholds, method).
    """

    name = "classical"

    def __init__(self, config: ProposerConfig) -> None:
        self.config = config

    def _working(
        self, image: NDArray[np.uint8], prior: BoolArray | None, points: NDArray[np.floating]
    ) -> tuple[NDArray[np.uint8], BoolArray]:
        h, w = image.shape[:2]
        s = min(1.0, self.config.classical_long_side / max(h, w))
        ws, hs = max(8, round(w * s)), max(8, round(h * s))
        small = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
        seed = np.zeros((hs, ws), dtype=bool)
        if prior is not None and np.any(prior):
            seed = cv2.resize(
                prior.astype(np.uint8), (ws, hs), interpolation=cv2.INTER_NEAREST
            ).astype(bool)
        if not np.any(seed) and len(points):
            p = np.asarray(points, dtype=np.float64)
            c = np.clip(np.floor((p[:, 0] + 0.5) * ws / w), 0, ws - 1).astype(int)
            r = np.clip(np.floor((p[:, 1] + 0.5) * hs / h), 0, hs - 1).astype(int)
            seed[r, c] = True
        return small, seed

    def propose(
        self,
        image: NDArray[np.uint8],
        points: NDArray[np.floating],
        prior: BoolArray | None = None,
        ground: GroundContext | None = None,
    ) -> tuple[Masks, Scores]:
        h, w = image.shape[:2]
        small, seed = self._working(image, prior, points)
        if not np.any(seed):
            return _empty(h, w)
        if self.config.classical_method == "grabcut":
            masks_small, scores = self._grabcut(small, seed)
        else:
            use_ground = ground is not None and self.config.ground_bounded
            masks_small, scores = self._superpixels(small, seed, ground if use_ground else None)
        masks = (
            np.stack(
                [
                    cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(
                        bool
                    )
                    for m in masks_small
                ]
            )
            if len(masks_small)
            else _empty(h, w)[0]
        )
        return masks, scores

    def _superpixels(
        self, small: NDArray[np.uint8], seed: BoolArray, ground: GroundContext | None = None
    ) -> tuple[Masks, Scores]:
        from skimage.segmentation import slic

        seg = slic(
            small,
            n_segments=self.config.classical_segments,
            compactness=10.0,
            start_label=0,
            convert2lab=True,
            enforce_connectivity=True,
        )
        n = int(seg.max()) + 1
        feats = superpixel_features(small, seg)
        adj = superpixel_adjacency(seg)
        size = np.bincount(seg.ravel(), minlength=n).astype(np.float64)
        in_seed = np.bincount(seg.ravel(), weights=seed.ravel().astype(np.float64), minlength=n)
        # A superpixel is a seed when the prior covers most of it (or, for sparse point
        # prompts, when it holds a prompt point).
        frac = in_seed / np.maximum(size, 1)
        seeds = frac >= 0.5 if seed.sum() > 0.02 * seed.size else in_seed > 0
        if not np.any(seeds):
            seeds = in_seed > 0
        blocked = joinable = None
        if ground is not None:
            blocked, on_ground = ground_superpixels(seg, ground, self.config)
            # Seeds stay seeds: the footprint itself is on the ground by construction.
            blocked &= ~seeds
            joinable = on_ground
        regions, _dist = grow_regions(
            feats,
            adj,
            seeds,
            tuple(self.config.classical_thresholds),
            seed_weights=np.maximum(in_seed, 1.0),
            blocked=blocked,
            joinable=joinable,
            joinable_threshold=self.config.ground_colour_threshold,
        )
        masks = regions[:, seg]
        scores = np.array([boundary_contrast(feats, adj, r) for r in regions], dtype=np.float32)
        return masks, scores

    def _grabcut(self, small: NDArray[np.uint8], seed: BoolArray) -> tuple[Masks, Scores]:
        gc = np.full(seed.shape, cv2.GC_PR_BGD, dtype=np.uint8)
        near = cv2.dilate(seed.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
        gc[near] = cv2.GC_PR_FGD
        gc[seed] = cv2.GC_FGD
        bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
        bgr = np.ascontiguousarray(small[..., ::-1])
        cv2.grabCut(bgr, gc, None, bgd, fgd, 3, cv2.GC_INIT_WITH_MASK)
        fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        # Keep the connected parts touching the seeds.
        _, comp = cv2.connectedComponents(fg.astype(np.uint8), connectivity=4)
        keep = np.unique(comp[seed & fg])
        fg = np.isin(comp, keep[keep > 0])
        return fg[None], np.ones(1, dtype=np.float32)


# ------------------------------------------------------------------------------- SAM
SAM_WEIGHT_FILES = (
    "model.safetensors",
    "pytorch_model.bin",
    "model.safetensors.index.json",
    "pytorch_model.bin.index.json",
)
SAM_PROCESSOR_FILES = ("preprocessor_config.json", "processor_config.json")


def _sam_help(folder: Path) -> str:
    return (
        f"put a transformers SAM checkpoint in {folder}: config.json (model_type 'sam'), "
        f"model.safetensors (or pytorch_model.bin) and preprocessor_config.json, e.g. "
        f"`huggingface-cli download facebook/sam-vit-huge --local-dir {folder}` on a "
        f"machine with internet, then pass --sam-weights {folder}"
    )


DEFAULT_SAM_FOLDER = "sam-vit-h"


def default_sam_folder() -> Path:
    """``<weights_dir>/sam-vit-h``: where the sam proposer looks without ``sam_weights``
    (the same folder the ``sam-vit-h`` encoder uses; ``$VSTRONG_WEIGHTS`` moves it)."""
    return weights_dir() / DEFAULT_SAM_FOLDER


def check_sam_folder(folder: str | Path | None) -> Path:
    """Validate a local SAM checkpoint folder; raise ProposerWeightsError saying what to do.

    Checks: the folder exists, has config.json with ``model_type: sam``, a weights file
    and an image-processor config. ``None`` means :func:`default_sam_folder`.
    """
    if folder is None:
        folder = default_sam_folder()
        if not folder.is_dir():
            raise ProposerWeightsError(
                "the sam proposer needs a weights folder: pass ProposerConfig.sam_weights / "
                f"--sam-weights, or put a transformers SAM checkpoint (config.json, "
                f"model.safetensors, preprocessor_config.json) in the default folder "
                f"{folder} (${WEIGHTS_ENV} moves it), e.g. `huggingface-cli download "
                f"facebook/sam-vit-huge --local-dir {folder}` on a machine with internet"
            )
    folder = Path(folder)
    if not folder.is_dir():
        raise ProposerWeightsError(
            f"SAM weights folder {folder} does not exist; " + _sam_help(folder)
        )
    cfg = folder / "config.json"
    if not cfg.is_file():
        raise ProposerWeightsError(
            f"{folder} has no config.json, so it is not a "
            "transformers checkpoint; " + _sam_help(folder)
        )
    try:
        model_type = json.loads(cfg.read_text(encoding="utf-8")).get("model_type")
    except (json.JSONDecodeError, AttributeError) as e:
        raise ProposerWeightsError(f"{cfg} is not valid JSON ({e}); " + _sam_help(folder)) from e
    if model_type != "sam":
        raise ProposerWeightsError(
            f"{folder} holds a {model_type!r} model, not SAM (config.json model_type must "
            "be 'sam'); " + _sam_help(folder)
        )
    if not any((folder / f).is_file() for f in SAM_WEIGHT_FILES):
        raise ProposerWeightsError(
            f"{folder} has a SAM config.json but no weights "
            f"({' / '.join(SAM_WEIGHT_FILES[:2])}); " + _sam_help(folder)
        )
    if not any((folder / f).is_file() for f in SAM_PROCESSOR_FILES):
        raise ProposerWeightsError(
            f"{folder} has no preprocessor_config.json (the SAM image "
            "processor settings); " + _sam_help(folder)
        )
    return folder


class SamProposer:
    """Segment Anything (transformers) from a local folder, multimask output.

    Args:
        config: ``sam_weights`` folder, device and prompt count.
    """

    name = "sam"

    def __init__(self, config: ProposerConfig) -> None:
        folder = check_sam_folder(config.sam_weights)
        try:
            import torch
            from transformers import SamModel, SamProcessor
        except ImportError as e:
            raise ProposerWeightsError(
                "the sam proposer needs transformers: pip install 'vstrong[hf]'"
            ) from e
        self.config = config
        self._torch = torch
        self.processor = SamProcessor.from_pretrained(str(folder))
        self.model = SamModel.from_pretrained(str(folder)).to(config.sam_device).eval()

    def _inputs(self, image: NDArray[np.uint8], points: NDArray[np.floating]) -> Any:
        pts = np.asarray(points, dtype=np.float64)
        return self.processor(
            images=image,
            input_points=[[pts.tolist()]],
            input_labels=[[[1] * len(pts)]],
            return_tensors="pt",
        ).to(self.config.sam_device)

    def embed(self, image: NDArray[np.uint8]) -> Any:
        """(1, C, h, w) image embedding, reusable across prompts of the same image."""
        inputs = self.processor(images=image, return_tensors="pt").to(self.config.sam_device)
        with self._torch.no_grad():
            return self.model.get_image_embeddings(inputs["pixel_values"])

    def propose(
        self,
        image: NDArray[np.uint8],
        points: NDArray[np.floating],
        prior: BoolArray | None = None,
        ground: GroundContext | None = None,
        image_embeddings: Any = None,
    ) -> tuple[Masks, Scores]:
        """As :meth:`Proposer.propose`; ``image_embeddings`` from :meth:`embed` (or from
        the training model's SAM encoder) skips the image encoder."""
        h, w = image.shape[:2]
        if len(points) == 0:
            return _empty(h, w)
        inputs = self._inputs(image, points)
        with self._torch.no_grad():
            if image_embeddings is None:
                image_embeddings = self.model.get_image_embeddings(inputs["pixel_values"])
            out = self.model(
                image_embeddings=image_embeddings,
                input_points=inputs["input_points"],
                input_labels=inputs["input_labels"],
                multimask_output=True,
            )
        masks = self.processor.image_processor.post_process_masks(
            out.pred_masks.cpu(),
            inputs["original_sizes"].cpu(),
            inputs["reshaped_input_sizes"].cpu(),
        )[0][0]
        scores = out.iou_scores[0, 0].float().cpu().numpy()
        return masks.numpy().astype(bool), scores.astype(np.float32)


def available_proposers() -> list[tuple[str, bool, str]]:
    """``(name, available, reason if not)`` for each proposer, without loading weights."""
    import importlib.util

    rows: list[tuple[str, bool, str]] = [("classical", True, ""), ("none", True, "")]
    if importlib.util.find_spec("transformers") is None:
        rows.append(("sam", False, "needs transformers: pip install 'vstrong[hf]'"))
    else:
        try:
            check_sam_folder(None)
            rows.append(("sam", True, ""))
        except ProposerWeightsError:
            rows.append(
                (
                    "sam",
                    False,
                    f"no SAM weights in {default_sam_folder()} "
                    "(or pass --sam-weights; see docs/labels.md)",
                )
            )
    return rows


def create_proposer(config: ProposerConfig) -> Proposer:
    """The proposer named by ``config.name`` (classical, sam or none)."""
    if config.name == "classical":
        return ClassicalProposer(config)
    if config.name == "sam":
        return SamProposer(config)
    if config.name == "none":
        return NoneProposer()
    raise ValueError(f"unknown proposer {config.name!r}; choose classical, sam or none")
