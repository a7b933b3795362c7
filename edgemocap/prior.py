"""Step 6: the local linear pose model q = q_mean + P_B phi from the K nearest neighbours.

Units. A pose mixes metres (root translation) and radians. The model works in scaled coordinates
z = scale * q with scale = 1 / translation_scale_m for the root translation and 1 for angles:
with translation_scale_m = 0.5 m, 1 rad of joint rotation weighs as much as 0.5 m of root
travel, about the marker displacement a 1 rad rotation causes at a typical limb lever arm. The
same scaling is used by the prior and smoothness terms of the solver (`prior_matrix`).

The prior term. The paper's is the distance from the subspace, ||(I - P P^T)(z - mean)||^2:
it holds nothing along the subspace, where a DoF the markers hardly see (humerus and head
twist, the feet) is then set by its small couplings to the seen ones in the basis. The solver
adds w sum_b (s2 / var_b) phi_b^2 (`LocalPoseModel.prior_matrix`, `SolverParams.
prior_subspace_weight` w = 1): with var_b the neighbours' variance along basis direction b and
s2 their mean variance along the others, the two terms are s2 times the Mahalanobis distance of
a probabilistic PCA fit (Tipping and Bishop 1999), the Gaussian the local model stands for.
Each direction is held as loosely as the neighbours spread along it.

Root rotation. The neighbours must be expressed in one frame before they are averaged: the
caller (`PoseEstimator`) puts them in a local frame whose heading is that of the best match, so
their root yaw is small and the root's Euler angles (C Rz Ry Rx C^T, ry the yaw, the middle
angle) stay far from the gimbal lock at ry = +-90 deg and from the +-pi wrap.
`transform_root` applies a rotation about world +Y (and a translation) to poses by composing
rotation matrices and re-extracting the Euler angles, never by adding angles.

Model selection. K (from a grid of nested neighbour sets: the K nearest, K in `k_grid`) and B
(1..b_max) minimise the mean leave-one-out reconstruction error
    e_k(K, B) = || (I - P_B^(-k) P_B^(-k)T) (z_k - mean^(-k)) ||^2
where mean^(-k), P_B^(-k) are refitted without sample k. No refits are made: with the scatter
S = V diag(lambda) V^T of the K samples, removing sample k is the rank-one downdate
S - gamma d d^T (d = z_k - mean, gamma = K / (K - 1)), and z_k - mean^(-k) = gamma d. In the
eigenbasis (u = V^T d) the downdated eigenvalues mu are the roots of the secular equation
1 = gamma sum_i u_i^2 / (lambda_i - mu) (one in each interval between consecutive lambda_i),
each eigenvector is (diag(lambda) - mu)^-1 u, so the squared projection of d on it is
1 / (gamma^2 sum_i u_i^2 / (lambda_i - mu)^2). That is exact (to 1e-14 in mu).

Cost. For K <= 36 the eigendecomposition is of the K x K Gram matrix G = D D^T (10 x 10 to
30 x 30 instead of 36 x 36): the scatter has the same non-zero eigenvalues, and u_i =
sqrt(lambda_i) W[k, i], ||d||^2 = G[k, k], so the leave-one-out needs no 36-dimensional work.
The secular roots use the rational iteration of Bunch, Nielsen and Sorensen (3-5 steps); a
first version took ~40 (Newton steps that landed on the bracket's end were replaced by
bisection), which made this stage 2.1 ms of the 2.4; now 0.3 ms for K in (10, 20, 30) and 0.6
with K = 50 (B <= 7, one thread).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap._numba import jit, jit_fast
from edgemocap.skeleton.pose import N_DOF, ROOT_ROTATION, ROOT_TRANSLATION

# The grid (paper: K <= 50, B <= 7), chosen on tuning motions kept apart from the reported
# held-out ones (1.5 cm marker noise, 2 missing markers, leave-one-motion-out database):
# - B: the leave-one-out error decreases with B on real neighbour sets, so the selection always
#   took b_max (627 of 627 frames, for b_max 3, 5 and 7); b_max is therefore the effective B,
#   and 5 fits noisy markers better than 7 (body-angle error 5.9 vs 6.4 deg with lambda_prior
#   5 to 20) while costing less on clean ones than 3.
# - K: with (10, 20, 30, 50) the picks were 50 % / 29 % / 13 % / 7 %; dropping K = 50 changed
#   nothing (6.43 vs 6.44 deg) and halves the stage's time; dropping K = 10 (picked often by
#   the cross-validation, but the worse prior for the query) lowered the error (6.22 -> 6.02).
K_GRID = (20, 30)
B_MAX = 5
TRANSLATION_SCALE_M = 0.5
_BISECT_ITERS = 60
_DEFLATE = 1e-13


# ---------------------------------------------------------------------------------------------
# root frame helpers (world: Y up, right-handed)


@jit
def _euler_matrix(rx, ry, rz):
    """Rz(rz) Ry(ry) Rx(rx): the ASF dof convention (x applied first)."""
    cx, sx = np.cos(rx), np.sin(rx)
    cy, sy = np.cos(ry), np.sin(ry)
    cz, sz = np.cos(rz), np.sin(rz)
    m = np.empty((3, 3))
    m[0, 0] = cz * cy
    m[0, 1] = cz * sy * sx - sz * cx
    m[0, 2] = cz * sy * cx + sz * sx
    m[1, 0] = sz * cy
    m[1, 1] = sz * sy * sx + cz * cx
    m[1, 2] = sz * sy * cx - cz * sx
    m[2, 0] = -sy
    m[2, 1] = cy * sx
    m[2, 2] = cy * cx
    return m


@jit
def _matrix_euler(m, out):
    """Inverse of `_euler_matrix`: ry in [-pi/2, pi/2], rx, rz in (-pi, pi]."""
    sy = -m[2, 0]
    if sy > 1.0:
        sy = 1.0
    elif sy < -1.0:
        sy = -1.0
    out[1] = np.arcsin(sy)
    if abs(sy) < 1.0 - 1e-12:
        out[0] = np.arctan2(m[2, 1], m[2, 2])
        out[2] = np.arctan2(m[1, 0], m[0, 0])
    else:  # gimbal lock: put everything in rx
        out[2] = 0.0
        out[0] = np.arctan2(-m[1, 2], m[1, 1])


@jit
def _mat3(a, b, out):
    """out = a @ b for 3 x 3 matrices."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@jit
def _mat3t(a, b, out):
    """out = a^T @ b for 3 x 3 matrices."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[0, i] * b[0, j] + a[1, i] * b[1, j] + a[2, i] * b[2, j]


@jit
def _transform_root(poses, yaw, translation, root_axis, out):
    """out[n] = poses[n] with its root moved by x -> Ry(yaw[n]) x + translation[n]."""
    eul = np.empty(3)
    tmp = np.empty((3, 3))
    tmp2 = np.empty((3, 3))
    m = np.empty((3, 3))
    for n in range(poses.shape[0]):
        c = np.cos(yaw[n])
        s = np.sin(yaw[n])
        ry = np.zeros((3, 3))
        ry[0, 0] = c
        ry[0, 2] = s
        ry[1, 1] = 1.0
        ry[2, 0] = -s
        ry[2, 2] = c
        for j in range(poses.shape[1]):
            out[n, j] = poses[n, j]
        t0, t1, t2 = poses[n, 0], poses[n, 1], poses[n, 2]
        out[n, 0] = c * t0 + s * t2 + translation[n, 0]
        out[n, 1] = t1 + translation[n, 1]
        out[n, 2] = -s * t0 + c * t2 + translation[n, 2]
        e = _euler_matrix(poses[n, 3], poses[n, 4], poses[n, 5])
        # root world rotation W = C E C^T; W' = Ry W  =>  E' = (C^T Ry C) E
        # (explicit 3 x 3 products: `@` would call BLAS three times per pose)
        _mat3(ry, root_axis, tmp)
        _mat3t(root_axis, tmp, tmp2)
        _mat3(tmp2, e, m)
        _matrix_euler(m, eul)
        out[n, 3] = eul[0]
        out[n, 4] = eul[1]
        out[n, 5] = eul[2]


def transform_root(poses, yaw, translation, root_axis=None) -> np.ndarray:
    """Poses (N, 36) or (36,) moved rigidly in the world: x -> Ry(yaw) x + translation.

    yaw: scalar or (N,) radians about +Y; translation: (3,) or (N, 3) metres; root_axis: the
    skeleton's root axis rotation C (3, 3), identity for CMU skeletons. Body angles unchanged.
    """
    poses = np.asarray(poses, dtype=np.float64)
    single = poses.ndim == 1
    poses = np.ascontiguousarray(np.atleast_2d(poses))
    n = poses.shape[0]
    yaw = np.ascontiguousarray(np.broadcast_to(np.asarray(yaw, dtype=np.float64), (n,)))
    translation = np.ascontiguousarray(np.broadcast_to(
        np.asarray(translation, dtype=np.float64), (n, 3)))
    axis = np.eye(3) if root_axis is None else np.ascontiguousarray(root_axis, dtype=np.float64)
    out = np.empty_like(poses)
    _transform_root(poses, yaw, translation, axis, out)
    return out[0] if single else out


def heading(poses, root_axis=None) -> np.ndarray:
    """Heading (radians about +Y) of each pose's root: atan2 of the root's forward axis (the
    rest +Z) projected on the floor. Rotating a pose by yaw h' adds h' to it."""
    poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    axis = np.eye(3) if root_axis is None else np.asarray(root_axis, dtype=np.float64)
    out = np.empty(poses.shape[0])
    for n, q in enumerate(poses):
        w = axis @ _euler_matrix(q[3], q[4], q[5]) @ axis.T
        out[n] = np.arctan2(w[0, 2], w[2, 2])
    return out


def turned_more_than(heading_rad: float, degrees: float) -> bool:
    """True when a heading (0 = facing the camera, whose side of the world is +Z) is more than
    `degrees` from the camera: seen side-on or from behind."""
    return float(np.cos(heading_rad)) < float(np.cos(np.radians(degrees)))


# ---------------------------------------------------------------------------------------------
# local linear model


@dataclass(frozen=True)
class LocalPoseModel:
    """q = mean + diag(1/scale) basis phi.

    mean: (36,) pose units (metres, radians). basis: (36, B) orthonormal, scaled coordinates.
    scale: (36,) 1/translation_scale_m for the root translation, 1 for angles.
    k, b: the chosen neighbour count and dimension. cv_error: (len(k_grid), b_max) mean
    leave-one-out error (scaled units^2; inf where not evaluated). k_grid: the K values tried.
    variances: (B,) the neighbours' variance along each basis direction; residual_variance:
    their mean variance along the directions left out (scaled units^2).
    """

    mean: np.ndarray
    basis: np.ndarray
    scale: np.ndarray
    k: int
    b: int
    cv_error: np.ndarray
    k_grid: tuple[int, ...]
    variances: np.ndarray | None = None
    residual_variance: float = 0.0

    def prior_matrix(self, subspace_weight: float = 0.0) -> np.ndarray:
        """(36, 36) W with (q - mean)^T W (q - mean) = ||(P P^T - I) scale (q - mean)||^2, the
        paper's term (distance from the subspace), plus, with subspace_weight w > 0,
        w sum_b (s2 / var_b) phi_b^2: how far along the subspace the pose is from the
        neighbours' mean, in units of their spread (phi_b = P_b^T scale (q - mean), s2 the
        residual variance). With w = 1 the two together are the negative log-likelihood of a
        probabilistic PCA model of the neighbours (Tipping and Bishop 1999) times s2: the
        paper's term alone lets the pose slide freely along the subspace, which is where the
        DoFs the markers hardly see (humerus and head twist, foot angles) go astray."""
        a = np.eye(N_DOF) - self.basis @ self.basis.T
        if subspace_weight > 0 and self.variances is not None and self.b > 0:
            floor = max(self.residual_variance, 1e-12)
            gain = subspace_weight * floor / np.maximum(self.variances, floor)
            a += (self.basis * gain) @ self.basis.T
        return self.scale[:, None] * a * self.scale[None, :]


def pose_scale(translation_scale_m: float = TRANSLATION_SCALE_M) -> np.ndarray:
    scale = np.ones(N_DOF)
    scale[ROOT_TRANSLATION] = 1.0 / translation_scale_m
    return scale


@jit_fast
def _secular_root(lam, u2, m_count, gamma, idx, lo, hi):
    """Root mu in (lo, hi) of 1 = gamma sum_i u2_i / (lam_i - mu), and sum_i u2_i/(lam_i-mu)^2.

    The bracket is (lam[idx+1], lam[idx]) (lo below the last pole for idx = m_count - 1).
    Rational iteration of Bunch, Nielsen and Sorensen (1978): the poles at and above lam[idx]
    (psi) and below it (phi) are each modelled as c + e / (pole - mu), matching value and
    slope at mu, and the model's root is taken (quadratic convergence, typically 3-5 steps
    instead of ~30 for bisection); the bracket is kept and bisection used if a step leaves it."""
    target = 1.0 / gamma
    upper_pole = lam[idx]
    has_lower = idx + 1 < m_count
    lower_pole = lam[idx + 1] if has_lower else lo
    mu = 0.5 * (lo + hi)
    for _ in range(_BISECT_ITERS):
        psi = 0.0
        dpsi = 0.0
        phi = 0.0
        dphi = 0.0
        for i in range(m_count):
            t = 1.0 / (lam[i] - mu)
            w = u2[i] * t
            if i <= idx:
                psi += w
                dpsi += w * t
            else:
                phi += w
                dphi += w * t
        s1 = psi + phi
        if s1 < target:
            lo = mu
        else:
            hi = mu
        da = upper_pole - mu  # > 0
        bcoef = dpsi * da * da
        q = target - (psi - bcoef / da)
        nxt = 0.5 * (lo + hi)
        if has_lower:
            db = mu - lower_pole  # > 0
            ecoef = dphi * db * db
            q -= phi + ecoef / db
            delta = upper_pole - lower_pole
            p = bcoef + ecoef - q * delta
            disc = p * p + 4.0 * q * ecoef * delta
            if disc >= 0.0:
                root = np.sqrt(disc)
                if p > 0.0:
                    nxt = lower_pole + 2.0 * ecoef * delta / (p + root)
                elif q != 0.0:
                    nxt = lower_pole + (root - p) / (2.0 * q)
        elif q > 0.0:
            nxt = upper_pole - bcoef / q
        if abs(nxt - mu) <= 1e-14 * (abs(mu) + 1e-300):
            break  # converged (checked before the bracket: the step may land on lo or hi)
        if not (lo < nxt < hi):
            nxt = 0.5 * (lo + hi)
        if hi - lo <= 1e-15 * abs(hi):
            mu = nxt
            break
        mu = nxt
    s2 = 0.0
    for i in range(m_count):
        t = 1.0 / (lam[i] - mu)
        s2 += u2[i] * t * t
    return mu, s2


@jit_fast
def _merge_roots(lam_nd, u2_nd, m_nd, lam_df, m_df, norm2, gamma, b_max, err):
    """One left-out sample: merge the secular roots (descending) with the deflated eigenvalues,
    take the b_max largest, and add the residual ||d_k||^2 - sum of projections to err[B-1]."""
    taken = 0
    proj_total = 0.0
    r_idx = 0  # next secular root
    f_idx = 0  # next deflated eigenvalue
    root = 0.0
    root_proj = 0.0
    have_root = False
    while taken < b_max:
        if not have_root and r_idx < m_nd:
            hi = lam_nd[r_idx]
            if r_idx + 1 < m_nd:
                lo = lam_nd[r_idx + 1]
            else:
                lo = lam_nd[r_idx] - gamma * norm2 - 1e-300
            root, g = _secular_root(lam_nd, u2_nd, m_nd, gamma, r_idx, lo, hi)
            root_proj = 1.0 / (gamma * gamma * g) if g > 0.0 else 0.0
            root_proj = min(root_proj, norm2)
            have_root = True
        if have_root and (f_idx >= m_df or root >= lam_df[f_idx]):
            proj_total += root_proj
            have_root = False
            r_idx += 1
        elif f_idx < m_df:
            f_idx += 1
        else:
            break
        err[taken] += norm2 - proj_total
        taken += 1
    while taken < b_max:  # fewer eigenvalues than b_max: the residual stays
        err[taken] += norm2 - proj_total
        taken += 1


@jit_fast
def _loo_errors(d, lam, vecs, gamma, b_max, err):
    """Adds, for each B = 1..b_max, sum over samples k of ||d_k||^2 - sum_{j<B} proj_j^2
    (downdated eigenvectors) to err[B-1]. d: (K, D) centred samples; lam descending."""
    n_samples, dim = d.shape
    u = np.empty(dim)
    lam_nd = np.empty(dim)  # non-deflated poles (descending) and their u^2
    u2_nd = np.empty(dim)
    lam_df = np.empty(dim)  # deflated eigenvalues (stay, zero projection)
    for k in range(n_samples):
        norm2 = 0.0
        for i in range(dim):
            acc = 0.0
            for r in range(dim):
                acc += vecs[r, i] * d[k, r]
            u[i] = acc
            norm2 += acc * acc
        m_nd = 0
        m_df = 0
        for i in range(dim):
            if u[i] * u[i] > _DEFLATE * norm2:
                lam_nd[m_nd] = lam[i]
                u2_nd[m_nd] = u[i] * u[i]
                m_nd += 1
            else:
                lam_df[m_df] = lam[i]
                m_df += 1
        _merge_roots(lam_nd, u2_nd, m_nd, lam_df, m_df, norm2, gamma, b_max, err)


@jit_fast
def _loo_errors_gram(lam, w, gdiag, gamma, b_max, err):
    """`_loo_errors` from the K x K Gram matrix G = d d^T = W diag(lam) W^T (lam descending).

    The scatter d^T d has the same non-zero eigenvalues, with eigenvectors d^T w_i / sqrt(lam_i),
    so the projection of sample k on eigenvector i is u_i = sqrt(lam_i) W[k, i] and
    ||d_k||^2 = G[k, k]: no D-dimensional work at all."""
    n_samples = lam.shape[0]
    lam_nd = np.empty(n_samples)
    u2_nd = np.empty(n_samples)
    lam_df = np.empty(n_samples)
    for k in range(n_samples):
        norm2 = gdiag[k]
        m_nd = 0
        m_df = 0
        for i in range(n_samples):
            u2 = max(lam[i], 0.0) * w[k, i] * w[k, i]
            if u2 > _DEFLATE * norm2:
                lam_nd[m_nd] = lam[i]
                u2_nd[m_nd] = u2
                m_nd += 1
            else:
                lam_df[m_df] = lam[i]
                m_df += 1
        _merge_roots(lam_nd, u2_nd, m_nd, lam_df, m_df, norm2, gamma, b_max, err)


@jit
def _fit_one_k(z, kk, b_max, do_cv, mean, basis, spread, err):
    """Mean (D,), leading b_max principal directions basis (D, b_max) (scaled units, zero
    columns beyond the rank), spread (b_max + 1,): the scatter's leading b_max eigenvalues
    and its trace, and, if do_cv, the leave-one-out errors err (b_max,) of the
    nearest kk samples of z. Eigendecomposition of the kk x kk Gram matrix when kk <= D (K=10:
    10 x 10 instead of 36 x 36), of the D x D scatter otherwise; float64 (LAPACK syevd)."""
    dim = z.shape[1]
    for j in range(dim):
        acc = 0.0
        for r in range(kk):
            acc += z[r, j]
        mean[j] = acc / kk
    d = np.empty((kk, dim))
    trace = 0.0
    for r in range(kk):
        for j in range(dim):
            d[r, j] = z[r, j] - mean[j]
            trace += d[r, j] * d[r, j]
    spread[b_max] = trace
    gamma = kk / (kk - 1.0)
    for i in range(b_max):
        err[i] = 0.0
        spread[i] = 0.0
        for j in range(dim):
            basis[j, i] = 0.0
    if kk <= dim:
        g = d @ d.T
        lam_a, w_a = np.linalg.eigh(g)
        lam = np.ascontiguousarray(lam_a[::-1])
        w = np.ascontiguousarray(w_a[:, ::-1])
        for i in range(min(b_max, kk)):
            if lam[i] <= 1e-300:
                break
            inv = 1.0 / np.sqrt(lam[i])
            spread[i] = lam[i]
            for j in range(dim):
                acc = 0.0
                for r in range(kk):
                    acc += d[r, j] * w[r, i]
                basis[j, i] = acc * inv
        if do_cv:
            gdiag = np.empty(kk)
            for r in range(kk):
                gdiag[r] = g[r, r]
            _loo_errors_gram(lam, w, gdiag, gamma, b_max, err)
    else:
        lam_a, v_a = np.linalg.eigh(d.T @ d)
        lam = np.ascontiguousarray(lam_a[::-1])
        vecs = np.ascontiguousarray(v_a[:, ::-1])
        for i in range(b_max):
            spread[i] = max(lam[i], 0.0)
            for j in range(dim):
                basis[j, i] = vecs[j, i]
        if do_cv:
            _loo_errors(d, lam, vecs, gamma, b_max, err)
    scale_err = gamma * gamma / kk
    for i in range(b_max):
        err[i] *= scale_err


def fit_local_model(neighbours, k_grid=K_GRID, b_max: int = B_MAX,
                    translation_scale_m: float = TRANSLATION_SCALE_M,
                    fixed: tuple[int, int] | None = None) -> LocalPoseModel:
    """The local linear model of aligned neighbour poses (K_max, 36), nearest first.

    K is taken from k_grid (values above the number of neighbours are dropped; if none is left
    all neighbours are used), B from 1..min(b_max, K - 2), both by leave-one-out
    cross-validation (module docstring). fixed=(K, B) skips the selection.
    """
    q = np.asarray(neighbours, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != N_DOF or q.shape[0] < 3:
        raise ValueError(f"neighbours must be (K>=3, {N_DOF}), got {q.shape}")
    scale = pose_scale(translation_scale_m)
    z = np.ascontiguousarray(q * scale)
    if fixed is not None:
        grid = (int(fixed[0]),)
        b_max = max(b_max, int(fixed[1]))
    else:
        grid = tuple(int(k) for k in k_grid if 3 <= k <= z.shape[0]) or (z.shape[0],)
    cv = np.full((len(grid), b_max), np.inf)
    means = np.empty((len(grid), N_DOF))
    bases = np.empty((len(grid), N_DOF, b_max))
    spreads = np.empty((len(grid), b_max + 1))
    err = np.empty(b_max)
    for gi, kk in enumerate(grid):
        _fit_one_k(z, kk, b_max, fixed is None, means[gi], bases[gi], spreads[gi], err)
        usable = min(b_max, kk - 2)
        cv[gi, :usable] = err[:usable]
    if fixed is not None:
        gi, b = 0, int(fixed[1])
    else:
        gi, bi = np.unravel_index(int(np.argmin(cv)), cv.shape)
        b = int(bi) + 1
    k = int(grid[gi])
    # per-sample variances: along each kept direction, and the mean over the directions left
    # (the rank is at most K - 1)
    lam = spreads[gi, :b] / (k - 1)
    residual = max(spreads[gi, b_max] / (k - 1) - float(lam.sum()), 0.0)
    residual /= max(1, min(N_DOF, k - 1) - b)
    return LocalPoseModel(means[gi] / scale, np.ascontiguousarray(bases[gi][:, :b]), scale,
                          k, b, cv, grid, lam, residual)


def warmup() -> None:
    rng = np.random.default_rng(0)
    fit_local_model(rng.normal(size=(12, N_DOF)), k_grid=(10,))
    transform_root(np.zeros(N_DOF), 0.1, np.zeros(3))


__all__ = [
    "ROOT_ROTATION",
    "LocalPoseModel",
    "fit_local_model",
    "heading",
    "pose_scale",
    "transform_root",
]
