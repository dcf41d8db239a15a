from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from vstrong.losses import (
    LOSS_FORMS,
    batched_pixel_contrastive_loss,
    combined_loss,
    naive_pixel_contrastive_loss,
    pixel_contrastive_loss,
    pixel_contrastive_loss_list,
)


def unit(n: int, d: int, seed: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(n, d, generator=g, dtype=dtype), dim=1)


@pytest.mark.parametrize("form", LOSS_FORMS)
@pytest.mark.parametrize(
    ("n", "m", "tau"), [(2, 1, 0.05), (6, 9, 0.05), (12, 20, 0.1), (5, 30, 1.0)]
)
def test_equals_the_naive_loop(n, m, tau, form):
    for dtype in (torch.float32, torch.float64):
        P, Q = unit(n, 8, 1, dtype), unit(m, 8, 2, dtype)
        fast = pixel_contrastive_loss(P, Q, tau, form)
        slow = naive_pixel_contrastive_loss(P, Q, tau, form)
        torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-5)


def test_known_answer_two_positives_one_negative():
    # P1 = P2 = e1, Q = e2, tau = 1: each pair gives -log(e / (e + 1)) = log(1 + 1/e)
    P = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    Q = torch.tensor([[0.0, 1.0]])
    expected = torch.log1p(torch.exp(torch.tensor(-1.0)))
    torch.testing.assert_close(pixel_contrastive_loss(P, Q, 1.0), expected)
    torch.testing.assert_close(naive_pixel_contrastive_loss(P, Q, 1.0), expected)


# P1 = e1, P2 = e2 (orthogonal: a_12 = a_21 = 0), Q1 = e1, Q2 = -e2, tau = 1.
# Anchor 1 sees its negatives at similarities (1, 0), anchor 2 at (0, -1).
KNOWN_P = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
KNOWN_Q = torch.tensor([[1.0, 0.0], [0.0, -1.0]])
KNOWN_ANSWER = {
    # pair (1, 2): -log(e^0 / (e^1 + e^0)); pair (2, 1): -log(e^0 / (e^0 + e^-1))
    "paper": (math.log(math.e + 1) + math.log(1 + 1 / math.e)) / 2,
    # the pair's own e^0 joins each denominator
    "infonce": (math.log(1 + math.e + 1) + math.log(1 + 1 + 1 / math.e)) / 2,
}


@pytest.mark.parametrize("form", LOSS_FORMS)
def test_known_answer_for_each_form(form):
    expected = torch.tensor(KNOWN_ANSWER[form])
    torch.testing.assert_close(pixel_contrastive_loss(KNOWN_P, KNOWN_Q, 1.0, form), expected)
    torch.testing.assert_close(naive_pixel_contrastive_loss(KNOWN_P, KNOWN_Q, 1.0, form), expected)
    batched = batched_pixel_contrastive_loss(KNOWN_P[None], KNOWN_Q[None], tau=1.0, form=form)
    torch.testing.assert_close(batched, expected)
    listed = pixel_contrastive_loss_list([KNOWN_P], [KNOWN_Q], 1.0, form)
    torch.testing.assert_close(listed, expected)


def test_paper_form_is_unbounded_below_and_infonce_is_not():
    # Negatives swung from the positives' side to their antipode: the paper form keeps
    # falling (below 0, towards log M - 2 / tau), InfoNCE stays >= 0 and levels off at 0.
    P = F.normalize(torch.tensor([[1.0, 0.05], [1.0, -0.05], [1.0, 0.0]]), dim=1)
    tau = 0.05
    paper, infonce = [], []
    for angle in torch.linspace(0.0, math.pi, 12):
        Q = torch.stack([torch.cos(angle), torch.sin(angle)])[None].repeat(4, 1)
        paper.append(float(pixel_contrastive_loss(P, Q, tau, "paper")))
        infonce.append(float(pixel_contrastive_loss(P, Q, tau, "infonce")))
    assert all(b < a for a, b in itertools.pairwise(paper))
    assert paper[-1] < -30 < 0 < paper[0]
    assert min(infonce) >= 0 and infonce[-1] < 1e-12
    # and an already separated negative still pulls under the paper form, not InfoNCE
    grads = {}
    for form in LOSS_FORMS:
        far = torch.tensor([[0.0, 1.0]], requires_grad=True)
        pixel_contrastive_loss(P, far, tau, form).backward()
        grads[form] = far.grad.norm()
    assert grads["infonce"] < 1e-6 and grads["paper"] > 1.0


def test_unknown_form_is_refused():
    P, Q = unit(3, 4, 0), unit(3, 4, 1)
    for loss in (
        lambda: pixel_contrastive_loss(P, Q, 0.05, "nope"),  # type: ignore[arg-type]
        lambda: naive_pixel_contrastive_loss(P, Q, 0.05, "nope"),  # type: ignore[arg-type]
        lambda: batched_pixel_contrastive_loss(P[None], Q[None], form="nope"),  # type: ignore[arg-type]
        lambda: pixel_contrastive_loss_list([P], [Q], 0.05, "nope"),  # type: ignore[arg-type]
    ):
        with pytest.raises(ValueError, match="form must be one of infonce, paper"):
            loss()


def test_bounded_below_and_separated_negatives_stop_pulling():
    # The pair's own term in the denominator makes the loss >= 0; a negative that is
    # already far from the positives gets (almost) no gradient, so training does not push
    # everything that is not a positive to the antipode.
    P = F.normalize(torch.tensor([[1.0, 0.05], [1.0, -0.05], [1.0, 0.0]]), dim=1)
    for tau in (0.05, 0.1, 1.0):
        for seed in range(3):
            assert pixel_contrastive_loss(unit(6, 4, seed), unit(9, 4, seed + 5), tau) >= 0
    far = torch.tensor([[0.0, 1.0]], requires_grad=True)  # orthogonal: already separated
    pixel_contrastive_loss(P, far, 0.05).backward()
    near = torch.tensor([[1.0, 0.3]], requires_grad=True)  # close to the positives
    pixel_contrastive_loss(P, near, 0.05).backward()
    assert far.grad.norm() < 1e-6 < near.grad.norm()


@pytest.mark.parametrize("form", LOSS_FORMS)
def test_gradient_matches_naive(form):
    P, Q = unit(5, 4, 3, torch.float64), unit(7, 4, 4, torch.float64)
    P1, Q1 = P.clone().requires_grad_(), Q.clone().requires_grad_()
    P2, Q2 = P.clone().requires_grad_(), Q.clone().requires_grad_()
    pixel_contrastive_loss(P1, Q1, form=form).backward()
    naive_pixel_contrastive_loss(P2, Q2, form=form).backward()
    torch.testing.assert_close(P1.grad, P2.grad)
    torch.testing.assert_close(Q1.grad, Q2.grad)


@pytest.mark.parametrize("form", LOSS_FORMS)
def test_degenerate_inputs_give_a_zero_with_a_graph(form):
    for P, Q in ((unit(1, 4, 0), unit(5, 4, 1)), (unit(4, 4, 0), torch.empty(0, 4))):
        P.requires_grad_()
        loss = pixel_contrastive_loss(P, Q, form=form)
        assert loss.item() == 0.0 and loss.requires_grad
        loss.backward()
        assert torch.count_nonzero(P.grad) == 0
        assert naive_pixel_contrastive_loss(P, Q, form=form).item() == 0.0
    with pytest.raises(ValueError, match="expected"):
        pixel_contrastive_loss(unit(3, 4, 0), unit(3, 5, 0))


@pytest.mark.parametrize("form", LOSS_FORMS)
def test_batched_equals_a_loop_over_frames(form):
    B, N, M, D = 3, 10, 14, 6
    P = torch.stack([unit(N, D, b) for b in range(B)])
    Q = torch.stack([unit(M, D, 10 + b) for b in range(B)])
    pm = torch.ones(B, N, dtype=torch.bool)
    nm = torch.ones(B, M, dtype=torch.bool)
    pm[1, 6:] = False
    nm[1, 3:] = False
    pm[2, 1:] = False  # one positive: frame 2 contributes nothing
    one = lambda p, q: pixel_contrastive_loss(p, q, 0.05, form)  # noqa: E731
    ref = (one(P[0], Q[0]) + one(P[1, :6], Q[1, :3])) / 2
    out = batched_pixel_contrastive_loss(P, Q, pm, nm, form=form)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    lst = pixel_contrastive_loss_list(
        [P[0], P[1, :6], P[2, :1]], [Q[0], Q[1, :3], Q[2]], 0.05, form
    )
    torch.testing.assert_close(lst, ref, rtol=1e-5, atol=1e-5)
    full = batched_pixel_contrastive_loss(P, Q, form=form)
    ref_full = sum(one(P[b], Q[b]) for b in range(B)) / B
    torch.testing.assert_close(full, ref_full, rtol=1e-5, atol=1e-5)
    # a frame without negatives (an all -inf logsumexp row) must not poison the gradient
    nm2 = nm.clone()
    nm2[2] = False
    pm2 = torch.ones_like(pm)
    Pg = P.clone().requires_grad_()
    loss = batched_pixel_contrastive_loss(Pg, Q, pm2, nm2, form=form)
    loss.backward()
    assert torch.isfinite(Pg.grad).all() and torch.count_nonzero(Pg.grad[2]) == 0
    none_valid = batched_pixel_contrastive_loss(P.requires_grad_(), Q, pm & False, nm, form=form)
    assert none_valid.item() == 0.0 and none_valid.requires_grad


def test_combined_loss_weights():
    t, m = torch.tensor(2.0), torch.tensor(4.0)
    torch.testing.assert_close(combined_loss(t, m), torch.tensor(0.95 * 2 + 0.05 * 4))
    torch.testing.assert_close(combined_loss(t, m, 0.0), t)  # "w/o mask"
    torch.testing.assert_close(combined_loss(t, m, 1.0), m)  # "solely mask"
    torch.testing.assert_close(combined_loss(t, None), torch.tensor(0.95 * 2))
    torch.testing.assert_close(combined_loss(t, None, 1.0), torch.tensor(0.0))
    with pytest.raises(ValueError, match="mask_weight"):
        combined_loss(t, m, 1.5)


def test_loss_prefers_separated_features():
    # positives clustered away from negatives score lower than mixed ones
    P = F.normalize(torch.tensor([[1.0, 0.1], [1.0, -0.1], [1.0, 0.0]]), dim=1)
    Q = F.normalize(torch.tensor([[-1.0, 0.2], [-1.0, -0.2]]), dim=1)
    assert pixel_contrastive_loss(P, Q) < pixel_contrastive_loss(P, torch.cat([Q, P[:1]]))
