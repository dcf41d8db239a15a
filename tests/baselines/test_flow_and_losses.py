"""Known answers for the baselines' pure parts: the flow's exact log-likelihood against
a brute-force Jacobian, the nnPU risk and NT-Xent against hand computations, and the
augmentations' contracts."""

from __future__ import annotations

import math

import pytest
import torch

from vstrong.baselines.augment import augment_view, colour_jitter, random_resized_crop
from vstrong.baselines.flow import RealNVP, coupling_masks
from vstrong.baselines.losses import nnpu_risk, nt_xent


def _randomised_flow(dim: int = 4, layers: int = 4, seed: int = 0, scale: float = 0.5) -> RealNVP:
    torch.manual_seed(seed)
    flow = RealNVP(dim, layers=layers, hidden=8).double()
    with torch.no_grad():  # a fresh flow is the identity: perturb every parameter
        for p in flow.parameters():
            p.add_(scale * torch.randn_like(p))
    return flow


def test_log_prob_equals_change_of_variables_with_brute_force_jacobian():
    flow = _randomised_flow()
    x = torch.randn(5, 4, dtype=torch.float64)
    lp = flow.log_prob(x).detach()
    for i in range(x.shape[0]):
        jac = torch.autograd.functional.jacobian(lambda v: flow(v[None])[0][0], x[i])
        z = flow(x[i : i + 1])[0][0].detach()
        base = -0.5 * float(z @ z) - 2 * math.log(2 * math.pi)
        expected = base + float(torch.linalg.slogdet(jac)[1])
        assert float(lp[i]) == pytest.approx(expected, abs=1e-9)
        # the layers' own log-det matches the brute-force one
        assert float(flow(x[i : i + 1])[1][0].detach()) == pytest.approx(
            float(torch.linalg.slogdet(jac)[1]), abs=1e-9
        )


def test_density_of_a_2d_flow_integrates_to_one():
    # A 2-D flow's density integrated on a grid is 1 (a normalised density, not a score).
    flow = _randomised_flow(dim=2, layers=4, seed=1, scale=0.2)
    g = torch.linspace(-12, 12, 801, dtype=torch.float64)
    xx, yy = torch.meshgrid(g, g, indexing="ij")
    with torch.no_grad():
        p = flow.log_prob(torch.stack([xx, yy], -1)).exp()
    step = float(g[1] - g[0])
    assert float(p.sum()) * step * step == pytest.approx(1.0, abs=1e-3)


def test_inverse_round_trip_and_fresh_flow_is_standard_normal():
    flow = _randomised_flow(dim=6, layers=5)
    x = torch.randn(10, 6, dtype=torch.float64)
    assert torch.allclose(flow.inverse(flow(x)[0]), x, atol=1e-10)
    fresh = RealNVP(3, layers=2, hidden=4)
    y = torch.randn(7, 3)
    expected = torch.distributions.Normal(0.0, 1.0).log_prob(y).sum(-1)
    assert torch.allclose(fresh.log_prob(y), expected, atol=1e-6)


def test_coupling_masks_transform_every_coordinate():
    masks = coupling_masks(6, 4)
    assert all(m.shape == (6,) for m in masks)
    transformed = torch.stack([~m for m in masks]).any(0)
    assert bool(transformed.all())
    with pytest.raises(ValueError):
        RealNVP(1)


def test_nnpu_risk_matches_hand_computation():
    sig = lambda v: 1.0 / (1.0 + math.exp(-v))  # noqa: E731
    gp = torch.tensor([2.0, 0.0])
    gu = torch.tensor([1.0, -1.0, -3.0])
    pi = 0.4
    # l(g, +1) = sigmoid(-g); l(g, -1) = sigmoid(g)
    r_pos = pi * (sig(-2.0) + sig(0.0)) / 2
    r_neg = (sig(1.0) + sig(-1.0) + sig(-3.0)) / 3 - pi * (sig(2.0) + sig(0.0)) / 2
    assert r_neg > 0
    loss, risk = nnpu_risk(gp, gu, pi)
    assert float(risk) == pytest.approx(r_pos + r_neg, abs=1e-6)
    assert float(loss) == pytest.approx(r_pos + r_neg, abs=1e-6)


def test_nnpu_negative_branch_is_gradient_ascent():
    # Unlabelled samples all scored very negative and positives scored low: the negative
    # risk estimate goes below zero, so the loss becomes -gamma * estimate and the risk
    # value clamps it at 0.
    gp = torch.tensor([-2.0, -1.0], requires_grad=True)
    gu = torch.tensor([-8.0, -9.0])
    pi = 0.5
    sig = torch.sigmoid
    r_pos = pi * sig(-gp.detach()).mean()
    r_neg = sig(gu).mean() - pi * sig(gp.detach()).mean()
    assert float(r_neg) < 0
    loss, risk = nnpu_risk(gp, gu, pi, beta=0.0, gamma=2.0)
    assert float(risk) == pytest.approx(float(r_pos), abs=1e-6)
    assert float(loss.detach()) == pytest.approx(-2.0 * float(r_neg), abs=1e-6)
    loss.backward()
    # minimising -(E_U l(g,-1) - pi E_P l(g,-1)) lowers E_P sigmoid(g_p), i.e. pushes the
    # positives' logits down: the step undoes the over-fit instead of deepening it
    assert bool((gp.grad > 0).all())
    with pytest.raises(ValueError):
        nnpu_risk(gp, gu, 1.0)


def test_nt_xent_matches_naive_loop():
    torch.manual_seed(0)
    z = torch.randn(6, 5)
    tau = 0.3
    zn = torch.nn.functional.normalize(z, dim=-1)
    n = 3
    total = 0.0
    for i in range(6):
        j = (i + n) % 6
        den = sum(math.exp(float(zn[i] @ zn[k]) / tau) for k in range(6) if k != i)
        total += -math.log(math.exp(float(zn[i] @ zn[j]) / tau) / den)
    assert float(nt_xent(z, tau)) == pytest.approx(total / 6, abs=1e-5)
    # identical views of very different images: the loss is near its minimum
    a = torch.eye(4) * 10
    assert float(nt_xent(torch.cat([a, a]), 0.1)) < 1e-3
    with pytest.raises(ValueError):
        nt_xent(torch.randn(3, 2))


def test_augmentations_are_reproducible_and_in_range():
    img = torch.rand(3, 48, 64)
    v1 = augment_view(img, (32, 16), (0.3, 1.0), 0.4, torch.Generator().manual_seed(3))
    v2 = augment_view(img, (32, 16), (0.3, 1.0), 0.4, torch.Generator().manual_seed(3))
    assert v1.shape == (3, 16, 32)
    assert torch.equal(v1, v2)
    assert float(v1.min()) >= 0.0 and float(v1.max()) <= 1.0
    full = random_resized_crop(
        img, (64, 48), (1.0, 1.0), torch.Generator().manual_seed(0), ratio=(64 / 48, 64 / 48)
    )
    assert torch.allclose(full, img, atol=1e-5)  # the whole image, not resized
    grey = torch.full((3, 4, 4), 0.5)
    assert torch.allclose(colour_jitter(grey, 0.0, torch.Generator()), grey)
