"""Pinhole camera with optional radial-tangential (OpenCV / ROS "plumb_bob") distortion.

Camera frame: OpenCV convention, x right, y down, z forward (optical axis). Pixel
coordinates ``uv`` are (u = column, v = row) with the centre of the top-left pixel at
(0, 0), so pixel (row r, column c) covers u in [c - 0.5, c + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.floating]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Intrinsics and image size of a pinhole camera."""

    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    fx: float
    """Focal length along u, pixels."""
    fy: float
    """Focal length along v, pixels."""
    cx: float
    """Principal point u, pixels."""
    cy: float
    """Principal point v, pixels."""
    distortion: tuple[float, ...] = field(default_factory=tuple)
    """Radial-tangential coefficients (k1, k2, p1, p2[, k3]); empty for none."""

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if len(self.distortion) not in (0, 4, 5):
            raise ValueError(
                "distortion needs 4 or 5 coefficients (k1 k2 p1 p2 [k3]), "
                f"got {len(self.distortion)}"
            )

    @property
    def K(self) -> FloatArray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return (self.width, self.height)

    @property
    def has_distortion(self) -> bool:
        return any(c != 0 for c in self.distortion)

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera with its image resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        # Pixel centres map as u' = (u + 0.5) * s - 0.5.
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )


def _coeffs(distortion: ArrayLike | None) -> tuple[float, float, float, float, float]:
    d = [] if distortion is None else [float(c) for c in np.asarray(distortion).ravel()]
    d = d + [0.0] * (5 - len(d))
    return d[0], d[1], d[2], d[3], d[4]


def distort_normalised(xy: ArrayLike, distortion: ArrayLike | None) -> FloatArray:
    """Apply radial-tangential distortion to normalised image coordinates.

    Args:
        xy: (..., 2) undistorted normalised coordinates (X/Z, Y/Z).
        distortion: (k1, k2, p1, p2[, k3]) or None.

    Returns:
        (..., 2) distorted normalised coordinates.
    """
    xy = np.asarray(xy, dtype=np.float64)
    k1, k2, p1, p2, k3 = _coeffs(distortion)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort_normalised(
    xy_distorted: ArrayLike, distortion: ArrayLike | None, iterations: int = 20
) -> FloatArray:
    """Invert :func:`distort_normalised` by fixed-point iteration (as OpenCV does).

    Args:
        xy_distorted: (..., 2) distorted normalised coordinates.
        distortion: (k1, k2, p1, p2[, k3]) or None.
        iterations: fixed-point steps; 20 reaches ~1e-10 for typical lenses.

    Returns:
        (..., 2) undistorted normalised coordinates.
    """
    xy_d = np.asarray(xy_distorted, dtype=np.float64)
    k1, k2, p1, p2, k3 = _coeffs(distortion)
    if not any((k1, k2, p1, p2, k3)):
        return xy_d.copy()
    x, y = xy_d[..., 0].copy(), xy_d[..., 1].copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x = (xy_d[..., 0] - dx) / radial
        y = (xy_d[..., 1] - dy) / radial
    return np.stack([x, y], axis=-1)


def max_monotonic_radius(distortion: ArrayLike | None, limit: float = 10.0) -> float:
    """Largest normalised radius up to which the radial distortion is increasing.

    Beyond it the lens model folds back, and points far outside the field of view can
    project into the image; :func:`project` treats them as invalid.
    """
    k1, k2, _, _, k3 = _coeffs(distortion)
    r = np.linspace(0.0, limit, 20001)
    r2 = r * r
    derivative = 1 + 3 * k1 * r2 + 5 * k2 * r2 * r2 + 7 * k3 * r2 * r2 * r2
    bad = np.nonzero(derivative <= 0)[0]
    return float(limit if bad.size == 0 else r[bad[0]])


def project(
    points_camera: ArrayLike,
    K: ArrayLike,
    image_size: tuple[int, int],
    distortion: ArrayLike | None = None,
    min_depth: float = 1e-6,
) -> tuple[FloatArray, BoolArray]:
    """Project camera-frame points to pixel coordinates.

    Args:
        points_camera: (..., 3) points in the camera frame (z forward).
        K: (3, 3) intrinsic matrix.
        image_size: (width, height) in pixels.
        distortion: optional (k1, k2, p1, p2[, k3]).
        min_depth: points with z <= min_depth are behind (or on) the camera.

    Returns:
        uv: (..., 2) pixel coordinates (NaN where z <= min_depth).
        valid: (...,) True where the point is in front of the camera, inside the
            distortion model's monotonic range, and its pixel lies inside the image
            (-0.5 <= u < width - 0.5, same for v), i.e. it rounds to an existing pixel.
    """
    p = np.asarray(points_camera, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    width, height = image_size
    z = p[..., 2]
    front = z > min_depth
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = p[..., :2] / np.where(front, z, np.nan)[..., None]
    in_model = np.ones(z.shape, dtype=bool)
    if distortion is not None and any(c != 0 for c in np.asarray(distortion).ravel()):
        r_max = max_monotonic_radius(distortion)
        with np.errstate(invalid="ignore"):
            in_model = np.linalg.norm(xy, axis=-1) < r_max
        xy = distort_normalised(xy, distortion)
    u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    uv = np.stack([u, v], axis=-1)
    with np.errstate(invalid="ignore"):
        inside = (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    valid = front & in_model & inside
    return uv, valid


def pixel_grid(width: int, height: int) -> FloatArray:
    """(H, W, 2) pixel-centre coordinates (u, v)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([u, v], axis=-1)


def pixel_rays(uv: ArrayLike, K: ArrayLike, distortion: ArrayLike | None = None) -> FloatArray:
    """Camera-frame ray directions with z = 1 for pixel coordinates.

    Args:
        uv: (..., 2) pixel coordinates.
        K: (3, 3) intrinsics.
        distortion: optional (k1, k2, p1, p2[, k3]); the pixels are undistorted first.

    Returns:
        (..., 3) rays (x, y, 1).
    """
    uv = np.asarray(uv, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    xy = undistort_normalised(np.stack([x, y], axis=-1), distortion)
    return np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], axis=-1)


def unproject(depth: ArrayLike, K: ArrayLike, distortion: ArrayLike | None = None) -> FloatArray:
    """Camera-frame points of every pixel of a depth map.

    Depth is the z coordinate (distance along the optical axis), as stereo and
    rasterisers produce it, not the range along the ray.

    Args:
        depth: (H, W) depth in metres; NaN (or <= 0) for unknown.
        K: (3, 3) intrinsics.
        distortion: optional (k1, k2, p1, p2[, k3]).

    Returns:
        (H, W, 3) points; NaN where the depth is unknown.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    h, w = depth.shape
    rays = pixel_rays(pixel_grid(w, h), K, distortion)
    d = np.where(depth > 0, depth, np.nan)
    return rays * d[..., None]
