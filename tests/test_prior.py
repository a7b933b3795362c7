"""Local linear pose model: leave-one-out errors against explicit refits, root transforms."""

import numpy as np
import pytest

from edgemocap.prior import fit_local_model, heading, pose_scale, transform_root
from edgemocap.skeleton.pose import N_DOF


def _samples(seed, n=50, rank=5, noise=0.02):
    rng = np.random.default_rng(seed)
    latent = rng.normal(size=(n, rank)) * np.linspace(3, 0.3, rank)
    return latent @ rng.normal(size=(rank, N_DOF)) * 0.1 + rng.normal(scale=noise, size=(n, N_DOF))


def _loo_by_refit(q, k, b_max, scale):
    z = q[:k] * scale
    err = np.zeros(b_max)
    for i in range(k):
        rest = np.delete(z, i, axis=0)
        mean = rest.mean(axis=0)
        _, vecs = np.linalg.eigh((rest - mean).T @ (rest - mean))
        vecs = vecs[:, ::-1]
        r = z[i] - mean
        for b in range(1, b_max + 1):
            p = vecs[:, :b]
            e = r - p @ (p.T @ r)
            err[b - 1] += e @ e
    return err / k


@pytest.mark.parametrize("seed,rank", [(0, 5), (1, 2), (2, 12)])
def test_loo_errors_equal_explicit_refits(seed, rank):
    q = _samples(seed, rank=rank)
    model = fit_local_model(q, k_grid=(10, 20, 30, 50), b_max=7)
    for gi, k in enumerate(model.k_grid):
        usable = min(7, k - 2)
        ref = _loo_by_refit(q, k, 7, model.scale)
        np.testing.assert_allclose(model.cv_error[gi, :usable], ref[:usable], rtol=1e-7)
    gi, bi = np.unravel_index(np.argmin(model.cv_error), model.cv_error.shape)
    assert (model.k, model.b) == (model.k_grid[gi], bi + 1)


def test_loo_with_repeated_samples():
    q = _samples(4, n=20, rank=3)
    q[5] = q[6]  # duplicates and a rank-deficient set must not break the secular solve
    model = fit_local_model(q, k_grid=(10, 20), b_max=7)
    ref = _loo_by_refit(q, 20, 7, model.scale)
    np.testing.assert_allclose(model.cv_error[1], ref, rtol=1e-6)


def test_model_spans_low_rank_data():
    q = _samples(5, rank=3, noise=0.0)
    model = fit_local_model(q, fixed=(50, 3))
    w = model.prior_matrix()
    d = q - model.mean
    assert np.abs(np.einsum("ni,ij,nj->n", d, w, d)).max() < 1e-12
    np.testing.assert_allclose(w, w.T, atol=1e-14)
    assert model.basis.shape == (N_DOF, 3)
    np.testing.assert_allclose(model.scale, pose_scale())


@pytest.mark.parametrize("k", [20, 50])  # Gram path (K <= 36) and scatter path
def test_subspace_weight_one_gives_the_probabilistic_pca_likelihood(k):
    """With subspace_weight 1 the prior is s2 times the Mahalanobis distance of a
    probabilistic PCA fit of the neighbours: variance var_b along each basis direction, s2
    along the rest of their span (Tipping and Bishop), computed here directly from the
    samples; weight 0 is the paper's distance from the subspace."""
    q = _samples(7, n=60, rank=8)
    model = fit_local_model(q, fixed=(k, 4))
    z = q[:k] * model.scale
    d = z - z.mean(axis=0)
    lam, vecs = np.linalg.eigh(d.T @ d / (k - 1))
    lam, vecs = lam[::-1], vecs[:, ::-1]
    rank = min(N_DOF, k - 1)
    np.testing.assert_allclose(model.variances, lam[:4], rtol=1e-9)
    s2 = lam[4:rank].mean()
    np.testing.assert_allclose(model.residual_variance, s2, rtol=1e-9)
    # the covariance in the neighbours' span, s2 elsewhere too (the prior cannot tell)
    cov = vecs[:, :4] @ np.diag(lam[:4]) @ vecs[:, :4].T + s2 * (np.eye(N_DOF) - vecs[:, :4]
                                                                 @ vecs[:, :4].T)
    rng = np.random.default_rng(1)
    for _ in range(5):
        pose = model.mean + rng.normal(scale=0.2, size=N_DOF)
        x = (pose - model.mean) * model.scale
        ppca = s2 * x @ np.linalg.solve(cov, x)
        e1 = (pose - model.mean) @ model.prior_matrix(1.0) @ (pose - model.mean)
        np.testing.assert_allclose(e1, ppca, rtol=1e-8)
        off = x - model.basis @ (model.basis.T @ x)
        e0 = (pose - model.mean) @ model.prior_matrix(0.0) @ (pose - model.mean)
        np.testing.assert_allclose(e0, off @ off, rtol=1e-10)
        assert e1 > e0  # the pull along the subspace is there


def test_too_few_neighbours_uses_all():
    model = fit_local_model(_samples(6, n=7))
    assert model.k == 7 and 1 <= model.b <= 5


def test_transform_root_composes_rotations():
    rng = np.random.default_rng(0)
    q = rng.normal(scale=0.3, size=(20, N_DOF))
    q[:, 4] += rng.uniform(-3, 3, size=20)  # any heading, also beyond +-pi/2
    moved = transform_root(q, 2.9, [1.0, 0.5, -2.0])
    np.testing.assert_allclose(moved[:, 6:], q[:, 6:])
    back = transform_root(transform_root(moved, 0.0, [-1.0, -0.5, 2.0]), -2.9, np.zeros(3))
    np.testing.assert_allclose(back[:, :3], q[:, :3], atol=1e-12)
    wrap = np.angle(np.exp(1j * (heading(moved) - heading(q) - 2.9)))
    np.testing.assert_allclose(wrap, 0.0, atol=1e-9)
    # same rotation matrix, whatever the Euler branch
    from edgemocap.prior import _euler_matrix
    for a, b in zip(q, back):
        np.testing.assert_allclose(_euler_matrix(*a[3:6]), _euler_matrix(*b[3:6]), atol=1e-12)
