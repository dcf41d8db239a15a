"""Vectorised pixel contrastive loss against the naive triple loop.

    .venv/bin/python benchmarks/loss_speed.py [--positives 256] [--negatives 1024]
        [--naive-positives 12] [--threads 1]

The naive loop at 256 x 1024 is N(N-1)M = 67M Python-level dot products (minutes), so
it is timed on ``--naive-positives`` anchors against all negatives and extrapolated by
the pair count N(N-1): its cost per ordered pair is constant (one pass over the M
negatives), so the extrapolation is linear and exact up to timing noise. Both are
measured in the same run; the result is printed as a ratio.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F  # noqa: N812

from vstrong.losses import naive_pixel_contrastive_loss, pixel_contrastive_loss


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--positives", type=int, default=256)
    ap.add_argument("--negatives", type=int, default=1024)
    ap.add_argument("--dim", type=int, default=64)
    ap.add_argument("--naive-positives", type=int, default=12)
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (1: steadiest on a shared 2-core machine)",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    N, M, D = args.positives, args.negatives, args.dim
    P = F.normalize(torch.randn(N, D, generator=g), dim=1)
    Q = F.normalize(torch.randn(M, D, generator=g), dim=1)

    for _ in range(3):
        pixel_contrastive_loss(P, Q)
    t_fast = best_of(lambda: pixel_contrastive_loss(P, Q), 20)
    Pg = P.clone().requires_grad_()
    t_fast_bw = best_of(lambda: pixel_contrastive_loss(Pg, Q).backward(), 10)

    n = min(args.naive_positives, N)
    Ps = P[:n]
    with torch.no_grad():
        t_naive_sub = best_of(lambda: naive_pixel_contrastive_loss(Ps, Q), 1)
        # correctness on the subset, in the same run
        diff = abs(
            float(naive_pixel_contrastive_loss(Ps, Q)) - float(pixel_contrastive_loss(Ps, Q))
        )
    t_naive = t_naive_sub * (N * (N - 1)) / (n * (n - 1))

    print(
        f"pixel contrastive loss, {N} positives x {M} negatives, D={D}, "
        f"torch threads={args.threads}"
    )
    print(f"  vectorised forward          {t_fast * 1e3:10.3f} ms")
    print(f"  vectorised forward+backward {t_fast_bw * 1e3:10.3f} ms")
    print(
        f"  naive loop, measured on {n} positives x {M} negatives: {t_naive_sub:.2f} s "
        f"(|naive - vectorised| = {diff:.1e})"
    )
    print(f"  naive loop, extrapolated to {N} x {M} by pair count: {t_naive:.1f} s")
    print(f"  speed-up (forward): {t_naive / t_fast:,.0f}x  (target >= 50x)")


if __name__ == "__main__":
    main()
