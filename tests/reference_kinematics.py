"""Slow, obviously-correct forward kinematics with SciPy rotations, one bone at a time."""

import numpy as np
from scipy.spatial.transform import Rotation

from edgemocap.skeleton.pose import POSE_DOFS


def reference_fk(skeleton, q):
    """(B, 3) bone starts, (B, 3) ends, (B, 3, 3) world rotations for one pose."""
    angles = {}
    for i, (bone, dof) in enumerate(POSE_DOFS):
        if dof.startswith("r"):
            angles.setdefault(bone, [0.0, 0.0, 0.0])["xyz".index(dof[1])] = q[i]
    starts, ends, rots = [], [], []
    for b, name in enumerate(skeleton.names):
        c = skeleton.axis_rotations[b]
        m = Rotation.from_euler("xyz", angles.get(name, [0.0, 0.0, 0.0])).as_matrix()
        local = c @ m @ c.T
        p = skeleton.parents[b]
        if p < 0:
            world, start = local, np.asarray(q[:3], dtype=float)
        else:
            world, start = rots[p] @ local, ends[p]
        starts.append(start)
        rots.append(world)
        ends.append(start + skeleton.lengths[b] * world @ skeleton.directions[b])
    return np.array(starts), np.array(ends), np.array(rots)
