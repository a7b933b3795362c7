"""The 36-DoF pose vector of the method, and its mapping from and to AMC frames.

q (36,) float64: root translation in metres (world, Y up), then joint angles in radians, in the
order of `POSE_DOFS`. The other CMU dofs are held at their rest value (0), except that the spine
(lowerback, upperback, thorax) is folded into `upperback` and the neck (lowerneck, upperneck,
head) into `lowerneck` rx/rz + `head` ry, so the chest and head keep their orientation.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from edgemocap.skeleton.asf import AmcMotion
from edgemocap.skeleton.skeleton import Skeleton

POSE_DOFS: tuple[tuple[str, str], ...] = (
    ("root", "tx"), ("root", "ty"), ("root", "tz"),
    ("root", "rx"), ("root", "ry"), ("root", "rz"),
    ("upperback", "rx"), ("upperback", "ry"), ("upperback", "rz"),
    ("lclavicle", "ry"), ("lclavicle", "rz"),
    ("rclavicle", "ry"), ("rclavicle", "rz"),
    ("lhumerus", "rx"), ("lhumerus", "ry"), ("lhumerus", "rz"),
    ("rhumerus", "rx"), ("rhumerus", "ry"), ("rhumerus", "rz"),
    ("lradius", "rx"), ("rradius", "rx"),
    ("lowerneck", "rx"), ("lowerneck", "rz"),
    ("head", "ry"),
    ("lfemur", "rx"), ("lfemur", "ry"), ("lfemur", "rz"),
    ("rfemur", "rx"), ("rfemur", "ry"), ("rfemur", "rz"),
    ("ltibia", "rx"), ("rtibia", "rx"),
    ("lfoot", "rx"), ("lfoot", "rz"),
    ("rfoot", "rx"), ("rfoot", "rz"),
)
N_DOF = len(POSE_DOFS)
assert N_DOF == 36
ROOT_TRANSLATION = slice(0, 3)
ROOT_ROTATION = slice(3, 6)
BODY_ANGLES = slice(6, 36)  # joint angles that do not depend on where the performer stands
POSE_BONES = tuple(dict.fromkeys(bone for bone, _ in POSE_DOFS))
# The bones whose AMC rotations are folded into one pose bone (chain order).
FOLDED_CHAINS = {
    "upperback": ("lowerback", "upperback", "thorax"),
    "lowerneck": ("lowerneck", "upperneck", "head"),
}
_AXIS = {"rx": 0, "ry": 1, "rz": 2}


def dof_index(bone: str, dof: str) -> int:
    return POSE_DOFS.index((bone, dof))


def dof_table(skeleton: Skeleton) -> np.ndarray:
    """(B, 3) int32: for each bone and rotation axis x/y/z, the index into q, or -1."""
    table = -np.ones((skeleton.n_bones, 3), dtype=np.int32)
    for i, (bone, dof) in enumerate(POSE_DOFS):
        if dof in _AXIS:
            table[skeleton.index(bone), _AXIS[dof]] = i
    return table


def pose_limits(skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds (36,) in pose units from the ASF limits (inf where none).

    A folded dof gets the sum of its chain's limits, since the chain's rotations add up.
    """
    lower = np.full(N_DOF, -np.inf)
    upper = np.full(N_DOF, np.inf)
    for i, (bone, dof) in enumerate(POSE_DOFS):
        if bone == "root":
            continue
        chain = FOLDED_CHAINS.get(bone, (bone,))
        if bone == "head":  # the whole neck chain's twist (`pose_from_amc`)
            chain = FOLDED_CHAINS["lowerneck"]
        lo = hi = 0.0
        for name in chain:
            if name not in skeleton.names:
                continue
            b = skeleton.index(name)
            if dof in skeleton.dofs[b]:
                a, z = skeleton.limits_deg[b][skeleton.dofs[b].index(dof)]
                lo, hi = lo + a, hi + z
        if lo < hi:
            lower[i], upper[i] = np.radians(lo), np.radians(hi)
    return lower, upper


def database_limits(skeleton: Skeleton, poses) -> tuple[np.ndarray, np.ndarray]:
    """The solver's joint limits: the ASF's (`pose_limits`) widened to the range of the pose
    database's `poses` (N, 36), and a body dof the database never moves held at its value.

    CMU's captures leave their own ASF limits: in the shipped database the left humerus' rz
    is outside (-90, 90) deg on 20% of the poses, the right's on 15%, the feet's rz on 11% and
    17% (their rx and the femurs' up to 3%, the humerus rx up to 12%). The ASF's alone clip
    the truth there (held out, the first 120 frames: by 2.3 deg on average for the left
    humerus rz and each foot's rz, 1.4 for the left humerus rx) where the solver cannot reach
    it. The clavicles are the other way: the captures never move them (every database pose
    has them at 0; a shrug is in the humerus), so the solver moving them only took up the
    markers' noise (1.5-2 deg each). Held, their error is 0: 4 of the 30 body dofs the
    joint-angle error averages over (held out on a treadmill 1.69 deg over the 30, 1.96 over
    the other 26).

    Tuning motions, three seeds (deg / MPJPE mm / mAP@10cm %: treadmill, crossing the room,
    turning, back start, random builds):
      the ASF's limits: 2.11 / 8.2 / 99.6, 3.16 / 15.7 / 90.3, 2.75 / 12.0 / 98.4, 3.02 /
        14.8 / 97.7, 2.95 / 15.1 / 99.2;
      none: 1.88 / 7.8 / 99.7, 3.29 / 16.7 / 90.2, 2.60 / 12.1 / 98.4, 3.09 / 16.6 / 97.4,
        2.84 / 14.9 / 99.3;
      the ASF's, the head's fixed (its twist is the whole neck chain's, `pose_from_amc`:
        summed as for the folded chains, not the head bone's +-30 deg alone): 2.04 / 8.1 /
        99.6, 3.14 / 16.0 / 90.2, 2.69 / 11.9 / 98.4, 3.06 / 15.7 / 97.5, 2.88 / 14.9 / 99.2;
      widened to the database's range: 1.76 / 7.5 / 99.7, 3.02 / 15.9 / 90.2, 2.36 / 10.9 /
        98.5, 2.75 / 14.8 / 97.5, 2.69 / 14.5 / 99.3;
      and the clavicles held (these limits): 1.54 / 7.4 / 99.7, 2.73 / 15.7 / 90.2, 2.16 /
        11.2 / 98.4, 2.51 / 14.2 / 97.5, 2.41 / 14.6 / 99.3 (a scratch copy of the change;
        the committed code, re-run a session later: 1.54 / 7.4 / 99.7, 2.79 / 16.2 / 90.1,
        2.17 / 11.2 / 98.5, 2.48 / 14.1 / 97.5, 2.41 / 14.6 / 99.3, twice the same).
    The database's angles wrapped into the 360 deg around each ASF range's centre first (some
    captures' humerus and foot angles run to +-1,700 deg, the same rotations) were no better
    (treadmill 1.76 / 7.5, turning 2.37 / 11.2, widened to the database's range), so the
    database keeps the captures' own angles, the ones the truth is compared in."""
    lower, upper = pose_limits(skeleton)
    poses = np.asarray(poses, dtype=np.float64)
    low, high = poses.min(axis=0), poses.max(axis=0)
    lower, upper = np.minimum(lower, low), np.maximum(upper, high)
    still = high - low < 1e-6
    still[ROOT_TRANSLATION] = still[ROOT_ROTATION] = False
    held = 0.5 * (low + high)
    return np.where(still, held, lower), np.where(still, held, upper)


def _local_rotations(amc: AmcMotion, skeleton: Skeleton, bone: str) -> np.ndarray:
    """(F, 3, 3) local rotations C M C^T of one bone over a motion (identity if absent)."""
    n = amc.n_frames
    if bone not in amc.channels or bone not in skeleton.names:
        return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    b = skeleton.index(bone)
    values = np.radians(amc.channels[bone])
    angles = np.zeros((n, 3))
    for j, dof in enumerate(skeleton.dofs[b]):
        if dof in _AXIS:
            angles[:, _AXIS[dof]] = values[:, j]
    m = Rotation.from_euler("xyz", angles).as_matrix()  # extrinsic x, y, z: Rz Ry Rx
    c = skeleton.axis_rotations[b]
    return c @ m @ c.T


def _angles_in_frame(local: np.ndarray, skeleton: Skeleton, bone: str) -> np.ndarray:
    """Inverse of the above: (F, 3) rx, ry, rz of a local rotation in `bone`'s axis frame."""
    c = skeleton.axis_rotations[skeleton.index(bone)]
    m = c.T @ local @ c
    return Rotation.from_matrix(m).as_euler("xyz")


def pose_from_amc(amc: AmcMotion, skeleton: Skeleton) -> np.ndarray:
    """(F, 36) pose vectors from an AMC motion of a skeleton with the CMU bone set."""
    n = amc.n_frames
    q = np.zeros((n, N_DOF))
    root = amc.channels.get("root")
    if root is None:
        raise ValueError(f"{amc.path}: no root channel")
    root_dofs = skeleton.dofs[0]
    metres = _metres_per_unit(skeleton)
    for j, dof in enumerate(root_dofs):
        if dof in ("tx", "ty", "tz"):
            q[:, "xyz".index(dof[1])] = root[:, j] * metres
        elif dof in _AXIS:
            q[:, 3 + _AXIS[dof]] = np.radians(root[:, j])
    for bone in POSE_BONES[1:]:
        if bone == "head":  # filled from the folded neck chain
            continue
        chain = FOLDED_CHAINS.get(bone)
        if chain is None:
            angles = np.zeros((n, 3))
            if bone in amc.channels:
                b = skeleton.index(bone)
                for j, dof in enumerate(skeleton.dofs[b]):
                    if dof in _AXIS:
                        angles[:, _AXIS[dof]] = np.radians(amc.channels[bone][:, j])
        else:
            local = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
            for name in chain:
                local = local @ _local_rotations(amc, skeleton, name)
            angles = _angles_in_frame(local, skeleton, bone)
            if bone == "lowerneck":  # the neck chain's twist goes to the head's single dof
                q[:, dof_index("head", "ry")] = angles[:, 1]
        for i, (b_name, dof) in enumerate(POSE_DOFS):
            if b_name == bone:
                q[:, i] += angles[:, _AXIS[dof]]
    return q


# AMC files are in ASF length units; the Skeleton knows metres only. CMU files use 0.45.
CMU_METRES_PER_UNIT = (1.0 / 0.45) * 0.0254


def _metres_per_unit(skeleton: Skeleton) -> float:
    return CMU_METRES_PER_UNIT


def angle_layout(skeleton: Skeleton) -> tuple[tuple[str, tuple[int, ...]], ...]:
    """What `angles_by_bone` lists, worked out once per skeleton: (bone, the pose-vector index
    of each of its ASF rotation dofs in ASF order, -1 for one the pose vector holds fixed)."""
    by_bone: dict[str, dict[str, int]] = {}
    for i, (bone, dof) in enumerate(POSE_DOFS):
        if dof in _AXIS:
            by_bone.setdefault(bone, {})[dof] = i
    return tuple((bone, tuple(index.get(d, -1) for d in skeleton.dofs[skeleton.index(bone)]
                              if d in _AXIS))
                 for bone, index in by_bone.items())


def angles_by_bone(q: np.ndarray, skeleton: Skeleton,
                   layout: tuple | None = None) -> dict[str, list[float]]:
    """{bone: values in degrees in that bone's ASF dof order} for one pose (JSONL `angles`).

    Every bone of the pose vector with rotation dofs is listed; a dof of the ASF that the pose
    vector holds fixed is 0. The root lists its rotation only (translation is in `joints`).
    layout: `angle_layout(skeleton)`, for a caller that makes many (the tracker, per frame).
    """
    degrees = np.degrees(np.asarray(q, dtype=np.float64)).tolist()
    return {bone: [degrees[i] if i >= 0 else 0.0 for i in index]
            for bone, index in (layout or angle_layout(skeleton))}


def amc_frame_from_pose(q: np.ndarray, skeleton: Skeleton) -> dict[str, list[float]]:
    """One AMC frame {bone: values in ASF dof order, degrees / ASF units} from a pose.

    Bones the pose vector does not drive get their rest value 0.
    """
    frame: dict[str, list[float]] = {}
    per_bone = angles_by_bone(q, skeleton)
    for b, bone in enumerate(skeleton.names):
        dofs = skeleton.dofs[b]
        if not dofs:
            continue
        if bone == "root":
            values = []
            for dof in dofs:
                if dof in ("tx", "ty", "tz"):
                    values.append(float(q["xyz".index(dof[1])] / CMU_METRES_PER_UNIT))
                else:
                    values.append(float(np.degrees(q[3 + _AXIS[dof]])))
            frame[bone] = values
        else:
            frame[bone] = per_bone.get(bone, [0.0] * len(dofs))
    return frame
