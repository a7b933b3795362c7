import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from reference_kinematics import reference_fk

from edgemocap.markerset import anchor_points
from edgemocap.skeleton.kinematics import KinematicModel, PointKinematics, PointSet, forward_kinematics
from edgemocap.skeleton.pose import N_DOF
from edgemocap.skeleton.standard import standard_skeleton


def random_poses(rng, n, scale=0.8):
    q = rng.normal(0.0, scale, size=(n, N_DOF))
    q[:, :3] = rng.normal(0.0, 1.0, size=(n, 3))
    return q


def test_fk_matches_numpy_reference():
    skel = standard_skeleton()
    q = random_poses(np.random.default_rng(1), 20)
    fk = forward_kinematics(skel, q)
    for n in range(q.shape[0]):
        start, end, rot = reference_fk(skel, q[n])
        assert_allclose(fk.bone_start[n], start, atol=1e-12)
        assert_allclose(fk.bone_end[n], end, atol=1e-12)
        assert_allclose(fk.bone_rotation[n], rot, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_fk_keeps_bone_lengths(seed):
    skel = standard_skeleton()
    q = random_poses(np.random.default_rng(seed), 1, scale=2.0)[0]
    fk = forward_kinematics(skel, q)
    assert_allclose(np.linalg.norm(fk.bone_end - fk.bone_start, axis=1), skel.lengths, atol=1e-12)
    rot = fk.bone_rotation
    assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape),
                    atol=1e-12)


def test_zero_pose_is_rest_pose():
    skel = standard_skeleton()
    fk = forward_kinematics(skel, np.zeros(N_DOF))
    assert_allclose(fk.bone_rotation, np.broadcast_to(np.eye(3), fk.bone_rotation.shape), atol=1e-12)
    head = fk.bone_end[skel.index("head")]
    toes = fk.bone_end[skel.index("ltoes")]
    assert 1.3 < head[1] - toes[1] < 1.9  # a standing adult


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_marker_jacobian_against_central_differences(seed):
    skel = standard_skeleton()
    rng = np.random.default_rng(seed)
    points = anchor_points(skel)
    # add off-axis points so every rotation axis moves something
    extra = PointSet(points.bone, points.offset + rng.normal(0, 0.05, points.offset.shape))
    for pset in (points, extra):
        kin = PointKinematics(skel, pset)
        q = random_poses(rng, 1)[0]
        pos, jac = kin.positions_and_jacobian(q)
        assert_allclose(pos, kin.positions(q))
        h = 1e-6
        numeric = np.empty_like(jac)
        for j in range(N_DOF):
            dq = np.zeros(N_DOF)
            dq[j] = h
            numeric[:, :, j] = (kin.positions(q + dq) - kin.positions(q - dq)) / (2 * h)
        scale = np.abs(numeric).max()
        err = np.abs(jac - numeric).max() / scale
        assert err < 1e-5, err
        # each dof moves at least one marker unless it belongs to a bone no marker depends on
        assert np.count_nonzero(np.abs(jac).sum(axis=(0, 1)) > 0) >= 30


def test_blended_points_are_the_blend_of_their_two_points():
    """A PointSet row with blend weight w is (1 - w) x its own point + w x the point on the
    second bone, positions and Jacobian alike (the lower legs' anchors, `ANCHOR_BLENDS`)."""
    skel = standard_skeleton()
    rng = np.random.default_rng(7)
    n = 6
    first = PointSet(rng.integers(1, skel.n_bones, n).astype(np.int32), rng.normal(0, 0.1, (n, 3)))
    second = PointSet(rng.integers(1, skel.n_bones, n).astype(np.int32), rng.normal(0, 0.1, (n, 3)))
    w = rng.uniform(0.1, 0.9, n)
    blended = PointSet(first.bone, first.offset,
                       np.column_stack([second.bone, w, second.offset]))
    q = random_poses(rng, 1)[0]
    p1, j1 = PointKinematics(skel, first).positions_and_jacobian(q)
    p2, j2 = PointKinematics(skel, second).positions_and_jacobian(q)
    pb, jb = PointKinematics(skel, blended).positions_and_jacobian(q)
    assert_allclose(pb, (1 - w)[:, None] * p1 + w[:, None] * p2, atol=1e-12)
    assert_allclose(jb, (1 - w)[:, None, None] * j1 + w[:, None, None] * j2, atol=1e-12)
    joined = PointSet.join(first, blended)
    assert_allclose(PointKinematics(skel, joined).positions(q), np.concatenate([p1, pb]),
                    atol=1e-12)


def test_lower_leg_anchors_blend_shin_and_foot():
    """The shipped lower-leg anchors move with the foot; the others do not."""
    from edgemocap.frames import PART_INDEX

    skel = standard_skeleton()
    kin = PointKinematics(skel, anchor_points(skel))
    q = np.zeros(N_DOF)
    foot = skel.index("lfoot")
    dofs = KinematicModel.of(skel).dof_index[foot]
    q_foot = q.copy()
    q_foot[dofs[dofs >= 0][0]] = 0.5  # turn the left foot about its first axis
    moved = np.linalg.norm(kin.positions(q_foot) - kin.positions(q), axis=1) > 1e-6
    assert moved[PART_INDEX["l_lower_leg"]] and moved.sum() == 1
    plain = PointKinematics(skel, anchor_points(skel, blended=False))
    assert not np.any(np.linalg.norm(plain.positions(q_foot) - plain.positions(q), axis=1) > 1e-6)


def test_batched_points_match_single():
    skel = standard_skeleton()
    kin = PointKinematics(skel, anchor_points(skel))
    q = random_poses(np.random.default_rng(5), 7)
    batch, jac = kin.positions_and_jacobian(q)
    for n in range(7):
        p, j = kin.positions_and_jacobian(q[n])
        assert_allclose(batch[n], p)
        assert_allclose(jac[n], j)


def test_serial_and_parallel_kernels_give_the_same_bits():
    # few poses take the serial twins of the parallel kernels (kinematics.PARALLEL_MIN_POSES):
    # a frame's single pose must come out exactly as the database's batch does
    from edgemocap.skeleton import kinematics

    skel = standard_skeleton()
    model = KinematicModel.of(skel)
    kin = PointKinematics(skel, anchor_points(skel))
    q = random_poses(np.random.default_rng(11), kinematics.PARALLEL_MIN_POSES)
    batch_fk = forward_kinematics(model, q)  # parallel
    batch_pts, batch_jac = kin.positions_and_jacobian(q)
    for n in (0, 17, kinematics.PARALLEL_MIN_POSES - 1):
        one = forward_kinematics(model, q[n])  # serial
        assert np.array_equal(one.bone_end, batch_fk.bone_end[n])
        assert np.array_equal(one.bone_rotation, batch_fk.bone_rotation[n])
        pts, jac = kin.positions_and_jacobian(q[n])
        assert np.array_equal(pts, batch_pts[n]) and np.array_equal(jac, batch_jac[n])
