"""The V-STRONG pixel contrastive loss and the trajectory/mask combination (pure).

For unit features, positives ``P`` (N, D) and negatives ``Q`` (M, D), the loss is the
InfoNCE form over the N(N-1) ordered pairs of distinct positives (i, j): the pair's own
term stands in its denominator beside the anchor's negatives::

    L = mean_{i != j} -log( exp(P_i.P_j / tau)
                            / (exp(P_i.P_j / tau) + sum_k exp(P_i.Q_k / tau)) )
      = mean_{i != j} softplus( lse_k(P_i.Q_k / tau) - P_i.P_j / tau )

Why the pair's term is in the denominator: without it (negatives alone below the
fraction) the loss is unbounded below and keeps pushing every negative towards the
antipode of the positives, however far apart they already are. On one real RELLIS-3D
frame that drove every score to +1 or -1 and the grass beside the trail to the trees'
score; with it, a negative that is already well separated stops contributing, the
scores stay graded, and AUROC went 0.893 -> 0.961 (docs/real-images.md). The loss is
>= 0 and 0 only in the limit of perfect separation.

Vectorised: one log-sum-exp over negatives per anchor (an N x M matrix) and the N x N
matrix of positive pairs (a few hundred positives per frame). Features are expected to
be L2-normalised already (``TraversabilityModel.point_features`` returns them so); the
loss does not normalise them.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor


def _zero_like_graph(*tensors: Tensor) -> Tensor:
    """A scalar 0 that is connected to the inputs' autograd graph (so ``backward`` works
    and gives zero gradients instead of failing on a constant)."""
    return sum(
        (t.sum() * 0.0 for t in tensors),
        torch.zeros((), device=tensors[0].device, dtype=tensors[0].dtype),
    )


def pixel_contrastive_loss(positives: Tensor, negatives: Tensor, tau: float = 0.05) -> Tensor:
    """The pixel contrastive loss for one frame (module docstring).

    Args:
        positives: ``(N, D)`` unit features of positive samples.
        negatives: ``(M, D)`` unit features of negative samples.
        tau: temperature (paper: 0.05).

    Returns:
        Scalar loss (>= 0). With ``N < 2`` (no pair of distinct positives) or ``M = 0``
        (nothing to contrast with) the loss is undefined; a zero that still carries the
        inputs' graph is returned, so callers need no special case and such frames teach
        nothing.
    """
    if positives.ndim != 2 or negatives.ndim != 2 or positives.shape[1] != negatives.shape[1]:
        raise ValueError(
            f"expected (N, D) and (M, D), got {tuple(positives.shape)} and {tuple(negatives.shape)}"
        )
    N, M = positives.shape[0], negatives.shape[0]
    if N < 2 or M == 0:
        return _zero_like_graph(positives, negatives)
    scaled = positives / tau  # (N, D): dividing here is N*D work, not N*M
    lse = torch.logsumexp(scaled @ negatives.T, dim=1)  # (N,) one per anchor
    # log(exp(a) + exp(l)) - a = softplus(l - a): stable for any tau
    per_pair = F.softplus(lse[:, None] - scaled @ positives.T)  # (N, N)
    off_diag = per_pair.sum() - per_pair.diagonal().sum()
    return off_diag / (N * (N - 1))


def batched_pixel_contrastive_loss(
    positives: Tensor,
    negatives: Tensor,
    positive_mask: Tensor | None = None,
    negative_mask: Tensor | None = None,
    tau: float = 0.05,
) -> Tensor:
    """Per-frame loss averaged over the frames that have one, for padded batches.

    Equals ``mean(pixel_contrastive_loss(P_b[mask_b], Q_b[mask_b]) for valid frames b)``,
    where a frame is valid if it has at least 2 positives and 1 negative.

    Args:
        positives: ``(B, N, D)`` unit features, padded.
        negatives: ``(B, M, D)`` unit features, padded.
        positive_mask: ``(B, N)`` bool, True for real samples (None: all real).
        negative_mask: ``(B, M)`` bool, True for real samples (None: all real).
        tau: temperature.

    Returns:
        Scalar loss; a zero carrying the graph if no frame is valid.
    """
    B, N, _ = positives.shape
    M = negatives.shape[1]
    pm = (
        positive_mask
        if positive_mask is not None
        else torch.ones(B, N, dtype=torch.bool, device=positives.device)
    )
    nm = (
        negative_mask
        if negative_mask is not None
        else torch.ones(B, M, dtype=torch.bool, device=negatives.device)
    )
    n_pos = pm.sum(1)  # (B,)
    n_neg = nm.sum(1)
    valid = (n_pos >= 2) & (n_neg >= 1)
    if not bool(valid.any()):
        return _zero_like_graph(positives, negatives)
    scaled = positives / tau
    neg_logits = torch.einsum("bnd,bmd->bnm", scaled, negatives)
    neg_logits = neg_logits.masked_fill(~nm[:, None, :], -math.inf)
    lse = torch.logsumexp(neg_logits, dim=2)  # (B, N); -inf rows only in invalid frames
    lse = torch.where(pm & valid[:, None], lse, torch.zeros_like(lse))
    per_pair = F.softplus(lse[:, :, None] - torch.einsum("bnd,bkd->bnk", scaled, positives))
    eye = torch.eye(N, dtype=torch.bool, device=positives.device)
    pairs_mask = pm[:, :, None] & pm[:, None, :] & ~eye & valid[:, None, None]
    per_pair = torch.where(pairs_mask, per_pair, torch.zeros_like(per_pair))
    n = n_pos.to(positives.dtype)
    pairs = torch.where(valid, n * (n - 1), torch.ones_like(n))
    per_frame = per_pair.sum((1, 2)) / pairs
    return per_frame[valid].mean()


def pixel_contrastive_loss_list(
    positives: list[Tensor], negatives: list[Tensor], tau: float = 0.05
) -> Tensor:
    """:func:`batched_pixel_contrastive_loss` for lists of per-frame ``(N_b, D)`` /
    ``(M_b, D)`` tensors of different lengths (padded and masked internally)."""
    if len(positives) != len(negatives) or not positives:
        raise ValueError("need equally long, non-empty lists of positives and negatives")
    P = torch.nn.utils.rnn.pad_sequence(positives, batch_first=True)
    Q = torch.nn.utils.rnn.pad_sequence(negatives, batch_first=True)
    pm = torch.zeros(P.shape[:2], dtype=torch.bool, device=P.device)
    nm = torch.zeros(Q.shape[:2], dtype=torch.bool, device=Q.device)
    for b, (p, q) in enumerate(zip(positives, negatives, strict=True)):
        pm[b, : p.shape[0]] = True
        nm[b, : q.shape[0]] = True
    return batched_pixel_contrastive_loss(P, Q, pm, nm, tau)


def naive_pixel_contrastive_loss(positives: Tensor, negatives: Tensor, tau: float = 0.05) -> Tensor:
    """Reference implementation: the formula as a triple Python loop (slow; tests and
    benchmarks only). Same conventions as :func:`pixel_contrastive_loss`."""
    N, M = positives.shape[0], negatives.shape[0]
    if N < 2 or M == 0:
        return _zero_like_graph(positives, negatives)
    total = positives.new_zeros(())
    for i in range(N):
        for j in range(N):
            if i == j:
                continue
            num = torch.exp(torch.dot(positives[i], positives[j]) / tau)
            denom = num
            for k in range(M):
                denom = denom + torch.exp(torch.dot(positives[i], negatives[k]) / tau)
            total = total - torch.log(num / denom)
    return total / (N * (N - 1))


def combined_loss(traj: Tensor, mask: Tensor | None, mask_weight: float = 0.05) -> Tensor:
    """``(1 - w) L_traj + w L_mask`` (paper: w = 0.05; w = 0 "w/o mask", w = 1 "solely
    mask").

    ``mask=None`` (no acceptable mask proposal) means the mask term is absent: the result
    is ``(1 - w) L_traj``, not ``L_traj``, so the weighting never changes with mask
    availability and ``w = 1`` trains on masks only.
    """
    if not 0.0 <= mask_weight <= 1.0:
        raise ValueError(f"mask_weight must be in [0, 1], got {mask_weight}")
    out = (1.0 - mask_weight) * traj
    return out if mask is None else out + mask_weight * mask
