"""LM solver: exact gradient, recovery of database poses, missing markers, limits, options."""

import numpy as np
import pytest
from mocap_fixtures import database, require_cmu, subject

from edgemocap.markerset import anchor_points
from edgemocap.prior import fit_local_model
from edgemocap.skeleton.kinematics import PointKinematics, PointSet
from edgemocap.skeleton.pose import N_DOF, dof_index, pose_limits
from edgemocap.skeleton.standard import standard_skeleton
from edgemocap.solver import PoseSolver, SolverParams, SurfacePoints
from edgemocap.tracker import Tracker, TrackerOptions


@pytest.fixture(scope="module")
def standard():
    sk = standard_skeleton()
    return sk, PoseSolver(sk), PointKinematics(sk, anchor_points(sk))


def _pose(rng, scale=0.3):
    q = np.zeros(N_DOF)
    q[:3] = [0.2, 0.95, -0.3]
    q[3:] = rng.normal(scale=scale, size=N_DOF - 3)
    return q


def _surface(rng, sk, n=40):
    """Depth-term data: random points on random bones, random targets and unit normals."""
    normal = rng.normal(size=(n, 3))
    return SurfacePoints(rng.integers(0, sk.n_bones, n).astype(np.int32),
                         rng.normal(scale=0.05, size=(n, 3)),
                         np.array([0.2, 0.95, -0.3]) + rng.normal(scale=0.3, size=(n, 3)),
                         normal / np.linalg.norm(normal, axis=1, keepdims=True), 0.3, 0.02)


@pytest.mark.parametrize("terms", ["markers", "prior", "all", "depth"])
def test_gradient_matches_central_differences(standard, terms):
    _, solver, kin = standard
    rng = np.random.default_rng(1)
    q = _pose(rng)
    observed = kin.positions(_pose(rng, 0.2)) + rng.normal(scale=0.03, size=(15, 3))
    present = np.ones(15, dtype=bool)
    present[[2, 11]] = False
    observed[~present] = np.nan
    prior = fit_local_model(q + rng.normal(scale=0.1, size=(30, N_DOF))) if terms != "markers" \
        else None
    prev = (q + 0.05, q - 0.02) if terms in ("all", "depth") else (None, None)
    surface = _surface(rng, standard[0]) if terms == "depth" else None
    e, g = solver.energy_and_gradient(q, observed, present, prior, *prev, surface=surface)
    eps = 1e-6
    fd = np.empty(N_DOF)
    for j in range(N_DOF):
        d = np.zeros(N_DOF)
        d[j] = eps
        fd[j] = (solver.energy(q + d, observed, present, prior, *prev, surface=surface)
                 - solver.energy(q - d, observed, present, prior, *prev, surface=surface)) \
            / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-5 * np.abs(g).max())
    assert np.isfinite(e) and e > 0
    if surface is not None:  # the term is in E, not only in the gradient
        assert e > solver.energy(q, observed, present, prior, *prev) + 0.1


@pytest.fixture(scope="module")
def cmu():
    require_cmu()
    _, sk = subject()
    poses, markers = database()
    return sk, poses.astype(np.float64), markers.astype(np.float64)


def _prior_around(poses, n, k=30):
    d = np.abs(poses[:, 6:] - poses[n, 6:]).sum(axis=1)
    return fit_local_model(poses[np.argsort(d)[:k]])


@pytest.mark.parametrize("n", [10, 400, 800])
def test_recovers_database_pose_from_clean_markers(cmu, n):
    sk, poses, markers = cmu
    solver = PoseSolver(sk)
    rng = np.random.default_rng(n)
    truth = poses[n]
    start = truth + rng.normal(scale=0.08, size=N_DOF)
    start[:3] = truth[:3] + [0.05, -0.03, 0.04]
    present = np.ones(15, dtype=bool)
    ik = solver.solve(start, markers[n], present, max_iterations=30)
    assert np.nanmax(ik.marker_error) < 1e-3
    full = solver.solve(start, markers[n], present, _prior_around(poses, n), max_iterations=30)
    # the prior pulls towards the neighbours' mean along its subspace too, so a marker may sit
    # a little off (n = 10: 3.0 mm at the markers' weight 0.5, 2.6 at 1.25, 0.8 with the
    # paper's term alone); the pose is as recovered
    assert np.nanmax(full.marker_error) < 4e-3
    assert np.degrees(np.abs(full.pose[3:] - truth[3:])).mean() < 2.0
    assert np.abs(full.pose[:3] - truth[:3]).max() < 0.01


def test_converges_with_missing_markers(cmu):
    sk, poses, markers = cmu
    solver = PoseSolver(sk)
    rng = np.random.default_rng(5)
    n = 600
    truth = poses[n]
    present = np.ones(15, dtype=bool)
    present[[0, 6, 13, 9]] = False
    observed = np.where(present[:, None], markers[n], np.nan)
    start = truth + rng.normal(scale=0.05, size=N_DOF)
    prior = _prior_around(poses, n)
    result = solver.solve(start, observed, present, prior, max_iterations=30)
    assert result.converged
    assert np.nanmax(result.marker_error) < 3e-3
    assert np.isnan(result.marker_error[~present]).all()
    assert np.degrees(np.abs(result.pose[6:] - truth[6:])).mean() < 3.0
    e_start = solver.energy(start, observed, present, prior)
    assert result.energy < e_start


def test_the_solver_keeps_to_the_limits_it_is_given(standard):
    """The tracker's limits (`database_limits`) reach a captured pose the ASF's clip: markers
    of the left humerus twisted 0.35 rad past the ASF's rz limit are fitted there with the
    database's range and held at the ASF's limit without it; a dof held (lower = upper)
    stays put."""
    sk, asf_solver, kin = standard
    twist, clavicle = dof_index("lhumerus", "rz"), dof_index("rclavicle", "ry")
    q = np.zeros(N_DOF)
    q[:3] = [0.0, 0.95, 0.0]
    q[twist] = asf_solver.upper[twist] + 0.35
    q[dof_index("lradius", "rx")] = 1.2  # the elbow bent, so the twist shows in the markers
    lower, upper = asf_solver.lower.copy(), asf_solver.upper.copy()
    upper[twist] += 0.5
    lower[clavicle] = upper[clavicle] = 0.0
    params = SolverParams(use_prior=False, use_smooth=False)
    widened = PoseSolver(sk, params=params, limits=(lower, upper))
    clipped = PoseSolver(sk, params=params)
    observed, present = kin.positions(q), np.ones(15, dtype=bool)
    start = q.copy()
    start[twist] -= 0.5
    start[clavicle] = 0.0
    fit = widened.solve(start, observed, present, max_iterations=50)
    held = clipped.solve(start, observed, present, max_iterations=50)
    assert abs(fit.pose[twist] - q[twist]) < 0.02
    assert held.pose[twist] == pytest.approx(asf_solver.upper[twist])
    assert fit.pose[clavicle] == 0.0


def test_limits_and_options(standard):
    sk, solver, kin = standard
    rng = np.random.default_rng(3)
    q = _pose(rng, 0.6)
    observed = kin.positions(q)
    present = np.ones(15, dtype=bool)
    result = solver.solve(np.zeros(N_DOF), observed, present)
    assert np.all(result.pose >= solver.lower - 1e-12)
    assert np.all(result.pose <= solver.upper + 1e-12)
    free = PoseSolver(sk, params=SolverParams(use_limits=False, use_prior=False,
                                              use_smooth=False))
    q_in = np.clip(q, solver.lower, solver.upper)
    observed = kin.positions(q_in)
    r = free.solve(q_in + 0.02, observed, present, prior=(np.zeros(N_DOF), np.eye(N_DOF)),
                   prev1=np.zeros(N_DOF), prev2=np.zeros(N_DOF), max_iterations=30)
    assert np.nanmax(r.marker_error) < 1e-3  # prior and smoothness really switched off
    with pytest.raises(ValueError):
        SolverParams(lambda_prior=-1.0)


def test_a_dof_the_markers_do_not_see_goes_to_the_neighbours_mean(standard):
    """Head twist hardly moves a marker (the head's sits near the twist axis: 0.6 mm for 0.5
    rad). Neighbours that differ mostly in head twist put it in the local subspace, where the
    paper's term does not pull: the twist ends wherever its small couplings to the other DoFs
    in the basis put it (9 deg off here, from any start). The subspace term
    (prior_subspace_weight 1) pulls it to the neighbours' mean, here the true pose's."""
    sk, solver, kin = standard
    head_twist = 23
    rng = np.random.default_rng(4)
    truth = _pose(rng, 0.2)
    inside = np.isfinite(solver.lower) & np.isfinite(solver.upper)
    truth = np.where(inside, np.clip(truth, solver.lower + 0.05, solver.upper - 0.05), truth)
    truth[head_twist] = 0.0
    neighbours = truth + rng.normal(scale=0.01, size=(30, N_DOF))
    neighbours[:, head_twist] = rng.normal(scale=0.3, size=30)
    neighbours[:, head_twist] -= neighbours[:, head_twist].mean()
    prior = fit_local_model(neighbours, fixed=(30, 3))
    assert abs(prior.basis[head_twist, 0]) > 0.99  # the twist is the subspace's first direction
    observed = kin.positions(truth)
    errors = {}
    for weight in (0.0, 1.0):
        weighted = PoseSolver(sk, params=SolverParams(prior_subspace_weight=weight))
        for offset in (-0.3, 0.3):
            start = truth.copy()
            start[head_twist] += offset
            result = weighted.solve(start, observed, np.ones(15, dtype=bool), prior,
                                    max_iterations=30)
            assert np.nanmax(result.marker_error) < 1e-3
            errors[weight, offset] = abs(result.pose[head_twist] - truth[head_twist])
    assert max(errors[1.0, -0.3], errors[1.0, 0.3]) < 0.05
    assert min(errors[0.0, -0.3], errors[0.0, 0.3]) > 2 * max(errors[1.0, -0.3], errors[1.0, 0.3])


def test_the_depth_points_normal_matrix_is_their_jacobians(standard):
    """The depth rows are summed bone by bone in 6 x 6 form (`_depth_normal_equations`); the
    normal matrix must be the plain sum over points of w_j (n_j . J_j)^T (n_j . J_j), with J_j
    the point's Jacobian from `PointKinematics` and w_j the Lorentzian's IRLS weight."""
    sk, solver, _ = standard
    rng = np.random.default_rng(4)
    q = _pose(rng)
    surface = _surface(rng, sk, n=300)
    no_markers = np.zeros(15, dtype=bool)
    h = solver.normal_matrix(q, np.zeros((15, 3)), no_markers, surface=surface)
    points, jac = PointKinematics(sk, PointSet(surface.bone, surface.offset)
                                  ).positions_and_jacobian(q)
    rows = np.einsum("jk,jkd->jd", surface.normal, jac)
    r = np.einsum("jk,jk->j", surface.normal, points - surface.target)
    w = surface.weight * 2.0 / (2.0 * surface.sigma_m ** 2 + r ** 2)
    expected = (rows * w[:, None]).T @ rows
    np.testing.assert_allclose(h, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
    assert np.abs(expected[:3, 3:]).max() > 0  # translations and rotations coupled: a real check


def test_the_tracker_takes_the_databases_limits_with_the_prior_and_the_asfs_without():
    """`PoseEstimator` widens the limits to its database's range (`database_limits`) only with
    the prior: IK, the ablation's markers only, keeps the ASF's (within the database's range
    it reached poses no one holds, 19 deg off held out)."""
    with_prior = Tracker.load(options=TrackerOptions()).estimator.solver
    ik = Tracker.load(options=TrackerOptions(use_prior=False, use_smoothness=False))
    lower, upper = pose_limits(ik.estimator.skeleton)
    np.testing.assert_array_equal(ik.estimator.solver.lower, lower)
    np.testing.assert_array_equal(ik.estimator.solver.upper, upper)
    twist, clavicle = dof_index("lhumerus", "rz"), dof_index("lclavicle", "ry")
    assert with_prior.upper[twist] > upper[twist] and with_prior.lower[twist] < lower[twist]
    assert with_prior.lower[clavicle] == with_prior.upper[clavicle]
