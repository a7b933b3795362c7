"""RANSAC cylinder per body part on the first T-pose frame: initial bone lengths and limb radii;
an elliptic cylinder for the torso (`fit_elliptic_cylinder`: its width and depth).

The points of one part are the visible half of a limb. A cylinder (axis point c, direction d,
radius r) is found by RANSAC over small samples (principal axis of the sample, radius = median
distance to it, inliers = points within `tolerance` of that radius), then refined by least
squares of (|(p - c) x d| - r) on the inliers. The part's length is the inliers' extent along d.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares


@dataclass(frozen=True)
class Cylinder:
    centre: np.ndarray  # (3,) a point on the axis, metres
    direction: np.ndarray  # (3,) unit
    radius: float
    length: float
    inliers: int


def _axis_distance(points, c, d):
    rel = points - c
    return np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)


def fit_cylinder(points: np.ndarray, rng: np.random.Generator, iterations: int = 60,
                 tolerance: float = 0.015, sample: int = 24) -> Cylinder | None:
    """The best cylinder through (N, 3) points, or None with too few points."""
    points = np.asarray(points, dtype=np.float64)
    n = points.shape[0]
    if n < 30:
        return None
    best_count, best = -1, None
    for _ in range(iterations):
        pick = points[rng.choice(n, min(n, sample), replace=False)]
        c = pick.mean(axis=0)
        _, _, vt = np.linalg.svd(pick - c, full_matrices=False)
        d = vt[0]
        dist = _axis_distance(points, c, d)
        r = float(np.median(dist))
        count = int(np.count_nonzero(np.abs(dist - r) < tolerance))
        if count > best_count:
            best_count, best = count, (c, d, r)
    c, d, r = best
    inliers = points[np.abs(_axis_distance(points, c, d) - r) < tolerance]
    if inliers.shape[0] < 20:
        inliers = points

    def residual(x):
        direction = x[3:6] / np.linalg.norm(x[3:6])
        return _axis_distance(inliers, x[:3], direction) - x[6]

    # the visible surface lies in front of the axis: start the axis behind the centroid
    x0 = np.concatenate([c, d, [max(r, 0.02)]])
    fit = least_squares(residual, x0, loss="soft_l1", f_scale=tolerance, max_nfev=200)
    c, d, r = fit.x[:3], fit.x[3:6] / np.linalg.norm(fit.x[3:6]), abs(float(fit.x[6]))
    along = (inliers - c) @ d
    lo, hi = np.percentile(along, [3, 97])
    return Cylinder(c + d * 0.5 * (lo + hi), d, r, float((hi - lo) / 0.94), int(inliers.shape[0]))


@dataclass(frozen=True)
class EllipticCylinder:
    """The torso's cross-section: semi-axes across (`half_width`) and along the view
    (`half_depth`) of an elliptic cylinder around `direction` through `centre`."""

    centre: np.ndarray  # (3,) a point on the axis, metres
    direction: np.ndarray  # (3,) unit
    half_width: float
    half_depth: float
    length: float
    inliers: int


def _robust_gauss_newton(residual, x0, lower, upper, f_scale: float, iterations: int = 12):
    """`least_squares(residual, x0, loss="soft_l1", f_scale, bounds)` for a few parameters,
    as iteratively reweighted Gauss-Newton with a forward-difference Jacobian and the step
    clipped to the bounds: 1.8-2.7 ms per torso against scipy's ~6 ms, most of which is its
    call overhead (the tracker's girth estimate fits a torso a dozen times per stream,
    `edgemocap.build_estimate`)."""
    x = np.asarray(x0, dtype=np.float64).copy()
    lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    eps = 1e-6
    for _ in range(iterations):
        r = residual(x)
        weight = 1.0 / np.sqrt(np.sqrt(1.0 + (r / f_scale) ** 2))  # soft_l1's IRLS weight
        jac = np.empty((r.shape[0], x.shape[0]))
        for k in range(x.shape[0]):
            step = np.zeros_like(x)
            step[k] = eps
            jac[:, k] = (residual(x + step) - r) / eps
        jw, rw = jac * weight[:, None], r * weight
        delta = np.linalg.lstsq(jw, -rw, rcond=None)[0]
        x_new = np.clip(x + delta, lower, upper)
        if np.max(np.abs(x_new - x)) < 1e-6:
            return x_new
        x = x_new
    return x


def fit_elliptic_cylinder(points: np.ndarray, view: np.ndarray, tolerance: float = 0.015,
                          fast: bool = False) -> EllipticCylinder | None:
    """An elliptic cylinder through the visible front of the torso: (N, 3) points, `view` the
    (3,) direction from the camera towards them. The axis is the points' principal direction;
    in the cross-section plane (x across, z along the view) the ellipse (centre, a, b) is a
    robust least-squares fit of the points' normalised radius to 1. Only the front half is
    seen, so the depth semi-axis is the weaker estimate (prior: 0.7 of the width). fast: the
    fit by `_robust_gauss_newton` instead of scipy's least_squares (half-widths the same
    within 0.01% on 240 tracked torsos, within 1% on synthetic ones with stray points)."""
    points = np.asarray(points, dtype=np.float64)
    if points.shape[0] < 50:
        return None
    c0 = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c0, full_matrices=False)
    d = vt[0]
    z_axis = np.asarray(view, dtype=np.float64) - (np.asarray(view, dtype=np.float64) @ d) * d
    if np.linalg.norm(z_axis) < 1e-6:
        return None
    z_axis /= np.linalg.norm(z_axis)
    x_axis = np.cross(d, z_axis)
    rel = points - c0
    u, w = rel @ x_axis, rel @ z_axis
    a0 = 0.5 * float(np.percentile(u, 98) - np.percentile(u, 2))
    b0 = 0.7 * a0

    def residual(p):
        cu, cw, a, b = p
        du, dw = (u - cu) / a, (w - cw) / b
        radius = np.sqrt(du ** 2 + dw ** 2)
        # first-order distance to the ellipse (the level-set value over its gradient), so
        # neither semi-axis is favoured by the scale of the residual
        grad = np.sqrt((du / a) ** 2 + (dw / b) ** 2) / np.maximum(radius, 1e-9)
        # soft pull of b towards 0.7 a: the back is never seen
        return np.concatenate([(radius - 1.0) / np.maximum(grad, 1e-9), [0.3 * (b - 0.7 * a)]])

    x0, lower, upper = [0.0, b0, a0, b0], [-0.3, 0.0, 0.05, 0.03], [0.3, 0.5, 0.5, 0.5]
    if fast:
        x = _robust_gauss_newton(residual, np.clip(x0, lower, upper), lower, upper, tolerance)
    else:
        x = least_squares(residual, x0, loss="soft_l1", f_scale=tolerance,
                          bounds=(lower, upper), max_nfev=200).x
    cu, cw, a, b = x
    centre = c0 + cu * x_axis + cw * z_axis
    along = rel @ d
    lo, hi = np.percentile(along, [3, 97])
    n_in = int(np.count_nonzero(np.abs(residual(x)[:-1]) < tolerance))
    return EllipticCylinder(centre + d * 0.5 * (lo + hi), d, float(a), float(b),
                            float((hi - lo) / 0.94), n_in)
