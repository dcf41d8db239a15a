"""Naive exact reference for the footprint check: clip the body rectangle against each
lethal cell square (Sutherland-Hodgman) and call it a hit when the overlap area > 0."""

from __future__ import annotations

import math

import numpy as np


def _clip(poly, x_lo, x_hi, y_lo, y_hi):
    def clip_edge(pts, inside, cross):
        out = []
        for i in range(len(pts)):
            p, q = pts[i - 1], pts[i]
            if inside(q):
                if not inside(p):
                    out.append(cross(p, q))
                out.append(q)
            elif inside(p):
                out.append(cross(p, q))
        return out

    def at_x(x0):
        return lambda p, q: (x0, p[1] + (q[1] - p[1]) * (x0 - p[0]) / (q[0] - p[0]))

    def at_y(y0):
        return lambda p, q: (p[0] + (q[0] - p[0]) * (y0 - p[1]) / (q[1] - p[1]), y0)

    pts = list(poly)
    for inside, cross in (
        (lambda p: p[0] >= x_lo, at_x(x_lo)),
        (lambda p: p[0] <= x_hi, at_x(x_hi)),
        (lambda p: p[1] >= y_lo, at_y(y_lo)),
        (lambda p: p[1] <= y_hi, at_y(y_hi)),
    ):
        pts = clip_edge(pts, inside, cross)
        if not pts:
            return []
    return pts


def _area(pts):
    return 0.5 * abs(
        sum(pts[i - 1][0] * pts[i][1] - pts[i][0] * pts[i - 1][1] for i in range(len(pts)))
    )


def rect_hits_cell(pose, lethal, grid, length, width, rear_overhang) -> bool:
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [
        (-rear_overhang, -width / 2),
        (length - rear_overhang, -width / 2),
        (length - rear_overhang, width / 2),
        (-rear_overhang, width / 2),
    ]
    poly = [(x + c * u - s * v, y + s * u + c * v) for u, v in corners]
    res = grid.resolution
    for r, col in np.argwhere(lethal):
        x_lo = grid.origin[0] + col * res
        y_lo = grid.origin[1] + r * res
        clipped = _clip(poly, x_lo, x_lo + res, y_lo, y_lo + res)
        if len(clipped) >= 3 and _area(clipped) > 1e-12:
            return True
    return False
