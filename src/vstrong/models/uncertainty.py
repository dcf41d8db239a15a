"""Per-pixel uncertainty: how unfamiliar a pixel's frozen-encoder features are.

A self-supervised model only knows the terrain its drives showed it; the cost it gives a
kind of thing it never saw is arbitrary. The uncertainty says so. It is built from the
frozen encoder's features, not the decoder's: the decoder is trained to pull everything
toward "like the trajectory" or "unlike it", so an orange boulder in a green forest lands
near the known obstacles in decoder space (novel-object AUROC 0.57 there against 0.87 in
encoder space, docs/model.md), while the ImageNet-trained encoder still describes it as
something it has not met on this drive.

**Novelty.** Each pixel's encoder feature (every level the decoder reads, upsampled to the
finest stride, each channel standardised and each level weighted by ``1/sqrt(channels)``
so the 320 coarse channels do not drown the 40 fine ones) is projected by PCA to ``dim``
dimensions. The memory holds ``size`` of the training drive's projected features, chosen
by greedy k-center so rare terrain is kept as well as common. A pixel's novelty distance
``d`` is the Euclidean distance to its nearest memory entry. The standardisation and the
PCA fold into one linear map per level (``weights[l]``, applied at the level's own
resolution before upsampling, which commutes with it), so inference never forms the
472-channel map.

**Scale.** ``d50`` and ``d99``, the median and the 99th percentile of ``d`` over frames the
memory was not built from, turn ``d`` into ``novelty = 1 - 2^(-(d / d99)^k)``: 0.05 at the
typical distance of the training terrain (``k`` is set by that), 0.5 at its 99th
percentile (so by construction about 1 % of familiar pixels reach 0.5), toward 1 far
beyond (:func:`novelty_of`).

**Uncertainty.** ``1 - (1 - novelty) (1 - ambiguity_weight * (1 - |2 cost - 1|))``: a
pixel is uncertain when it is unfamiliar or when its calibrated cost sits near 0.5 (the
model's own doubt, which is where its errors are). See :func:`combine`.

Shapes: feature levels are ``(B, C_l, h_l, w_l)``, finest first; the novelty map is
``(B, h_0, w_0)`` at the finest stride.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from numpy.typing import NDArray
from torch import Tensor, nn

from vstrong.utils.errors import ConfigError

MAX_MEMORY = 16384
"""The largest memory a checkpoint may hold (entries): the nearest-neighbour search is
``size x dim`` multiply-adds per feature cell, inside the per-frame time budget."""


MEMORY_VERSION = 2
"""How the memory is fitted; part of the cached training stages' keys, so a changed fit
retrains them (2: the scale never comes from cells the memory holds)."""


class UncertaintyError(ValueError):
    """A memory that cannot be used (NaN, wrong shapes, over the size cap)."""


@dataclass
class UncertaintyConfig:
    """How the memory of familiar features is built (at training time)."""

    enabled: bool = True
    """Fit a memory when training (a model without one reports no uncertainty)."""
    size: int = 2048
    """Memory entries (k-center picks from ``candidates``); at most :data:`MAX_MEMORY`.
    The search costs ``size x dim`` multiply-adds per cell: 2048 x 32 keeps it inside
    15 % of a frame; 4096 x 32 found novel objects a little better (AUROC 0.919 against
    0.915 within 20 m) at twice the time (docs/model.md)."""
    dim: int = 32
    """PCA dimensions of the projected features (16 lost 0.05 AUROC in a first study, 64
    gained 0.004 at twice the time)."""
    frames: int = 60
    """Training frames the memory is built from (spread over the drive)."""
    candidates: int = 20000
    """Projected features the k-center search picks from (drawn uniformly)."""
    ambiguity_weight: float = 0.25
    """How much the cost's own doubt ``1 - |2 cost - 1|`` adds to the uncertainty (0:
    novelty alone). Novelty alone ranks the cost's errors at AUROC 0.74-0.77; a quarter
    of the doubt lifts that to 0.87 while novel objects stay at 0.915 within 20 m (half:
    0.88-0.89 and 0.904, docs/model.md)."""

    def validate(self, flag: str = "--config.uncertainty", key: str = "uncertainty") -> None:
        """Raise :class:`ConfigError` naming the flag (``{flag}.size``) and the config key
        (``{key}.size``) for a value out of range."""

        def is_int(v: object) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v: object) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool)

        checks = {
            "size": is_int(self.size) and 1 <= self.size <= MAX_MEMORY,
            "dim": is_int(self.dim) and self.dim >= 1,
            "frames": is_int(self.frames) and self.frames >= 1,
            "candidates": is_int(self.candidates)
            and is_int(self.size)
            and self.candidates >= self.size,
            "ambiguity_weight": is_num(self.ambiguity_weight)
            and 0.0 <= self.ambiguity_weight <= 1.0,
        }
        limits = {
            "size": f"an integer in [1, {MAX_MEMORY}]",
            "dim": "an integer >= 1",
            "frames": "an integer >= 1",
            "candidates": f"an integer >= size ({self.size})",
            "ambiguity_weight": "a number in [0, 1]",
        }
        for k, ok in checks.items():
            if not ok:
                raise ConfigError(
                    f"{flag}.{k.replace('_', '-')} must be {limits[k]}, got "
                    f"{getattr(self, k)!r} (config key {key}.{k})"
                )


class FeatureMemory(nn.Module):
    """The familiar features of a training drive and the scale of their distances.

    Buffers (moved, saved and copied with the model): ``weights_<l>`` ``(dim, C_l)`` and
    ``bias`` ``(dim,)``, the projection; ``bank`` ``(size, dim)``, the memory; ``scale``
    ``(2,)``, ``(d50, d99)``.
    """

    def __init__(
        self,
        weights: Sequence[Tensor],
        bias: Tensor,
        bank: Tensor,
        d50: float,
        d99: float,
        info: dict[str, Any] | None = None,
        ambiguity_weight: float = 1.0,
    ) -> None:
        super().__init__()
        self.levels = len(weights)
        self.ambiguity_weight = float(ambiguity_weight)
        """Weight of the cost's own doubt in the uncertainty (:func:`combine`)."""
        for i, w in enumerate(weights):
            self.register_buffer(f"weights_{i}", w.detach().float().clone())
        self.register_buffer("bias", bias.detach().float().clone())
        self.register_buffer("bank", bank.detach().float().clone())
        self.register_buffer("scale", torch.tensor([float(d50), float(d99)]))
        self.register_buffer("bank_sq", (self.bank * self.bank).sum(1))
        # the bank transposed and contiguous, for the search's matrix product (about 15 %
        # faster than the transposed view); derived, so never saved
        self.register_buffer("bank_t", self.bank.T.contiguous(), persistent=False)
        self.info: dict[str, Any] = dict(info or {})
        check_memory(self)

    @property
    def size(self) -> int:
        return int(self.bank.shape[0])

    @property
    def dim(self) -> int:
        return int(self.bank.shape[1])

    def level_weights(self) -> list[Tensor]:
        return [getattr(self, f"weights_{i}") for i in range(self.levels)]

    def project(self, features: Sequence[Tensor]) -> Tensor:
        """Encoder feature levels (finest first; extra levels ignored) → ``(B, dim, h_0,
        w_0)`` projected features at the finest stride."""
        if len(features) < self.levels:
            raise UncertaintyError(
                f"the memory reads {self.levels} encoder levels, got {len(features)}"
            )
        size = features[0].shape[-2:]
        out = None
        for w, f in zip(self.level_weights(), features, strict=False):
            y = F.conv2d(f.float(), w[:, :, None, None].to(f.device))
            if y.shape[-2:] != size:
                y = F.interpolate(y, size=size, mode="bilinear", align_corners=False)
            out = y if out is None else out + y
        assert out is not None
        return out + self.bias.to(out.device)[None, :, None, None]

    def distance(self, features: Sequence[Tensor]) -> Tensor:
        """``(B, h_0, w_0)`` Euclidean distance of each cell's projected feature to its
        nearest memory entry."""
        y = self.project(features)
        B, D, h, w = y.shape
        q = y.permute(0, 2, 3, 1).reshape(-1, D)
        # |q - m|^2 = |q|^2 + (|m|^2 - 2 q.m): the bracket for every pair in one fused
        # matrix product, its minimum over m, then |q|^2
        part = torch.addmm(self.bank_sq[None, :], q, self.bank_t, beta=1.0, alpha=-2.0)
        d2 = part.amin(dim=1) + (q * q).sum(1)
        return d2.clamp(min=0.0).sqrt().reshape(B, h, w)

    def novelty(self, features: Sequence[Tensor]) -> Tensor:
        """``(B, h_0, w_0)`` novelty in [0, 1] (see the module docstring)."""
        return novelty_of(self.distance(features), float(self.scale[0]), float(self.scale[1]))

    def new_entries(self, cells: Tensor, limit: int) -> Tensor:
        """``(k, dim)`` rows of ``cells`` ``(N, dim)`` (projected features) worth adding:
        greedy k-center continued from the current bank, each pick the cell farthest from
        the bank and the picks before it, stopping at ``limit`` picks or once no cell is
        farther than ``d50`` (the typical distance of familiar cells: nearer ones are
        already described)."""
        if limit < 1 or cells.shape[0] == 0:
            return cells.new_zeros((0, self.dim))
        x = cells.float()
        part = torch.addmm(self.bank_sq[None, :], x, self.bank.T, beta=1.0, alpha=-2.0)
        d = (part.amin(dim=1) + (x * x).sum(1)).clamp(min=0.0)
        floor = float(self.scale[0]) ** 2
        picked: list[int] = []
        while len(picked) < limit:
            j = int(torch.argmax(d))
            if not float(d[j]) > floor:
                break
            picked.append(j)
            d = torch.minimum(d, ((x - x[j]) ** 2).sum(1))
        return x[picked]

    def append(self, entries: Tensor, online_cap: int) -> int:
        """Add ``entries`` ``(k, dim)`` to the bank, in place; returns how many were added.

        The entries the memory was trained with stay; added ones fill up to
        ``online_cap`` more, then replace the oldest added ones (first in, first out), so
        the search time stays bounded on a long drive and the terrain of the last
        stretch is what the memory holds. ``info`` counts them (``trained_entries``,
        ``online_entries``, ``online_added``), so a saved checkpoint says how much of its
        memory came from driving."""
        k = int(entries.shape[0])
        if k == 0 or online_cap < 1:
            return 0
        entries = entries.detach().float().to(self.bank.device)[-online_cap:]
        k = int(entries.shape[0])
        base = int(self.info.setdefault("trained_entries", self.size))
        online = self.bank[base:]
        total = int(self.info.get("online_added", 0))
        if online.shape[0] + k <= online_cap:
            online = torch.cat([online, entries])
        else:
            # a ring over the added rows: the next slots after the newest written one
            slots = (total + torch.arange(k)) % online_cap
            if online.shape[0] < online_cap:
                pad = online_cap - online.shape[0]
                online = torch.cat([online, online.new_zeros((pad, self.dim))])
            online = online.clone()
            online[slots] = entries
        bank = torch.cat([self.bank[:base], online])
        if bank.shape[0] > MAX_MEMORY:
            raise UncertaintyError(
                f"memory would hold {bank.shape[0]} entries; at most {MAX_MEMORY} are allowed"
            )
        self.bank = bank
        self.bank_sq = (bank * bank).sum(1)
        self.bank_t = bank.T.contiguous()
        self.info["online_entries"] = int(online.shape[0])
        self.info["online_added"] = total + k
        return k

    def to_dict(self) -> dict[str, Any]:
        """What ``model.yaml`` records under ``uncertainty:`` (the tensors go in the
        weights file)."""
        return {
            "levels": self.levels,
            "size": self.size,
            "dim": self.dim,
            "d50": float(self.scale[0]),
            "d99": float(self.scale[1]),
            "ambiguity_weight": self.ambiguity_weight,
            "info": self.info,
        }


NOVELTY_AT_D50 = 0.05
"""The novelty of a cell at the median distance of familiar cells."""


def novelty_of(d: Tensor, d50: float, d99: float) -> Tensor:
    """Distances → novelty ``1 - 2^(-(d / d99)^k)`` in [0, 1): 0.5 at ``d99``,
    :data:`NOVELTY_AT_D50` at ``d50`` (which sets ``k``), strictly increasing in ``d`` so
    no two distances share a novelty (a floor at 0 would tie half the familiar cells and
    cost ranking quality)."""
    d99 = max(d99, 1e-12)
    ratio = min(max(d50, 1e-12) / d99, 1.0 - 1e-6)
    k = math.log(-math.log2(1.0 - NOVELTY_AT_D50)) / math.log(ratio)
    return 1.0 - torch.exp2(-((d.clamp(min=0.0) / d99) ** k))


def combine(
    novelty: NDArray[np.float32], cost: NDArray[np.float32], ambiguity_weight: float
) -> NDArray[np.float32]:
    """Uncertainty ``1 - (1 - novelty) (1 - w (1 - |2 cost - 1|))``, float32, same shape;
    NaN where the cost is NaN (unknown stays unknown)."""
    # 1 - w (1 - |2c - 1|) = (1 - w) + w |2c - 1|, in place on one float32 buffer (the
    # maps are image-sized: every temporary is a megabyte pass)
    w = np.float32(ambiguity_weight)
    u = np.multiply(cost, np.float32(2.0), dtype=np.float32)
    u -= np.float32(1.0)
    np.abs(u, out=u)
    u *= w
    u += np.float32(1.0) - w
    u *= np.subtract(np.float32(1.0), novelty, dtype=np.float32)
    np.subtract(np.float32(1.0), u, out=u)
    return np.clip(u, 0.0, 1.0, out=u)


def check_memory(memory: FeatureMemory, where: str = "memory") -> None:
    """Raise :class:`UncertaintyError` for a memory that cannot be used."""
    ws = memory.level_weights()
    if memory.levels < 1:
        raise UncertaintyError(f"{where}: no encoder levels")
    dim = int(memory.bias.shape[0]) if memory.bias.ndim == 1 else -1
    if (
        memory.bank.ndim != 2
        or memory.bank.shape[1] != dim
        or any(w.ndim != 2 or w.shape[0] != dim for w in ws)
    ):
        raise UncertaintyError(
            f"{where}: inconsistent shapes: bias {tuple(memory.bias.shape)}, bank "
            f"{tuple(memory.bank.shape)}, weights {[tuple(w.shape) for w in ws]}"
        )
    if not 1 <= memory.bank.shape[0] <= MAX_MEMORY:
        raise UncertaintyError(
            f"{where}: {memory.bank.shape[0]} memory entries; at most {MAX_MEMORY} are allowed"
        )
    for name, t in [
        ("bias", memory.bias),
        ("bank", memory.bank),
        ("scale", memory.scale),
        *((f"weights_{i}", w) for i, w in enumerate(ws)),
    ]:
        if not bool(torch.isfinite(t).all()):
            raise UncertaintyError(f"{where}: non-finite values in {name}")
    if not 0.0 <= memory.ambiguity_weight <= 1.0:
        raise UncertaintyError(
            f"{where}: ambiguity_weight must be in [0, 1], got {memory.ambiguity_weight}"
        )
    d50, d99 = float(memory.scale[0]), float(memory.scale[1])
    if not 0.0 <= d50 < d99:
        raise UncertaintyError(f"{where}: needs 0 <= d50 < d99, got d50={d50}, d99={d99}")


# ---- fitting ----------------------------------------------------------------------------


def stacked_cells(features: Sequence[Tensor]) -> Tensor:
    """One frame's levels ``(C_l, h_l, w_l)`` → ``(h_0 * w_0, sum C_l)``: every level
    bilinearly upsampled to the finest grid and concatenated (the space the memory
    describes, before projection)."""
    size = features[0].shape[-2:]
    maps = [
        f[None].float()
        if f.shape[-2:] == size
        else F.interpolate(f[None].float(), size=size, mode="bilinear", align_corners=False)
        for f in features
    ]
    cat = torch.cat(maps, dim=1)[0]
    return cat.reshape(cat.shape[0], -1).T


def _k_center(x: Tensor, k: int) -> Tensor:
    """Greedy k-center: ``k`` rows of ``x`` ``(N, D)``, each the farthest from those picked
    before (the first is row 0). Returns ``(k,)`` row indices."""
    k = min(k, x.shape[0])
    picked = torch.zeros(k, dtype=torch.long)
    d = ((x - x[0]) ** 2).sum(1)
    for i in range(1, k):
        j = int(torch.argmax(d))
        picked[i] = j
        d = torch.minimum(d, ((x - x[j]) ** 2).sum(1))
    return picked


def fit_memory(
    train: Sequence[Sequence[Tensor]],
    reference: Sequence[Sequence[Tensor]],
    config: UncertaintyConfig,
    levels: int,
    seed: int = 0,
    info: dict[str, Any] | None = None,
) -> FeatureMemory:
    """Build the memory from the training frames and its scale from other frames.

    Args:
        train: per frame, its encoder levels ``(C_l, h_l, w_l)`` (finest first).
        reference: frames of the same drive left out of ``train`` (held-out frames), whose
            distances set ``d50`` / ``d99``; empty: the drawn training cells left out of
            the k-center candidates stand in (at least a quarter of them, so the scale
            never comes from cells the memory holds).
        config: sizes.
        levels: how many encoder levels the memory reads (the decoder's).
        seed: the draw of candidates.
        info: recorded in ``model.yaml`` (frames used, sources).

    Raises:
        UncertaintyError: no training frames.
    """
    if not train:
        raise UncertaintyError("no training frames to build the uncertainty memory from")
    gen = torch.Generator().manual_seed(seed)
    channels = [int(f.shape[0]) for f in train[0][:levels]]
    per_frame = max(1, math.ceil(2 * config.candidates / len(train)))
    rows = []
    for frame in train:
        cells = stacked_cells(list(frame)[:levels])
        take = torch.randperm(cells.shape[0], generator=gen)[:per_frame]
        rows.append(cells[take])
    x = torch.cat(rows).double()  # (N, C)
    mu = x.mean(0)
    sd = x.std(0).clamp(min=1e-6)
    weight = torch.cat(
        [torch.full((c,), 1.0 / math.sqrt(c), dtype=torch.float64) for c in channels]
    )
    s = (x - mu) / sd * weight  # standardised, levels balanced
    center = s.mean(0)
    dim = min(config.dim, s.shape[1], s.shape[0])
    _, _, vt = torch.linalg.svd(s - center, full_matrices=False)
    basis = vt[:dim].T  # (C, dim)
    # y = ((x - mu) / sd * weight - center) @ basis = x @ A + b
    a = (weight / sd)[:, None] * basis
    b = -((mu / sd * weight + center) @ basis)
    y = (x @ a + b).float()
    order = torch.randperm(y.shape[0], generator=gen)
    if reference:
        cand, rest = order[: config.candidates], order[config.candidates :]
    else:
        # The scale must come from cells the memory does not hold: a memory holding every
        # drawn cell (a one-frame log has fewer cells than entries) would measure d = 0
        # and call everything else unfamiliar. A quarter of the drawn cells stay out.
        keep = min(config.candidates, max(1, y.shape[0] - max(1, y.shape[0] // 4)))
        cand, rest = order[:keep], order[keep:]
    bank = y[cand][_k_center(y[cand], config.size)]
    splits = torch.split(a.T.float(), channels, dim=1)  # per level (dim, C_l)
    memory = FeatureMemory(list(splits), b.float(), bank, 0.0, 1.0, info, config.ambiguity_weight)
    if reference:
        d = torch.cat(
            [memory.distance([f[None] for f in list(fr)[:levels]]).flatten() for fr in reference]
        )
    else:
        left = y[rest] if len(rest) else y
        d = torch.cdist(left, bank).min(1).values
    memory.scale.copy_(_scale_of(d))
    memory.info.update(
        {"train_frames": len(train), "reference_frames": len(reference), "candidates": len(cand)}
    )
    return memory


def _scale_of(d: Tensor) -> Tensor:
    """``(2,)`` ``(d50, d99)`` of familiar distances ``d`` (any shape), ``d99 > d50``."""
    q = torch.quantile(
        d.flatten()[: 1 << 24].double(), torch.tensor([0.5, 0.99], dtype=torch.float64)
    )
    d50, d99 = float(q[0]), float(q[1])
    if not d99 > d50:
        d99 = d50 + 1e-6
    return torch.tensor([d50, d99])


def memory_from_tensors(
    tensors: dict[str, Tensor], doc: dict[str, Any] | None, where: str
) -> FeatureMemory | None:
    """Pop ``memory.*`` tensors out of a checkpoint's tensors and rebuild the memory with
    ``model.yaml``'s ``uncertainty:`` record; None when the checkpoint has none.

    Raises:
        UncertaintyError: the record and the tensors disagree, or the memory is unusable.
    """
    keys = [k for k in tensors if k.startswith("memory.")]
    if not keys and doc is None:
        return None
    if doc is None or not keys:
        raise UncertaintyError(
            f"{where}: the uncertainty memory is half there ("
            + ("no uncertainty: record in model.yaml" if doc is None else "no memory.* tensors")
            + ")"
        )
    t = {k[len("memory.") :]: tensors.pop(k) for k in keys}
    try:
        levels = int(doc["levels"])
        weights = [t[f"weights_{i}"] for i in range(levels)]
        scale = t["scale"]
        memory = FeatureMemory(
            weights,
            t["bias"],
            t["bank"],
            float(scale[0]),
            float(scale[1]),
            doc.get("info"),
            float(doc.get("ambiguity_weight", 1.0)),
        )
    except (KeyError, TypeError, ValueError, IndexError) as e:
        if isinstance(e, UncertaintyError):
            raise UncertaintyError(f"{where}: {e}") from e
        raise UncertaintyError(f"{where}: unreadable uncertainty memory ({e!r})") from e
    return memory
