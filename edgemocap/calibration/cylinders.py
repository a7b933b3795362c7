"""RANSAC cylinder per body part on the first T-pose frame: initial bone lengths and limb radii.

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
