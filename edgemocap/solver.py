"""Step 7: the MAP pose by Levenberg-Marquardt.

    E(q) = lambda1 || (P_B P_B^T - I) scale (q - q_mean) ||^2          local prior
         + lambda2 sum_i log(1 + |f_i(q; s, v) - a_i|^2 / (2 sigma^2))  markers (Lorentzian)
         + lambda3 || scale (q - 2 q_-1 + q_-2) ||^2                    smoothness
         [+ w_d sum_j log(1 + (n_j . (s_j(q) - p_j))^2 / (2 sigma_d^2))  depth points]

f: forward kinematics of the 15 marker anchors (`PointKinematics` kernels, analytic Jacobian);
missing markers are left out of the sum. The bracketed term is the depth term of
`edgemocap.depth_term` (`SurfacePoints`: depth points p_j matched to body-surface points s_j,
which ride on their bones like marker anchors, normals n_j), present when `solve` is given
it. `scale` is the unit choice of `edgemocap.prior` (root translation divided by
translation_scale_m = 0.5 m, angles in radians); the prior term is written q^T W q with
W = diag(scale) (I - P P^T) diag(scale) (`LocalPoseModel.prior_matrix`).

Robust term: iteratively reweighted least squares. With s_i = |e_i|^2, the exact gradient of
log(1 + s_i / 2 sigma^2) is w_i J_i^T e_i with w_i = 2 / (2 sigma^2 + s_i); the Hessian is
approximated by w_i J_i^T J_i (the exact Gauss-Newton of the Lorentzian adds a term in
rho'' < 0 that can make the normal matrix indefinite). J^T J is accumulated directly from the
(15, 3, 36) Jacobian, no residual matrix is formed; the depth points' rows are summed per bone
in 6 x 6 form and mapped through the bone's dof columns once (`_depth_normal_equations`), so a
point costs a 6 x 6 update and no Jacobian of its own (900 points, 3 linearisations: 0.78 ->
0.18 ms a solve on this machine, the same poses to 1e-13).

LM: solve (H + mu diag(H)) delta = -g by Cholesky (float64, 36 x 36) over the free dofs (a dof
at a joint limit whose descent direction points outside is held: projected Newton active set),
project q + delta onto the limits, accept if E decreases (mu / 3) else mu * 4 and retry; stop
when the relative decrease is below `tolerance` or the step is tiny. `n_iterations` counts the
linearisations (Jacobian evaluations). The whole loop is one Numba kernel. The limits are the
ASF's (`pose_limits`); the tracker's are widened to its database's range, where CMU's captures
leave their ASF's, and hold the dofs the database never moves (`database_limits`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np

from edgemocap._numba import jit
from edgemocap.markerset import anchor_points
from edgemocap.prior import LocalPoseModel, pose_scale
from edgemocap.skeleton.kinematics import KinematicModel, PointSet, _place_on_bone, _points_one, ancestor_table
from edgemocap.skeleton.pose import N_DOF, pose_limits
from edgemocap.skeleton.skeleton import Skeleton

# The paper's weights are 0.2, 5, 1 (prior, markers, smoothness) in units the extracted text
# does not give. With metres / radians and sigma = 0.05 m the marker term outweighs the prior by
# so much that the solve is plain IK on noisy markers (9.5 deg body-angle error with 1.5 cm
# noise on the tuning motions). lambda_prior = 5 lowers that to 5.9 deg (with K_GRID (20, 30),
# B_MAX 5), at a cost on noise-free markers of poses the database lacks (2.8 -> 3.9 deg, the
# dance motion); 20 is slightly better on noise (5.7) and worse on clean (4.5). A larger
# lambda_smooth alone makes it worse (with lambda_prior 0.2: 11.8 deg at 10, 22.8 at 100: the
# constant-velocity prediction 2 q_-1 - q_-2 amplifies the noise of the previous estimates);
# 0 is worse than 1 (7.0 vs 6.4 deg at lambda_prior 20), so it stays at 1.
# Re-chosen on rendered tracking of the tuning motions (edgemocap eval, heldout.TUNING_MOTIONS,
# 120 frames, after the wide lower-limb kernels and the segmentation merge): lambda_prior 2 /
# 5 / 10 / 20 / 40 gave 8.59 / 7.89 / 7.41 / 7.25 / 7.66 deg (MPJPE 52 / 51 / 48 / 48 / 54 mm);
# 20 is best on 6 of 7 motions (the dance is better at 10). lambda_smooth 0.3 / 1 / 3 at 20:
# 7.37 / 7.25 / 7.29 deg.
# The Lorentzian's sigma: the paper's 0.05 m lets a marker 10-20 cm off still pull hard, and
# ours are often that far off (on the tuning runs, when a fitted lower-leg point is more than
# 10 cm from the truth its marker is too in ~90% of cases). Halved, with lambda_markers scaled
# by (0.025 / 0.05)^2 so a well-placed marker weighs what it did (5 / sigma^2 kept), on the
# tuning motions (14 x 120 frames, treadmill; MPJPE mm / angle deg / mAP %): sigma 0.05
# 43.09 / 7.13 / 93.07; 0.035 42.08 / 7.05 / 93.11; 0.03 41.81 / 7.01 / 92.99; 0.025 41.46 /
# 6.94 / 93.00; 0.018 42.89 / 6.98 / 92.41; at 0.025 lambda_markers 0.9 / 1.7: 42.06 / 41.80,
# lambda_prior 10 / 30: 41.60 / 42.07, lambda_smooth 2: 41.69. Turning at 90 deg/s 72.7 ->
# 64.7 mm, crossing the room 68.8 -> 67.7 mm. The KNN keeps the paper's 0.05 (`knn.SIGMA_M`).
LAMBDA_PRIOR = 10.0  # 20 until the smoothness weight 8 (below)
# The prior along its subspace too (`LocalPoseModel.prior_matrix`, `edgemocap.prior` module
# doc; 0 = the paper's term only, 1 = probabilistic PCA). Tuning motions, treadmill, one seed
# (angle deg / MPJPE mm / mAP %): 0: 6.47 / 37.27 / 94.29; 0.5: 6.38 / 37.12 / 94.38; 1: 6.29 /
# 36.86 / 94.45; 2: 6.21 / 37.16 / 94.34 (b_max 7 with 1: 6.52 / 37.39); true markers
# (`--feed anchors`) 4.64 / 14.83 -> 4.41 / 14.55 at 1, 4.43 / 15.31 at 4, 4.61 / 16.38 at 15.
# Three seeds, the four scenes (treadmill / turning 90 deg/s / crossing the room / back start,
# 42 runs each), 0 -> 1: 6.51 / 37.55 / 94.21 -> 6.26 / 36.68 / 94.49; 8.22 / 58.87 / 87.84
# -> 7.73 / 56.89 / 88.34; 8.21 / 61.36 / 81.57 -> 7.80 / 61.75 / 81.34; 8.19 / 59.21 / 87.60
# -> 7.78 / 59.90 / 87.92: the angles 0.25-0.5 deg better everywhere, positions mixed.
# The other weights re-checked with it (tuning treadmill, one seed, against 6.29 / 36.86):
# lambda_prior 12 / 30: 6.34 / 37.01, 6.26 / 37.29; lambda_smooth 0.5 / 2: 6.27 / 37.00, 6.27 /
# 36.69 (three seeds at 2: treadmill 6.31 / 37.18 against 6.26 / 36.68); prior.K_GRID (20, 30,
# 50) / (30, 50): 6.26 / 36.94, 6.37 / 37.05: all kept.
# lambda_smooth re-chosen with the depth term of up to ten rounds (whose fit to ~960 depth points
# holds each frame's pose far better than the markers did when 1 was chosen, so the constant-
# velocity prediction is no longer built from noisy poses). Tuning motions (heldout.TUNING_MOTIONS
# + TUNING_MOTIONS_2, 120 frames, three seeds; deg / MPJPE mm / mAP %; treadmill, crossing the
# room, turning 90 deg/s, back start, random builds): 1: 2.68 / 10.9 / 99.3, 3.68 / 19.1 / 90.1,
# 3.29 / 15.6 / 97.9, 3.54 / 17.2 / 97.6, 3.29 / 17.3 / 98.9; 2: 2.64 / 10.7, 3.51 / 18.4 (two
# scenes); 4: 2.60 / 10.5 / 99.4, 3.51 / 18.3 / 90.2, 3.20 / 15.0 / 97.9, 3.53 / 18.0 / 97.6,
# 3.22 / 17.5 / 98.8; 8: 2.58 / 10.2 / 99.4, 3.55 / 18.4 / 90.0, 3.21 / 14.9 / 98.0, 3.48 / 17.5
# / 97.6, 3.18 / 16.9 / 99.0 (on the treadmill 13 of the 14 motions better than at 1, the dance
# 05_12 3.96 -> 4.07); 16: 2.57 / 10.1, 3.55 / 18.1 (two scenes): 8, where it levels off.
# (0.5 on the treadmill: 2.70 / 11.1.)
# Re-tried at the joint limits of `database_limits`, 12 against 8 (tuning, three seeds, the five
# scenes of LAMBDA_MARKERS below): 1.52 / 7.2 / 99.7, 2.75 / 15.3 / 90.3, 2.35 / 11.6 / 98.2,
# 2.47 / 13.7 / 97.5, 2.40 / 14.4 / 99.4 against 1.54 / 7.4 / 99.7, 2.79 / 16.2 / 90.1, 2.17 /
# 11.2 / 98.5, 2.48 / 14.1 / 97.5, 2.41 / 14.6 / 99.3: turning 0.18 deg worse, 8 kept.
# lambda_prior re-chosen with it (the same runs, smoothness 8): 20 (before) as above; on the
# treadmill 2.5 / 5 / 10 / 40: 2.54 / 9.9, 2.40 / 9.7, 2.40 / 9.7, 2.93 / 11.4; all five
# scenes at 10: 2.40 / 9.7 / 99.4, 3.50 / 18.3 / 90.1, 3.02 / 13.8 / 98.3, 3.45 / 18.3 / 97.4,
# 3.09 / 16.3 / 99.1 (the back start's MPJPE 0.8 mm worse, the rest better); at 5: 2.40 / 9.7 /
# 99.4, 3.67 / 19.2 / 89.9, 3.13 / 14.0 / 98.2, 3.60 / 18.8 / 97.0, 3.22 / 16.7 / 98.9: 10.
# Re-checked at the depth weight 1080 and the markers' 0.5 (below; two scenes, treadmill and
# turning, against 2.11 / 8.2 and 2.75 / 12.0): 5: 2.12 / 8.1, 2.83 / 12.0; 20: 2.24 / 8.7,
# 2.84 / 12.8: 10 kept.
PRIOR_SUBSPACE_WEIGHT = 1.0
# lambda_markers 1.25 (the 5 of the paper at sigma 0.025) until the depth term's weight was
# re-chosen at the smoothness 8 and prior 10 above: 0.5 with the depth weight 1080 (`depth_term`
# module doc has the runs: 0.8 / 0.5 / 0.3 there; 0.5 against 0.8 better in four of the five
# scenes, against 0.3 in three).
# Re-tried at the joint limits of `database_limits` (tuning, three seeds, deg / MPJPE mm / mAP %;
# treadmill, crossing the room, turning 90 deg/s, back start, random builds): 0.5 (shipped)
# 1.54 / 7.4 / 99.7, 2.79 / 16.2 / 90.1, 2.17 / 11.2 / 98.5, 2.48 / 14.1 / 97.5, 2.41 / 14.6 /
# 99.3; 0.4 1.51 / 7.2 / 99.7, 2.75 / 15.9 / 90.2, 2.12 / 10.6 / 98.6, 2.51 / 14.3 / 97.6, 2.39
# / 14.5 / 99.3; 0.3 1.51 / 7.1 / 99.8, 2.67 / 15.3 / 90.4, 2.13 / 11.0 / 98.5, 2.49 / 14.4 /
# 97.5, 2.44 / 15.0 / 99.2; 0.2 1.51 / 7.1 / 99.7, 2.65 / 14.9 / 90.4, 2.20 / 11.2 / 98.4, 2.41
# / 13.7 / 97.7, 2.41 / 14.6 / 99.3 (the feet's pitch gains most: lfoot.rx 3.52 -> 3.29 at
# 0.3). 0.4, better in four scenes of five, then held out (three seeds, against 0.5 re-run):
# treadmill 1.69 / 8.6 -> 1.63 / 8.3, but turning 2.09 / 10.5 -> 2.13 / 10.7, crossing the
# room 16.5 -> 16.7 mm, random builds with the true build 1.84 -> 1.96 deg (the calibrated
# 2.04 -> 2.07, the estimated 2.61 / 18.1 -> 2.60 / 17.7): within the noise of such choices,
# not shipped.
LAMBDA_MARKERS = 0.5
LAMBDA_SMOOTH = 8.0
SIGMA_M = 0.025


@dataclass(frozen=True)
class SolverParams:
    """lambda_*: the weights of E (paper: 0.2, 5, 1; here 10, 0.5, 8 with sigma 0.025 m for the
    paper's 0.05, see LAMBDA_PRIOR, LAMBDA_SMOOTH and SIGMA_M).
    prior_subspace_weight: the prior's pull along the local subspace towards the neighbours'
    mean, relative to probabilistic PCA (`LocalPoseModel.prior_matrix`; 0: the paper's term).
    use_prior / use_smooth switch terms off
    (ablation: markers only = IK; markers + prior; all three). max_iterations caps the
    linearisations per frame; LM stops when the energy decrease is below tolerance * E or below
    tolerance_abs (E units: 1e-3 is about 0.3 mm of error on every marker)."""

    lambda_prior: float = LAMBDA_PRIOR
    prior_subspace_weight: float = PRIOR_SUBSPACE_WEIGHT
    lambda_markers: float = LAMBDA_MARKERS
    lambda_smooth: float = LAMBDA_SMOOTH
    sigma_m: float = SIGMA_M
    use_prior: bool = True
    use_smooth: bool = True
    use_limits: bool = True
    max_iterations: int = 10
    tolerance: float = 5e-4
    tolerance_abs: float = 1e-3
    initial_damping: float = 1e-3
    translation_scale_m: float = 0.5

    def __post_init__(self):
        for name in ("lambda_prior", "prior_subspace_weight", "lambda_markers", "lambda_smooth"):
            if getattr(self, name) < 0:
                raise ValueError(f"SolverParams.{name} must be >= 0")
        if self.sigma_m <= 0 or self.translation_scale_m <= 0:
            raise ValueError("SolverParams.sigma_m and translation_scale_m must be > 0")
        if self.max_iterations < 1:
            raise ValueError("SolverParams.max_iterations must be >= 1")


class SurfacePoints(NamedTuple):
    """The depth term's data (`edgemocap.depth_term`), in the frame of q: depth point j, target
    (D, 3), matched to the body surface point on bone[j] at rest-frame offset[j] (D, 3), where the
    surface normal was normal[j] (D, 3, unit). E gains, per point,
    weight * log(1 + (normal . (s_j(q) - target))^2 / (2 sigma_m^2))."""

    bone: np.ndarray
    offset: np.ndarray
    target: np.ndarray
    normal: np.ndarray
    weight: float
    sigma_m: float


@dataclass(frozen=True)
class SolveResult:
    """pose (36,) float64; energy E at the pose; n_iterations linearisations; converged: stopped
    by the tolerance; marker_error (15 + extra,) metres |f_i(q) - a_i| (NaN for missing
    markers), computed when first read: a tracked frame solves up to 11 times and reads it once."""

    pose: np.ndarray
    energy: float
    n_iterations: int
    converged: bool
    _errors: Callable[[], np.ndarray] = field(repr=False, compare=False)

    @cached_property
    def marker_error(self) -> np.ndarray:
        return self._errors()


# ---------------------------------------------------------------------------------------------
# kernels


@jit
def _energy_terms(q, points, observed, present, two_sigma2, lam_m, use_prior, lam_p, prior_w,
                  prior_mean, use_smooth, lam_s, pred, scale2, targets, normals, lam_d,
                  two_sigma2_d, surf_points):
    # depth points, point-to-plane: the logs of 8 points' factors as one log of their product
    # (a log costs ~20 multiplies; a factor is 1 + r^2 / 2 sigma^2 < 1e6 for r < 20 m)
    log_sum = 0.0
    product = 1.0
    for j in range(targets.shape[0]):
        r = 0.0
        for k in range(3):
            r += normals[j, k] * (surf_points[j, k] - targets[j, k])
        product *= 1.0 + r * r / two_sigma2_d
        if j % 8 == 7:
            log_sum += np.log(product)
            product = 1.0
    e = lam_d * (log_sum + np.log(product))
    n_m = observed.shape[0]
    for i in range(n_m):
        if present[i, 0] + present[i, 1] + present[i, 2] > 0.0:
            s = 0.0
            for k in range(3):
                d = points[i, k] - observed[i, k]
                s += present[i, k] * d * d
            e += lam_m * np.log(1.0 + s / two_sigma2)
    n = q.shape[0]
    if use_prior:
        for a in range(n):
            da = q[a] - prior_mean[a]
            acc = 0.0
            for b in range(n):
                acc += prior_w[a, b] * (q[b] - prior_mean[b])
            e += lam_p * da * acc
    if use_smooth:
        for a in range(n):
            d = q[a] - pred[a]
            e += lam_s * scale2[a] * d * d
    return e


@jit
def _surface_positions(surf_bone, surf_offset, rot, start, out):
    """World positions of the depth term's surface points (each fixed on its bone) from the
    bone frames `_pose_one` left in rot, start."""
    for j in range(surf_bone.shape[0]):
        _place_on_bone(surf_bone[j], surf_offset[j, 0], surf_offset[j, 1], surf_offset[j, 2],
                       rot, start, out, j)


# `_depth_normal_equations` sums, per bone, sum_j w_j u_j u_j^T (its upper triangle, row by
# row: 21 numbers) and sum_j w_j r_j u_j (6): one flat row of 27
_N_MOMENT = 21
_N_SUMS = 27


@jit
def _depth_normal_equations(surf_points, surf_bone, targets, normals, lam_d, two_sigma2_d,
                            parents, start, axis_world, dof_index, scratch, h, g):
    """Adds the depth points' IRLS rows to h's upper triangle and to g.

    A surface point s on bone b moves rigidly with it: over a rotation dof of world axis w
    through c its point-to-plane row is n . (w x (s - c)) = [w; c x w] . [s x n; n], over a
    root translation e_k it is [0; e_k] . [s x n; n]. With u_j = [s_j x n_j; n_j], a dof's
    column B_i (its twist) and S_a = sum_j w_j u_j u_j^T over the points of a's subtree (the
    points a dof of bone a moves), dofs i of bone a and k of a or an ancestor of it add
    B_i^T S_a B_k to h, and i adds B_i^T sum_j w_j r_j u_j to g: a 6 x 6 update per point and
    one small product per pair of dofs on a chain, not a 36 x 36 update per point, which is
    what lets the term take many points (`DepthTermParams.n_points`)."""
    sums, moment, cols, idx, first, moment_cols = scratch
    n_bones = start.shape[0]
    for b in range(n_bones):
        for a in range(_N_SUMS):
            sums[b, a] = 0.0
    for j in range(targets.shape[0]):  # written out: as loops over the triangle, a quarter more
        b = surf_bone[j]
        n0, n1, n2 = normals[j, 0], normals[j, 1], normals[j, 2]
        s0, s1, s2 = surf_points[j, 0], surf_points[j, 1], surf_points[j, 2]
        r = n0 * (s0 - targets[j, 0]) + n1 * (s1 - targets[j, 1]) + n2 * (s2 - targets[j, 2])
        w = lam_d * 2.0 / (two_sigma2_d + r * r)
        u0, u1, u2 = s1 * n2 - s2 * n1, s2 * n0 - s0 * n2, s0 * n1 - s1 * n0
        w0, w1, w2, w3, w4, w5 = w * u0, w * u1, w * u2, w * n0, w * n1, w * n2
        row = sums[b]
        row[0] += w0 * u0
        row[1] += w0 * u1
        row[2] += w0 * u2
        row[3] += w0 * n0
        row[4] += w0 * n1
        row[5] += w0 * n2
        row[6] += w1 * u1
        row[7] += w1 * u2
        row[8] += w1 * n0
        row[9] += w1 * n1
        row[10] += w1 * n2
        row[11] += w2 * u2
        row[12] += w2 * n0
        row[13] += w2 * n1
        row[14] += w2 * n2
        row[15] += w3 * n0
        row[16] += w3 * n1
        row[17] += w3 * n2
        row[18] += w4 * n1
        row[19] += w4 * n2
        row[20] += w5 * n2
        row[21] += w0 * r
        row[22] += w1 * r
        row[23] += w2 * r
        row[24] += w3 * r
        row[25] += w4 * r
        row[26] += w5 * r
    for b in range(n_bones - 1, -1, -1):  # subtree sums (parents come before children)
        p = parents[b]
        if p >= 0:
            for a in range(_N_SUMS):
                sums[p, a] += sums[b, a]
    n_cols = 0  # each dof's column once; the root translations count as the root's
    for b in range(n_bones):
        first[b] = n_cols
        if parents[b] < 0:
            for k in range(3):
                for a in range(6):
                    cols[n_cols, a] = 0.0
                cols[n_cols, 3 + k] = 1.0
                idx[n_cols] = k
                n_cols += 1
        c0, c1, c2 = start[b, 0], start[b, 1], start[b, 2]
        for ax in range(3):
            i = dof_index[b, ax]
            if i < 0:
                continue
            w0, w1, w2 = axis_world[b, ax, 0], axis_world[b, ax, 1], axis_world[b, ax, 2]
            cols[n_cols, 0], cols[n_cols, 1], cols[n_cols, 2] = w0, w1, w2
            cols[n_cols, 3], cols[n_cols, 4], cols[n_cols, 5] = c1 * w2 - c2 * w1, \
                c2 * w0 - c0 * w2, c0 * w1 - c1 * w0
            idx[n_cols] = i
            n_cols += 1
    first[n_bones] = n_cols
    for b in range(n_bones):
        row = sums[b]
        if row[15] + row[18] + row[20] <= 0.0:
            continue  # no point in b's subtree (|n| = 1: the trace is the points' weight)
        m = 0
        for a in range(6):  # the symmetric 6 x 6 from its upper triangle
            for c in range(a, 6):
                moment[a, c] = row[m]
                moment[c, a] = row[m]
                m += 1
        for k in range(first[b], first[b + 1]):
            acc = 0.0
            for a in range(6):
                acc += cols[k, a] * row[_N_MOMENT + a]
                t = 0.0
                for c in range(6):
                    t += moment[a, c] * cols[k, c]
                moment_cols[k, a] = t
            g[idx[k]] += acc
            chain = b  # pairs with the dofs of b (each pair once) and of its ancestors
            while chain >= 0:
                last = first[chain + 1] if chain != b else k + 1
                for k2 in range(first[chain], last):
                    t = 0.0
                    for a in range(6):
                        t += cols[k2, a] * moment_cols[k, a]
                    lo, hi = min(idx[k], idx[k2]), max(idx[k], idx[k2])
                    h[lo, hi] += t
                chain = parents[chain]


@jit
def _depth_scratch(n_bones, n_dof):
    """Work arrays of `_depth_normal_equations`: per-bone sums, one bone's 6 x 6, the dof
    columns, their dof indices, each bone's first column, S_a B_i."""
    return (np.empty((n_bones, _N_SUMS)), np.empty((6, 6)), np.empty((n_dof, 6)),
            np.empty(n_dof, np.int64), np.empty(n_bones + 1, np.int64), np.empty((n_dof, 6)))


@jit
def _normal_equations(q, points, jac, observed, present, two_sigma2, lam_m, use_prior, lam_p,
                      prior_w, prior_mean, use_smooth, lam_s, pred, scale2, targets, normals,
                      lam_d, two_sigma2_d, surf_bone, surf_points, parents, start, axis_world,
                      dof_index, scratch, h, g):
    """IRLS normal matrix h (36, 36) and exact gradient g (36,) of E at q (the depth points'
    rows from their bones' frames start, axis_world: `_depth_normal_equations`)."""
    n = q.shape[0]
    for a in range(n):
        g[a] = 0.0
        for b in range(n):
            h[a, b] = 0.0
    n_m = observed.shape[0]
    for i in range(n_m):
        if present[i, 0] + present[i, 1] + present[i, 2] <= 0.0:
            continue
        s = 0.0
        for k in range(3):
            d = points[i, k] - observed[i, k]
            s += present[i, k] * d * d
        w = lam_m * 2.0 / (two_sigma2 + s)
        for k in range(3):
            wk = w * present[i, k]
            if wk == 0.0:
                continue
            r = wk * (points[i, k] - observed[i, k])
            jrow = jac[i, k]
            for a in range(n):
                ja = jrow[a]
                if ja == 0.0:
                    continue
                g[a] += r * ja
                wja = wk * ja
                for b in range(a, n):
                    h[a, b] += wja * jrow[b]
    if targets.shape[0] > 0:
        _depth_normal_equations(surf_points, surf_bone, targets, normals, lam_d, two_sigma2_d,
                                parents, start, axis_world, dof_index, scratch, h, g)
    for a in range(n):
        for b in range(a):
            h[a, b] = h[b, a]
    if use_prior:
        for a in range(n):
            acc = 0.0
            for b in range(n):
                acc += prior_w[a, b] * (q[b] - prior_mean[b])
                h[a, b] += 2.0 * lam_p * prior_w[a, b]
            g[a] += 2.0 * lam_p * acc
    if use_smooth:
        for a in range(n):
            g[a] += 2.0 * lam_s * scale2[a] * (q[a] - pred[a])
            h[a, a] += 2.0 * lam_s * scale2[a]


@jit
def _cholesky_solve(a, rhs, chol, out):
    """Solve a x = rhs for SPD a (n, n) by Cholesky into out; False if not positive definite."""
    n = a.shape[0]
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= chol[j, k] * chol[j, k]
        if s <= 0.0:
            return False
        d = np.sqrt(s)
        chol[j, j] = d
        for i in range(j + 1, n):
            t = a[i, j]
            for k in range(j):
                t -= chol[i, k] * chol[j, k]
            chol[i, j] = t / d
    for i in range(n):
        t = rhs[i]
        for k in range(i):
            t -= chol[i, k] * out[k]
        out[i] = t / chol[i, i]
    for i in range(n - 1, -1, -1):
        t = out[i]
        for k in range(i + 1, n):
            t -= chol[k, i] * out[k]
        out[i] = t / chol[i, i]
    return True


@jit
def _kinematics_scratch(n_bones, n_pts, n_dof):
    """Work arrays of `_points_one`: bone rotations, starts, ends, world axes; points, Jacobian."""
    return (np.empty((n_bones, 3, 3)), np.empty((n_bones, 3)), np.empty((n_bones, 3)),
            np.empty((n_bones, 3, 3)), np.empty((n_pts, 3)), np.empty((n_pts, 3, n_dof)))


@jit
def _lm_solve(q, observed, present, parents, offsets, axes, dof_index, point_bone,
              point_offset, point_blend, ancestors, two_sigma2, lam_m, use_prior, lam_p, prior_w,
              prior_mean, use_smooth, lam_s, pred, scale2, targets, normals, lam_d, two_sigma2_d,
              surf_bone, surf_offset, lower, upper, max_iter, tol, tol_abs, mu0, info):
    """LM in place on q (36,). info <- [linearisations, energy, converged]."""
    n = q.shape[0]
    rot, start, end, axis_world, points, jac = _kinematics_scratch(parents.shape[0],
                                                                   point_bone.shape[0], n)
    h = np.empty((n, n))
    hd = np.empty((n, n))
    lfac = np.empty((n, n))
    g = np.empty(n)
    neg_g = np.empty(n)
    step = np.empty(n)
    trial = np.empty(n)
    fixed = np.zeros(n, dtype=np.bool_)
    surf_points = np.empty((surf_bone.shape[0], 3))
    scratch = _depth_scratch(parents.shape[0], n)
    for a in range(n):
        q[a] = min(max(q[a], lower[a]), upper[a])
    _points_one(q, parents, offsets, axes, dof_index, point_bone, point_offset, point_blend,
                ancestors, points, jac, True, rot, start, end, axis_world)
    _surface_positions(surf_bone, surf_offset, rot, start, surf_points)
    energy = _energy_terms(q, points, observed, present, two_sigma2, lam_m, use_prior, lam_p,
                           prior_w, prior_mean, use_smooth, lam_s, pred, scale2, targets,
                           normals, lam_d, two_sigma2_d, surf_points)
    mu = mu0
    n_lin = 0
    converged = False
    need_jac = False  # the Jacobian at q was computed together with the points above
    while n_lin < max_iter:
        if need_jac:  # q is the trial just accepted: its surface points are in surf_points
            _points_one(q, parents, offsets, axes, dof_index, point_bone, point_offset,
                        point_blend, ancestors, points, jac, True, rot, start, end, axis_world)
        n_lin += 1
        _normal_equations(q, points, jac, observed, present, two_sigma2, lam_m, use_prior,
                          lam_p, prior_w, prior_mean, use_smooth, lam_s, pred, scale2, targets,
                          normals, lam_d, two_sigma2_d, surf_bone, surf_points, parents, start,
                          axis_world, dof_index, scratch, h, g)
        # active set: a dof at a bound whose descent direction points outside stays fixed
        # (projected Newton); without it the clipped steps crawl along the limits
        for a in range(n):
            span = 1e-9 * (1.0 + abs(q[a]))
            fixed[a] = ((q[a] <= lower[a] + span and g[a] > 0.0)
                        or (q[a] >= upper[a] - span and g[a] < 0.0))
        dmax = 0.0
        for a in range(n):
            dmax = max(dmax, h[a, a])
            neg_g[a] = 0.0 if fixed[a] else -g[a]
        for a in range(n):
            if fixed[a]:
                for b in range(n):
                    h[a, b] = 0.0
                    h[b, a] = 0.0
                h[a, a] = dmax + 1.0
        floor = 1e-9 * dmax + 1e-12
        accepted = False
        for _attempt in range(12):
            for a in range(n):
                for b in range(n):
                    hd[a, b] = h[a, b]
                hd[a, a] += mu * max(h[a, a], floor) + floor
            if not _cholesky_solve(hd, neg_g, lfac, step):
                mu *= 10.0
                continue
            step_max = 0.0
            for a in range(n):
                trial[a] = min(max(q[a] + step[a], lower[a]), upper[a])
                step_max = max(step_max, abs(trial[a] - q[a]))
            _points_one(trial, parents, offsets, axes, dof_index, point_bone, point_offset,
                        point_blend, ancestors, points, jac, False, rot, start, end, axis_world)
            _surface_positions(surf_bone, surf_offset, rot, start, surf_points)
            e_new = _energy_terms(trial, points, observed, present, two_sigma2, lam_m,
                                  use_prior, lam_p, prior_w, prior_mean, use_smooth, lam_s,
                                  pred, scale2, targets, normals, lam_d, two_sigma2_d,
                                  surf_points)
            if e_new < energy:
                decrease = energy - e_new
                for a in range(n):
                    q[a] = trial[a]
                energy = e_new
                mu = max(mu / 3.0, 1e-9)
                accepted = True
                if decrease <= tol * energy or decrease <= tol_abs or step_max < 1e-7:
                    converged = True
                break
            mu *= 4.0
            if step_max < 1e-9:
                break
        need_jac = True
        if not accepted:
            converged = True  # no descent step left: at a (projected) minimum
            break
        if converged:
            break
    info[0] = n_lin
    info[1] = energy
    info[2] = 1.0 if converged else 0.0


@jit
def _energy_gradient(q, observed, present, parents, offsets, axes, dof_index, point_bone,
                     point_offset, point_blend, ancestors, two_sigma2, lam_m, use_prior, lam_p,
                     prior_w, prior_mean, use_smooth, lam_s, pred, scale2, targets, normals,
                     lam_d, two_sigma2_d, surf_bone, surf_offset, g, h):
    """E at q, its gradient into g and the IRLS normal matrix into h (the LM step's)."""
    n = q.shape[0]
    rot, start, end, axis_world, points, jac = _kinematics_scratch(parents.shape[0],
                                                                   point_bone.shape[0], n)
    surf_points = np.empty((surf_bone.shape[0], 3))
    _points_one(q, parents, offsets, axes, dof_index, point_bone, point_offset, point_blend,
                ancestors, points, jac, True, rot, start, end, axis_world)
    _surface_positions(surf_bone, surf_offset, rot, start, surf_points)
    _normal_equations(q, points, jac, observed, present, two_sigma2, lam_m, use_prior, lam_p,
                      prior_w, prior_mean, use_smooth, lam_s, pred, scale2, targets, normals,
                      lam_d, two_sigma2_d, surf_bone, surf_points, parents, start, axis_world,
                      dof_index, _depth_scratch(parents.shape[0], n), h, g)
    return _energy_terms(q, points, observed, present, two_sigma2, lam_m, use_prior, lam_p,
                         prior_w, prior_mean, use_smooth, lam_s, pred, scale2, targets,
                         normals, lam_d, two_sigma2_d, surf_points)


# ---------------------------------------------------------------------------------------------
# public


class PoseSolver:
    """The LM solver for one actor (skeleton + marker offsets), built once, reused per frame."""

    def __init__(self, skeleton: Skeleton, marker_offsets=None, params: SolverParams | None = None,
                 extra_points: PointSet | None = None, extra_axes=None, limits=None):
        """extra_points: fitted like markers after the 15 anchors (e.g. `sole_points` for floor
        contacts); observed/present then have 15 + len rows. extra_axes: (3,) or (M, 3) weights
        of their x, y, z residuals (default 1; (0, 1, 0) fits the height only). limits: the
        joint limits (lower, upper), each (36,) (the tracker's: `database_limits`); default
        the ASF's, `pose_limits(skeleton)`."""
        self.params = params or SolverParams()
        self.skeleton = skeleton
        model = KinematicModel.of(skeleton)
        pts = anchor_points(skeleton, marker_offsets)
        self._axis_weight = np.ones((pts.bone.shape[0], 3))
        if extra_points is not None:
            pts = PointSet.join(pts, extra_points)
            extra_w = np.ones((extra_points.bone.shape[0], 3)) if extra_axes is None else \
                np.broadcast_to(np.asarray(extra_axes, dtype=np.float64),
                                (extra_points.bone.shape[0], 3))
            self._axis_weight = np.concatenate([self._axis_weight, extra_w])
        self._points = PointSet(np.ascontiguousarray(pts.bone, dtype=np.int32),
                                np.ascontiguousarray(pts.offset, dtype=np.float64),
                                pts.blend_table())
        # the kernels' arguments for these points, in `_points_one`'s order
        self._kin = (model.parents, model.offsets, model.axis_rotations, model.dof_index,
                     self._points.bone, self._points.offset, self._points.blend,
                     ancestor_table(model.parents))
        lower, upper = pose_limits(skeleton) if limits is None else limits
        if not self.params.use_limits:
            lower, upper = np.full(N_DOF, -np.inf), np.full(N_DOF, np.inf)
        self.lower = np.ascontiguousarray(lower, dtype=np.float64)
        self.upper = np.ascontiguousarray(upper, dtype=np.float64)
        self.scale2 = pose_scale(self.params.translation_scale_m) ** 2
        self._zero_w = np.zeros((N_DOF, N_DOF))
        self._prior_matrix = (None, self._zero_w)  # the last LocalPoseModel's W (`_terms`)
        self._zero_q = np.zeros(N_DOF)
        self._no_surface = (np.zeros((0, 3)), np.zeros((0, 3)), 0.0, 1.0,
                            np.zeros(0, np.int32), np.zeros((0, 3)))

    def _terms(self, observed, present, prior, prev1, prev2, surface=None):
        p = self.params
        observed = np.ascontiguousarray(observed, dtype=np.float64).reshape(-1, 3)
        present = np.asarray(present, dtype=np.bool_).ravel() & np.isfinite(observed).all(axis=1)
        observed = np.where(present[:, None], observed, 0.0)
        # the kernels take per-axis weights: 1 for a present marker, the point's axes for an
        # extra point (a floor contact fixes the sole's height only), 0 when missing
        present = present[:, None] * self._axis_weight
        use_prior = p.use_prior and prior is not None and p.lambda_prior > 0
        if use_prior:
            if isinstance(prior, LocalPoseModel):
                cached = self._prior_matrix  # a frame solves with one model up to 11 times
                if cached[0] is not prior:
                    cached = self._prior_matrix = (prior,
                                                   prior.prior_matrix(p.prior_subspace_weight))
                w, mean = cached[1], prior.mean
            else:
                mean, w = prior
            w = np.ascontiguousarray(w, dtype=np.float64)
            mean = np.ascontiguousarray(mean, dtype=np.float64)
        else:
            w, mean = self._zero_w, self._zero_q
        use_smooth = (p.use_smooth and prev1 is not None and prev2 is not None
                      and p.lambda_smooth > 0)
        pred = (2.0 * np.asarray(prev1, dtype=np.float64) - np.asarray(prev2, dtype=np.float64)
                if use_smooth else self._zero_q)
        data = self._no_surface
        if surface is not None and len(surface.bone):
            # the matched surface points ride on their bones (`_surface_positions`)
            data = (np.ascontiguousarray(surface.target, dtype=np.float64),
                    np.ascontiguousarray(surface.normal, dtype=np.float64),
                    float(surface.weight), 2.0 * float(surface.sigma_m) ** 2,
                    np.ascontiguousarray(surface.bone, dtype=np.int32),
                    np.ascontiguousarray(surface.offset, dtype=np.float64))
        return (np.ascontiguousarray(observed), np.ascontiguousarray(present),
                *self._kin, 2.0 * p.sigma_m ** 2, p.lambda_markers, use_prior, p.lambda_prior,
                w, mean, use_smooth, p.lambda_smooth, np.ascontiguousarray(pred), self.scale2,
                *data)

    def solve(self, q0, observed, present, prior=None, prev1=None, prev2=None,
              max_iterations: int | None = None, surface: SurfacePoints | None = None
              ) -> SolveResult:
        """Minimise E from q0 (36,). observed (15, 3) metres in the frame of q; present (15,).

        prior: a `LocalPoseModel`, or (mean (36,), W (36, 36)), or None (term off);
        prev1, prev2: the last two poses in the same frame (smoothness off if either is None);
        surface: depth points matched to the body surface, the depth term (None: off).
        """
        q = np.array(q0, dtype=np.float64).ravel()
        if q.shape != (N_DOF,):
            raise ValueError(f"q0 must have {N_DOF} values")
        terms = self._terms(observed, present, prior, prev1, prev2, surface)
        info = np.zeros(3)
        iters = self.params.max_iterations if max_iterations is None else int(max_iterations)
        _lm_solve(q, *terms, self.lower, self.upper, iters, self.params.tolerance,
                  self.params.tolerance_abs, self.params.initial_damping, info)
        obs, pres = terms[0], terms[1]
        return SolveResult(q, float(info[1]), int(info[0]), bool(info[2]),
                           lambda: self.marker_error(q, obs, pres))

    @property
    def points(self) -> PointSet:
        """The fitted points: the 15 marker anchors, then the extra points."""
        return self._points

    @property
    def axis_weight(self) -> np.ndarray:
        """(points, 3) weights of each point's x, y, z residuals (see `__init__`)."""
        return self._axis_weight

    def marker_error(self, q, observed, present) -> np.ndarray:
        """(15 + extra,) |f_i(q) - a_i| metres over each point's weighted axes, NaN where
        missing. present: bool per point, or the per-axis weights of `_terms`."""
        points = self.positions(q)
        w = np.asarray(present, dtype=np.float64)
        if w.ndim == 1:
            w = w[:, None] * self._axis_weight
        d = points - np.asarray(observed, dtype=np.float64)
        return np.where(w.any(axis=1), np.sqrt(np.sum(w * d * d, axis=1)), np.nan)

    def positions(self, q) -> np.ndarray:
        """(15, 3) marker anchor positions f(q)."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        rot, start, end, axis_world, points, _ = _kinematics_scratch(
            self.skeleton.n_bones, self._points.bone.shape[0], 0)
        _points_one(q, *self._kin, points, np.empty((1, 1, N_DOF)), False, rot, start, end,
                    axis_world)
        return points

    def energy_and_gradient(self, q, observed, present, prior=None, prev1=None, prev2=None,
                            surface: SurfacePoints | None = None):
        """E(q) and its exact gradient (36,) (the tests compare it with finite differences)."""
        e, g, _h = self._linearise(q, observed, present, prior, prev1, prev2, surface)
        return e, g

    def normal_matrix(self, q, observed, present, prior=None, prev1=None, prev2=None,
                      surface: SurfacePoints | None = None) -> np.ndarray:
        """(36, 36) the IRLS normal matrix at q that an LM step solves with (for checks)."""
        return self._linearise(q, observed, present, prior, prev1, prev2, surface)[2]

    def _linearise(self, q, observed, present, prior, prev1, prev2, surface):
        q = np.ascontiguousarray(q, dtype=np.float64)
        g, h = np.empty(N_DOF), np.empty((N_DOF, N_DOF))
        e = _energy_gradient(q, *self._terms(observed, present, prior, prev1, prev2, surface),
                             g, h)
        return float(e), g, h

    def energy(self, q, observed, present, prior=None, prev1=None, prev2=None,
               surface: SurfacePoints | None = None) -> float:
        return self.energy_and_gradient(q, observed, present, prior, prev1, prev2, surface)[0]

    def warmup(self) -> None:
        obs = self.positions(np.zeros(N_DOF))
        present = np.ones(obs.shape[0], dtype=bool)
        w = (np.zeros(N_DOF), np.eye(N_DOF))
        self.solve(np.zeros(N_DOF), obs, present, w, np.zeros(N_DOF), np.zeros(N_DOF),
                   max_iterations=1)
        self.energy_and_gradient(np.zeros(N_DOF), obs, present)
