"""A small RealNVP normalising flow (Dinh et al. 2017): an element-wise affine layer and
affine coupling layers, with exact log-likelihood by the change of variables.

``z = f(x)``, ``log p(x) = log N(z; 0, I) + log |det df/dx|``; each coupling layer keeps
the masked coordinates and scales/shifts the others by functions of them, so its
Jacobian is triangular and ``log |det| = sum(s)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class AffineCoupling(nn.Module):
    """``y = m*x + (1-m) * (x * exp(s(m*x)) + t(m*x))`` for a fixed binary mask ``m``.

    ``s`` is bounded with ``tanh`` times a learnt per-dimension scale (initialised at 1)
    so one step cannot blow the density up; the last layer starts at zero, so a fresh
    layer is the identity.
    """

    mask: Tensor

    def __init__(self, dim: int, hidden: int, mask: Tensor) -> None:
        super().__init__()
        self.register_buffer("mask", mask.float().reshape(dim))
        self.net = nn.Sequential(
            nn.Linear(dim, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2 * dim),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.s_scale = nn.Parameter(torch.ones(dim))

    def _st(self, xa: Tensor) -> tuple[Tensor, Tensor]:
        s, t = self.net(xa).chunk(2, dim=-1)
        keep = 1.0 - self.mask
        return torch.tanh(s) * self.s_scale * keep, t * keep

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(N, D)`` → ``(y (N, D), log|det J| (N,))``."""
        xa = x * self.mask
        s, t = self._st(xa)
        return xa + (1.0 - self.mask) * (x * torch.exp(s) + t), s.sum(-1)

    def inverse(self, y: Tensor) -> Tensor:
        """Exact inverse of :meth:`forward` (the masked part passes through unchanged)."""
        ya = y * self.mask
        s, t = self._st(ya)
        return ya + (1.0 - self.mask) * (y - t) * torch.exp(-s)


class ElementwiseAffine(nn.Module):
    """``y = (x - loc) * exp(-log_scale)``: lets the flow match the features' location and
    scale directly (ActNorm without the data-dependent initialisation)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.loc = nn.Parameter(torch.zeros(dim))
        self.log_scale = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        y = (x - self.loc) * torch.exp(-self.log_scale)
        return y, (-self.log_scale).sum().expand(x.shape[0])

    def inverse(self, y: Tensor) -> Tensor:
        return y * torch.exp(self.log_scale) + self.loc


def coupling_masks(dim: int, layers: int) -> list[Tensor]:
    """Masks cycling through even/odd and lower/upper halves, each followed by its
    complement, so every coordinate is transformed and mixed with every other one."""
    idx = torch.arange(dim)
    base = [idx % 2 == 0, idx < dim // 2]
    out = []
    for i in range(layers):
        m = base[(i // 2) % 2]
        out.append(m if i % 2 == 0 else ~m)
    return out


class RealNVP(nn.Module):
    """Element-wise affine layer + ``layers`` affine couplings over ``dim``-dim vectors.

    Args:
        dim: data dimension D (>= 2).
        layers: number of coupling layers.
        hidden: hidden width of each coupling MLP.
    """

    def __init__(self, dim: int, layers: int = 6, hidden: int = 64) -> None:
        super().__init__()
        if dim < 2:
            raise ValueError(f"a coupling flow needs dim >= 2, got {dim}")
        self.dim = dim
        self.affine = ElementwiseAffine(dim)
        self.couplings = nn.ModuleList(
            AffineCoupling(dim, hidden, m) for m in coupling_masks(dim, layers)
        )

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x (N, D)`` → ``(z (N, D), log|det dz/dx| (N,))``."""
        z, logdet = self.affine(x)
        for layer in self.couplings:
            z, ld = layer(z)
            logdet = logdet + ld
        return z, logdet

    def inverse(self, z: Tensor) -> Tensor:
        """``z (N, D)`` → ``x (N, D)``, the exact inverse of :meth:`forward`."""
        for layer in reversed(self.couplings):
            z = layer.inverse(z)
        return self.affine.inverse(z)

    def log_prob(self, x: Tensor) -> Tensor:
        """Exact ``log p(x)`` under a standard normal base: ``(..., D)`` → ``(...)``."""
        lead = x.shape[:-1]
        z, logdet = self(x.reshape(-1, self.dim))
        base = -0.5 * (z * z).sum(-1) - 0.5 * self.dim * math.log(2 * math.pi)
        return (base + logdet).reshape(lead)
