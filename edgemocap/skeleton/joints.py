"""The joint positions of the pose stream (interfaces.md): `root` and the END points of bones."""

from __future__ import annotations

import numpy as np

from edgemocap.skeleton.kinematics import KinematicModel, forward_kinematics
from edgemocap.skeleton.pose import angles_by_bone
from edgemocap.skeleton.skeleton import Skeleton

JOINT_BONES = (
    "lhipjoint", "rhipjoint", "lfemur", "rfemur", "ltibia", "rtibia", "lfoot", "rfoot",
    "lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head", "lclavicle",
    "rclavicle", "lhumerus", "rhumerus", "lradius", "rradius", "lhand", "rhand",
)
JOINT_NAMES = ("root",) + JOINT_BONES


def joint_indices(skeleton: Skeleton) -> np.ndarray:
    return np.array([skeleton.index(b) for b in JOINT_BONES], dtype=np.int64)


def joint_positions(skeleton: Skeleton | KinematicModel, poses, bone_index=None) -> np.ndarray:
    """(N, 23, 3) or (23, 3) world positions in JOINT_NAMES order (root first)."""
    fk = forward_kinematics(skeleton, poses)
    if bone_index is None:
        bone_index = joint_indices(skeleton)
    ends = fk.bone_end[..., bone_index, :]
    root = fk.bone_start[..., :1, :]
    return np.concatenate([root, ends], axis=-2)


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (..., 3) points."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def camera_joints(skeleton: Skeleton | KinematicModel, pose: np.ndarray,
                  camera_from_world: np.ndarray, bone_index=None) -> dict[str, list[float]]:
    """The `joints` of one JSONL frame: {name: [x, y, z]} camera frame, metres to the micrometre
    (per frame: pass a `KinematicModel` and `joint_indices` built once)."""
    camera = transform_points(camera_from_world, joint_positions(skeleton, pose, bone_index))
    return dict(zip(JOINT_NAMES, np.round(camera, 6).tolist()))


def pose_record(skeleton: Skeleton, pose: np.ndarray, camera_from_world: np.ndarray) -> dict:
    """The `joints` (camera frame, metres) and `angles` (degrees) keys of one JSONL frame."""
    return {
        "joints": camera_joints(skeleton, pose, camera_from_world),
        "angles": {b: [round(v, 4) for v in vals]
                   for b, vals in angles_by_bone(pose, skeleton).items()},
    }
