"""Losses of the baselines, pure functions: the non-negative PU risk and NT-Xent."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch idiom
from torch import Tensor


def sigmoid_loss(g: Tensor, y: float) -> Tensor:
    """The sigmoid surrogate ``l(g, y) = sigmoid(-y g)`` (bounded, as nnPU requires)."""
    return torch.sigmoid(-y * g)


def nnpu_risk(
    g_pos: Tensor, g_unl: Tensor, prior: float, beta: float = 0.0, gamma: float = 1.0
) -> tuple[Tensor, Tensor]:
    """Non-negative PU risk (Kiryo et al. 2017) with the sigmoid loss.

    ``R = pi * E_P[l(g, +1)] + max(0, E_U[l(g, -1)] - pi * E_P[l(g, -1)])``. When the
    negative-class estimate ``E_U[l(g,-1)] - pi E_P[l(g,-1)]`` falls below ``-beta`` (the
    classifier over-fits the unlabelled set), the tensor to minimise is
    ``-gamma * (that estimate)``, i.e. a gradient-ascent step on it, as in Kiryo's
    Algorithm 1.

    Args:
        g_pos: ``(P,)`` classifier outputs (logits, high = traversable) of positives.
        g_unl: ``(U,)`` outputs of unlabelled samples.
        prior: pi in (0, 1), the positive fraction among unlabelled samples.
        beta, gamma: nnPU's tolerance and correction step weight.

    Returns:
        ``(loss to minimise, risk value R)``, both scalars.
    """
    if not 0.0 < prior < 1.0:
        raise ValueError(f"class prior must be in (0, 1), got {prior}")
    if g_pos.numel() == 0 or g_unl.numel() == 0:
        raise ValueError("nnPU needs at least one positive and one unlabelled sample")
    r_pos = prior * sigmoid_loss(g_pos, 1.0).mean()
    r_neg = sigmoid_loss(g_unl, -1.0).mean() - prior * sigmoid_loss(g_pos, -1.0).mean()
    risk = r_pos + torch.clamp(r_neg, min=0.0)
    loss = -gamma * r_neg if bool(r_neg < -beta) else r_pos + r_neg
    return loss, risk.detach()


def nt_xent(z: Tensor, tau: float = 0.2) -> Tensor:
    """SimCLR's NT-Xent loss over ``2N`` embeddings where rows ``i`` and ``i + N`` are the
    two views of one image.

    ``l_i = -log( exp(c(z_i, z_j(i))/tau) / sum_{k != i} exp(c(z_i, z_k)/tau) )`` with
    cosine similarity ``c``, averaged over all ``2N`` rows.

    Args:
        z: ``(2N, E)`` embeddings (any norm; normalised here), N >= 1.
        tau: temperature.
    """
    n2 = z.shape[0]
    if n2 < 2 or n2 % 2:
        raise ValueError(f"nt_xent needs an even number >= 2 of embeddings, got {n2}")
    z = F.normalize(z, dim=-1, eps=1e-6)
    sim = z @ z.T / tau
    sim = sim.masked_fill(torch.eye(n2, dtype=torch.bool, device=z.device), float("-inf"))
    n = n2 // 2
    target = torch.cat([torch.arange(n, n2), torch.arange(0, n)]).to(z.device)
    return F.cross_entropy(sim, target)
