"""The V-STRONG pixel contrastive loss and the trajectory/mask combination (pure).

For unit features, positives ``P`` (N, D) and negatives ``Q`` (M, D), the loss is a mean
over the N(N-1) ordered pairs of distinct positives (i, j), in one of two forms
(:data:`LossForm`, ``LossConfig.form``). With ``a_ij = P_i.P_j / tau`` and
``l_i = lse_k(P_i.Q_k / tau)`` (log-sum-exp over the anchor's negatives):

``"infonce"`` (the default): the pair's own term stands in its denominator beside the
anchor's negatives::

    L = mean_{i != j} -log( exp(a_ij) / (exp(a_ij) + sum_k exp(P_i.Q_k / tau)) )
      = mean_{i != j} softplus(l_i - a_ij)

``"paper"`` (the paper as written): the negatives alone in the denominator::

    L = mean_{i != j} -log( exp(a_ij) / sum_k exp(P_i.Q_k / tau) )
      = mean_{i != j} (l_i - a_ij)

Why InfoNCE is the default: the paper form is unbounded below in the similarities (for
unit features its only floor is ``log M - 2 / tau``, log M - 40 at tau = 0.05, reached
with every negative at the antipode of identical positives), so it keeps pushing every
negative towards the antipode however far apart it already is. On one real RELLIS-3D
frame that drove every score to +1 or -1 and the grass beside the trail to the trees'
score; with the pair's term, a negative that is already well separated stops
contributing, the scores stay graded, and AUROC went 0.893 -> 0.961 (5 seeds,
docs/real-images.md). The InfoNCE loss is >= 0 and 0 only in the limit of perfect
separation; the paper form can be negative.

Vectorised: one log-sum-exp over negatives per anchor (an N x M matrix) and the N x N
matrix of positive pairs (a few hundred positives per frame). Features are expected to
be L2-normalised already (``TraversabilityModel.point_features`` returns them so); the
loss does not normalise them.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

LossForm = Literal["infonce", "paper"]
"""``"infonce"``: the pair's own term in the denominator (>= 0, the default);
``"paper"``: the negatives alone in the denominator (the paper as written)."""
LOSS_FORMS: tuple[str, ...] = get_args(LossForm)


def _check_form(form: str) -> None:
    if form not in LOSS_FORMS:
        raise ValueError(f"form must be one of {', '.join(LOSS_FORMS)}, got {form!r}")


def _per_pair(lse: Tensor, pos_logits: Tensor, form: str) -> Tensor:
    """``(..., N, N)`` per-pair loss from ``lse`` ``(..., N)`` (one per anchor) and the
    positive-pair logits ``(..., N, N)``."""
    diff = lse[..., :, None] - pos_logits
    # infonce: log(exp(a) + exp(l)) - a = softplus(l - a), stable for any tau
    return F.softplus(diff) if form == "infonce" else diff


def _zero_like_graph(*tensors: Tensor) -> Tensor:
    """A scalar 0 that is connected to the inputs' autograd graph (so ``backward`` works
    and gives zero gradients instead of failing on a constant)."""
    return sum(
        (t.sum() * 0.0 for t in tensors),
        torch.zeros((), device=tensors[0].device, dtype=tensors[0].dtype),
    )


def pixel_contrastive_loss(
    positives: Tensor, negatives: Tensor, tau: float = 0.05, form: LossForm = "infonce"
) -> Tensor:
    """The pixel contrastive loss for one frame (module docstring).

    Args:
        positives: ``(N, D)`` unit features of positive samples.
        negatives: ``(M, D)`` unit features of negative samples.
        tau: temperature (paper: 0.05).
        form: ``"infonce"`` or ``"paper"`` (:data:`LossForm`).

    Returns:
        Scalar loss (>= 0 for ``"infonce"``; any sign for ``"paper"``). With ``N < 2`` (no
        pair of distinct positives) or ``M = 0`` (nothing to contrast with) the loss is
        undefined; a zero that still carries the inputs' graph is returned, so callers
        need no special case and such frames teach nothing.
    """
    _check_form(form)
    if positives.ndim != 2 or negatives.ndim != 2 or positives.shape[1] != negatives.shape[1]:
        raise ValueError(
            f"expected (N, D) and (M, D), got {tuple(positives.shape)} and {tuple(negatives.shape)}"
        )
    N, M = positives.shape[0], negatives.shape[0]
    if N < 2 or M == 0:
        return _zero_like_graph(positives, negatives)
    scaled = positives / tau  # (N, D): dividing here is N*D work, not N*M
    lse = torch.logsumexp(scaled @ negatives.T, dim=1)  # (N,) one per anchor
    per_pair = _per_pair(lse, scaled @ positives.T, form)  # (N, N)
    off_diag = per_pair.sum() - per_pair.diagonal().sum()
    return off_diag / (N * (N - 1))


def batched_pixel_contrastive_loss(
    positives: Tensor,
    negatives: Tensor,
    positive_mask: Tensor | None = None,
    negative_mask: Tensor | None = None,
    tau: float = 0.05,
    form: LossForm = "infonce",
) -> Tensor:
    """Per-frame loss averaged over the frames that have one, for padded batches.

    Equals ``mean(pixel_contrastive_loss(P_b[mask_b], Q_b[mask_b], tau, form) for valid
    frames b)``, where a frame is valid if it has at least 2 positives and 1 negative.

    Args:
        positives: ``(B, N, D)`` unit features, padded.
        negatives: ``(B, M, D)`` unit features, padded.
        positive_mask: ``(B, N)`` bool, True for real samples (None: all real).
        negative_mask: ``(B, M)`` bool, True for real samples (None: all real).
        tau: temperature.
        form: ``"infonce"`` or ``"paper"`` (:data:`LossForm`).

    Returns:
        Scalar loss; a zero carrying the graph if no frame is valid.
    """
    _check_form(form)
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
    per_pair = _per_pair(lse, torch.einsum("bnd,bkd->bnk", scaled, positives), form)
    eye = torch.eye(N, dtype=torch.bool, device=positives.device)
    pairs_mask = pm[:, :, None] & pm[:, None, :] & ~eye & valid[:, None, None]
    per_pair = torch.where(pairs_mask, per_pair, torch.zeros_like(per_pair))
    n = n_pos.to(positives.dtype)
    pairs = torch.where(valid, n * (n - 1), torch.ones_like(n))
    per_frame = per_pair.sum((1, 2)) / pairs
    return per_frame[valid].mean()


def pixel_contrastive_loss_list(
    positives: list[Tensor],
    negatives: list[Tensor],
    tau: float = 0.05,
    form: LossForm = "infonce",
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
    return batched_pixel_contrastive_loss(P, Q, pm, nm, tau, form)


def naive_pixel_contrastive_loss(
    positives: Tensor, negatives: Tensor, tau: float = 0.05, form: LossForm = "infonce"
) -> Tensor:
    """Reference implementation: each form's formula as a triple Python loop, written out
    separately (no shared helper with the vectorised code; slow; tests and benchmarks
    only). Same conventions as :func:`pixel_contrastive_loss`."""
    _check_form(form)
    N, M = positives.shape[0], negatives.shape[0]
    if N < 2 or M == 0:
        return _zero_like_graph(positives, negatives)
    total = positives.new_zeros(())
    for i in range(N):
        for j in range(N):
            if i == j:
                continue
            num = torch.exp(torch.dot(positives[i], positives[j]) / tau)
            negs = positives.new_zeros(())
            for k in range(M):
                negs = negs + torch.exp(torch.dot(positives[i], negatives[k]) / tau)
            # "paper": the negatives alone in the denominator
            denom = num + negs if form == "infonce" else negs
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
