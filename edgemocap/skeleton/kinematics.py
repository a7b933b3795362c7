"""Forward kinematics of the 36-DoF pose and its analytic Jacobian, as Numba kernels.

Frames and units follow the glossary in `edgemocap.skeleton.skeleton`. Kernels work in float64
(a 36-unknown solve needs it) on batches of poses; `parallel=True` over the batch.

Jacobian of a point p carried by bone b (p = start_b + W_b offset): for a rotation dof of an
ancestor-or-self bone a about its local axis k, dp/dtheta = w x (p - start_a), where w is the
world direction of that axis at the moment it is applied: with L_a = C Rz Ry Rx C^T,
w_x = W_par C Rz Ry e_x, w_y = W_par C Rz e_y, w_z = W_par C e_z. Root translation: identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap._numba import jit, pjit, prange
from edgemocap.skeleton.pose import N_DOF, dof_table
from edgemocap.skeleton.skeleton import Skeleton


@dataclass(frozen=True)
class KinematicModel:
    """The arrays the kernels take, built once per skeleton (`KinematicModel.of(skeleton)`)."""

    parents: np.ndarray  # (B,) int32
    offsets: np.ndarray  # (B, 3) float64 rest bone vectors, metres
    axis_rotations: np.ndarray  # (B, 3, 3) float64
    dof_index: np.ndarray  # (B, 3) int32 index into q for rx/ry/rz, -1 = fixed

    @staticmethod
    def of(skeleton: Skeleton) -> KinematicModel:
        return KinematicModel(
            np.ascontiguousarray(skeleton.parents, dtype=np.int32),
            np.ascontiguousarray(skeleton.offsets(), dtype=np.float64),
            np.ascontiguousarray(skeleton.axis_rotations, dtype=np.float64),
            dof_table(skeleton),
        )


@dataclass(frozen=True)
class FKResult:
    """bone_start, bone_end: (N, B, 3) metres; bone_rotation: (N, B, 3, 3) world rotations."""

    bone_start: np.ndarray
    bone_end: np.ndarray
    bone_rotation: np.ndarray


@jit
def _turn_columns(acc, axis, angle):
    """acc <- acc @ R_axis(angle) in place (R_x, R_y, R_z right-handed): the turn mixes only
    the two columns other than `axis`. Written out because numba's 3x3 `@` allocates and calls
    BLAS: with it the FK of the pose database took ~0.5 s (12 us a pose)."""
    c = np.cos(angle)
    s = np.sin(angle)
    # columns (i, j) with R[i, i] = R[j, j] = c, R[j, i] = s, R[i, j] = -s
    if axis == 0:
        i, j = 1, 2
    elif axis == 1:
        i, j = 2, 0
    else:
        i, j = 0, 1
    for k in range(3):
        a_i = acc[k, i]
        a_j = acc[k, j]
        acc[k, i] = a_i * c + a_j * s
        acc[k, j] = a_j * c - a_i * s


@jit
def _pose_one(q, parents, offsets, axes, dof_index, rot, start, end, axis_world):
    """FK of one pose. Fills rot (B,3,3), start/end (B,3), and axis_world (B,3,3): row k is the
    world direction of bone b's rotation axis k (only meaningful where dof_index >= 0)."""
    n_bones = parents.shape[0]
    acc = np.empty((3, 3))
    for b in range(n_bones):
        p = parents[b]
        c = axes[b]
        # Build W_par C Rz Ry Rx step by step, recording the axis directions on the way.
        if p < 0:
            for k in range(3):
                start[b, k] = q[k]
                for j in range(3):
                    acc[k, j] = c[k, j]
        else:
            for k in range(3):
                start[b, k] = end[p, k]
                for j in range(3):
                    acc[k, j] = (rot[p, k, 0] * c[0, j] + rot[p, k, 1] * c[1, j]
                                 + rot[p, k, 2] * c[2, j])
        for k in range(3):
            axis_world[b, 2, k] = acc[k, 2]
        i = dof_index[b, 2]
        if i >= 0:
            _turn_columns(acc, 2, q[i])
        for k in range(3):
            axis_world[b, 1, k] = acc[k, 1]
        i = dof_index[b, 1]
        if i >= 0:
            _turn_columns(acc, 1, q[i])
        for k in range(3):
            axis_world[b, 0, k] = acc[k, 0]
        i = dof_index[b, 0]
        if i >= 0:
            _turn_columns(acc, 0, q[i])
        for k in range(3):  # rot[b] = acc C^T
            for j in range(3):
                rot[b, k, j] = acc[k, 0] * c[j, 0] + acc[k, 1] * c[j, 1] + acc[k, 2] * c[j, 2]
        for k in range(3):
            end[b, k] = start[b, k] + (
                rot[b, k, 0] * offsets[b, 0] + rot[b, k, 1] * offsets[b, 1]
                + rot[b, k, 2] * offsets[b, 2]
            )


# Fewer poses than this go to the serial twin of a parallel kernel: waking numba's thread team
# (a futex wake per parallel region, `_numba.configure_openmp`) costs more than one pose's
# work. One pose, called in a loop (timeit): `forward_kinematics` 89 -> 5 us, the markers'
# `PointKinematics.positions` likewise; `Tracker.with_pose` (a written frame's joints and
# angles) 190 -> 27 us with the angles' layout kept too. A frame makes several such calls
# (the joints written, twice with the look-ahead; the prediction; the markers' error; the BVH
# and VMC sinks); tracking the bundled walk, the two settings alternated in one process (10
# runs each): frames a second x1.005 on one thread, x1.025 pipelined (paired medians), the
# same output to the bit (JSONL and BVH of a 60-frame recording).
PARALLEL_MIN_POSES = 64


@pjit
def _forward_kinematics(poses, parents, offsets, axes, dof_index, rot, start, end):
    n_bones = parents.shape[0]
    for n in prange(poses.shape[0]):
        axis_world = np.empty((n_bones, 3, 3))
        _pose_one(poses[n], parents, offsets, axes, dof_index, rot[n], start[n], end[n],
                  axis_world)


@jit
def _forward_kinematics_serial(poses, parents, offsets, axes, dof_index, rot, start, end):
    axis_world = np.empty((parents.shape[0], 3, 3))
    for n in range(poses.shape[0]):
        _pose_one(poses[n], parents, offsets, axes, dof_index, rot[n], start[n], end[n],
                  axis_world)


@jit
def _add_point_jacobian(m, b, weight, px, py, pz, start, axis_world, dof_index, ancestors, jac):
    """jac[m] += weight * d(point on bone b at (px, py, pz))/dq over the rotation dofs."""
    for a in range(ancestors.shape[1]):
        if not ancestors[b, a]:
            continue
        d0 = px - start[a, 0]
        d1 = py - start[a, 1]
        d2 = pz - start[a, 2]
        for ax in range(3):
            i = dof_index[a, ax]
            if i < 0:
                continue
            w0 = axis_world[a, ax, 0]
            w1 = axis_world[a, ax, 1]
            w2 = axis_world[a, ax, 2]
            jac[m, 0, i] += weight * (w1 * d2 - w2 * d1)
            jac[m, 1, i] += weight * (w2 * d0 - w0 * d2)
            jac[m, 2, i] += weight * (w0 * d1 - w1 * d0)


@jit
def _place_on_bone(b, ox, oy, oz, rot, start, out, m):
    """out[m] <- start[b] + rot[b] (ox, oy, oz): a point fixed on bone b at that rest-frame
    offset, placed by the frames `_pose_one` left in rot, start."""
    for k in range(3):
        out[m, k] = start[b, k] + (rot[b, k, 0] * ox + rot[b, k, 1] * oy + rot[b, k, 2] * oz)


@jit
def _points_one(q, parents, offsets, axes, dof_index, point_bone, point_offset, point_blend,
                ancestors, points, jac, want_jac, rot, start, end, axis_world):
    """Marker points of one pose (M,3) and, if want_jac, their Jacobian (M,3,36).
    point_blend (M, 5): [second bone, its weight w, offset on it (3)]; with w > 0 the point is
    (1 - w) x (the point on point_bone) + w x (the point on the second bone)."""
    _pose_one(q, parents, offsets, axes, dof_index, rot, start, end, axis_world)
    n_points = point_bone.shape[0]
    second = np.empty((1, 3))  # a blended point's place on its second bone
    for m in range(n_points):
        b = point_bone[m]
        w = point_blend[m, 1]
        b2 = int(point_blend[m, 0])
        _place_on_bone(b, point_offset[m, 0], point_offset[m, 1], point_offset[m, 2], rot,
                       start, points, m)
        if w > 0.0:
            _place_on_bone(b2, point_blend[m, 2], point_blend[m, 3], point_blend[m, 4], rot,
                           start, second, 0)
        p2 = second[0]
        if want_jac:
            for k in range(3):
                for j in range(jac.shape[2]):
                    jac[m, k, j] = 0.0
                jac[m, k, k] = 1.0  # root translation
            _add_point_jacobian(m, b, 1.0 - w, points[m, 0], points[m, 1], points[m, 2], start,
                                axis_world, dof_index, ancestors, jac)
            if w > 0.0:
                _add_point_jacobian(m, b2, w, p2[0], p2[1], p2[2], start, axis_world,
                                    dof_index, ancestors, jac)
        if w > 0.0:
            for k in range(3):
                points[m, k] = (1.0 - w) * points[m, k] + w * p2[k]


@pjit
def _marker_points(poses, parents, offsets, axes, dof_index, point_bone, point_offset,
                   point_blend, ancestors, points, jac, want_jac):
    n_bones = parents.shape[0]
    for n in prange(poses.shape[0]):
        rot = np.empty((n_bones, 3, 3))
        start = np.empty((n_bones, 3))
        end = np.empty((n_bones, 3))
        axis_world = np.empty((n_bones, 3, 3))
        _points_one(poses[n], parents, offsets, axes, dof_index, point_bone, point_offset,
                    point_blend, ancestors, points[n], jac[n], want_jac, rot, start, end,
                    axis_world)


@jit
def _marker_points_serial(poses, parents, offsets, axes, dof_index, point_bone, point_offset,
                          point_blend, ancestors, points, jac, want_jac):
    n_bones = parents.shape[0]
    rot = np.empty((n_bones, 3, 3))
    start = np.empty((n_bones, 3))
    end = np.empty((n_bones, 3))
    axis_world = np.empty((n_bones, 3, 3))
    for n in range(poses.shape[0]):
        _points_one(poses[n], parents, offsets, axes, dof_index, point_bone, point_offset,
                    point_blend, ancestors, points[n], jac[n], want_jac, rot, start, end,
                    axis_world)


def _as_poses(poses) -> tuple[np.ndarray, bool]:
    poses = np.asarray(poses, dtype=np.float64)
    single = poses.ndim == 1
    poses = np.ascontiguousarray(np.atleast_2d(poses))
    if poses.shape[1] != N_DOF:
        raise ValueError(f"poses must have {N_DOF} columns, got shape {poses.shape}")
    return poses, single


def forward_kinematics(skeleton: Skeleton | KinematicModel, poses) -> FKResult:
    """Bone starts, ends and world rotations for (N, 36) or (36,) poses (leading axis kept)."""
    model = skeleton if isinstance(skeleton, KinematicModel) else KinematicModel.of(skeleton)
    poses, single = _as_poses(poses)
    n, b = poses.shape[0], model.parents.shape[0]
    rot = np.empty((n, b, 3, 3))
    start = np.empty((n, b, 3))
    end = np.empty((n, b, 3))
    kernel = _forward_kinematics if n >= PARALLEL_MIN_POSES else _forward_kinematics_serial
    kernel(poses, model.parents, model.offsets, model.axis_rotations, model.dof_index, rot, start,
           end)
    if single:
        return FKResult(start[0], end[0], rot[0])
    return FKResult(start, end, rot)


def ancestor_table(parents: np.ndarray) -> np.ndarray:
    """(B, B) bool: ancestors[b, a] is True when bone a is b or an ancestor of b."""
    n = parents.shape[0]
    table = np.zeros((n, n), dtype=np.bool_)
    for b in range(n):
        a = b
        while a >= 0:
            table[b, a] = True
            a = parents[a]
    return table


@dataclass(frozen=True)
class PointSet:
    """Points fixed in bone frames: point m = start of bone[m] + W_bone offset[m] (rest frame);
    or, where blend[m, 1] = w > 0, a blend of two such points: (1 - w) x that point + w x the
    point at offset blend[m, 2:5] on bone blend[m, 0] (a marker that moves with two bones)."""

    bone: np.ndarray  # (M,) int32
    offset: np.ndarray  # (M, 3) float64 metres, in the bone's rest (world-aligned) frame
    blend: np.ndarray | None = None  # (M, 5) float64 [bone, weight, offset x, y, z] or None

    def blend_table(self) -> np.ndarray:
        """(M, 5) float64 blend rows, zero weight where the point is plain."""
        if self.blend is None:
            return np.zeros((np.asarray(self.bone).shape[0], 5))
        return np.ascontiguousarray(self.blend, dtype=np.float64).reshape(-1, 5)

    @staticmethod
    def join(*sets: PointSet) -> PointSet:
        """The points of several sets, in order."""
        return PointSet(np.concatenate([p.bone for p in sets]).astype(np.int32),
                        np.concatenate([p.offset for p in sets]).astype(np.float64),
                        np.concatenate([p.blend_table() for p in sets]))


class PointKinematics:
    """FK and Jacobian of a fixed set of marker points on a skeleton (built once, reused)."""

    def __init__(self, skeleton: Skeleton, points: PointSet):
        self.model = KinematicModel.of(skeleton)
        self.points = PointSet(np.ascontiguousarray(points.bone, dtype=np.int32),
                               np.ascontiguousarray(points.offset, dtype=np.float64),
                               points.blend_table())
        self.ancestors = ancestor_table(self.model.parents)
        self._empty_jac = np.empty((1, 1, 3, N_DOF))

    @property
    def n_points(self) -> int:
        return int(self.points.bone.shape[0])

    def positions(self, poses) -> np.ndarray:
        """(N, M, 3) or (M, 3) world positions of the points."""
        poses, single = _as_poses(poses)
        out = np.empty((poses.shape[0], self.n_points, 3))
        jac = np.empty((poses.shape[0], 1, 3, N_DOF))
        self._run(poses, out, jac, False)
        return out[0] if single else out

    def positions_and_jacobian(self, poses):
        """Positions (N, M, 3) and Jacobians (N, M, 3, 36) (leading axis dropped for one pose)."""
        poses, single = _as_poses(poses)
        out = np.empty((poses.shape[0], self.n_points, 3))
        jac = np.empty((poses.shape[0], self.n_points, 3, N_DOF))
        self._run(poses, out, jac, True)
        if single:
            return out[0], jac[0]
        return out, jac

    def _run(self, poses, out, jac, want_jac):
        m = self.model
        kernel = _marker_points if poses.shape[0] >= PARALLEL_MIN_POSES else _marker_points_serial
        kernel(poses, m.parents, m.offsets, m.axis_rotations, m.dof_index, self.points.bone,
               self.points.offset, self.points.blend, self.ancestors, out, jac, want_jac)


def rest_bone_ends(skeleton: Skeleton) -> np.ndarray:
    """(B, 3) bone end positions at the zero pose (root at the origin)."""
    return forward_kinematics(skeleton, np.zeros(N_DOF)).bone_end


def warmup() -> None:
    """Compile the kernels on a two-bone toy skeleton."""
    parents = np.array([-1, 0], dtype=np.int32)
    offsets = np.array([[0.0, 0, 0], [0, 1.0, 0]])
    axes = np.ascontiguousarray(np.broadcast_to(np.eye(3), (2, 3, 3)))
    dofs = np.array([[3, 4, 5], [6, 7, 8]], dtype=np.int32)
    poses = np.zeros((2, N_DOF))
    rot = np.empty((2, 2, 3, 3)); start = np.empty((2, 2, 3)); end = np.empty((2, 2, 3))  # noqa: E702
    anc = ancestor_table(parents)
    pts = np.empty((2, 1, 3)); jac = np.empty((2, 1, 3, N_DOF))  # noqa: E702
    for fk, points in ((_forward_kinematics, _marker_points),
                       (_forward_kinematics_serial, _marker_points_serial)):
        fk(poses, parents, offsets, axes, dofs, rot, start, end)
        points(poses, parents, offsets, axes, dofs, np.array([1], dtype=np.int32),
               np.zeros((1, 3)), np.array([[0.0, 0.5, 0.0, 0.0, 0.1]]), anc, pts, jac, True)
