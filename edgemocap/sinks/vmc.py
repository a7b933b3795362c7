"""VMC protocol (OSC over UDP) performer: one OSC bundle per frame to a VMC marionette
(EVMC4U in Unity, VSeeFace, VMC4UE, ...), default 127.0.0.1:39539.

Each bundle: /VMC/Ext/OK (loaded, calibration state, calibration mode, tracking status),
/VMC/Ext/T (seconds), /VMC/Ext/Root/Pos ("root" at the origin, identity) and, when the frame
has a pose, one /VMC/Ext/Bone/Pos per Unity HumanBodyBones name with the bone's LOCAL
position (metres) and rotation (quaternion x y z w) relative to its Unity parent. The whole
body pose (where the performer stands and faces) is carried by Hips. Frames without a pose send
OK (tracking 0) and T only, so the receiver holds the last pose.

Frames and handedness:
- The tracker's pose is already in our world frame (right-handed, Y up, metres, floor y = 0),
  as for BVH; `world_from_camera` is only needed for camera-frame joints.
- Unity is left-handed, Y up, X right, Z forward. A humanoid faces +Z with its left hand at -X;
  CMU's skeleton faces +Z with its left side at +X. So the conversion mirrors X:
  p_unity = M p, R_unity = M R M with M = diag(-1, 1, 1), which for quaternions is
  (x, y, z, w) -> (x, -y, -z, w).
- CMU's zero pose is the T-pose with every bone rotation the identity, which is also a
  normalised humanoid's (VRM) rest, so local rotations need no rest-pose correction.

The socket is `connect`ed to the configured address: it sends nowhere else, binds nothing
but the ephemeral local port the kernel picks, and a receiver that is not listening shows up as
ConnectionRefusedError from `write` (Linux reports the ICMP "port unreachable" on the next send).
"""

from __future__ import annotations

import socket

import numpy as np
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from edgemocap.frames import PoseResult
from edgemocap.sinks.base import PoseSink

DEFAULT_PORT = 39539
MIRROR_X = np.diag([-1.0, 1.0, 1.0])

# (Unity HumanBodyBones name, CMU bone(s) - the first the skeleton has, Unity parent)
UNITY_BONES: tuple[tuple[str, tuple[str, ...], str | None], ...] = (
    ("Hips", ("root",), None),
    ("Spine", ("lowerback",), "Hips"),
    ("Chest", ("upperback", "thorax"), "Spine"),
    ("Neck", ("lowerneck",), "Chest"),
    ("Head", ("head", "upperneck"), "Neck"),
    ("LeftShoulder", ("lclavicle",), "Chest"),
    ("LeftUpperArm", ("lhumerus",), "LeftShoulder"),
    ("LeftLowerArm", ("lradius",), "LeftUpperArm"),
    ("LeftHand", ("lwrist", "lhand"), "LeftLowerArm"),
    ("RightShoulder", ("rclavicle",), "Chest"),
    ("RightUpperArm", ("rhumerus",), "RightShoulder"),
    ("RightLowerArm", ("rradius",), "RightUpperArm"),
    ("RightHand", ("rwrist", "rhand"), "RightLowerArm"),
    ("LeftUpperLeg", ("lfemur",), "Hips"),
    ("LeftLowerLeg", ("ltibia",), "LeftUpperLeg"),
    ("LeftFoot", ("lfoot",), "LeftLowerLeg"),
    ("LeftToes", ("ltoes",), "LeftFoot"),
    ("RightUpperLeg", ("rfemur",), "Hips"),
    ("RightLowerLeg", ("rtibia",), "RightUpperLeg"),
    ("RightFoot", ("rfoot",), "RightLowerLeg"),
    ("RightToes", ("rtoes",), "RightFoot"),
)


def quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a 3x3 rotation matrix (Shepperd's method)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
                      (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s,
                      (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s,
                      (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s,
                      (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def to_unity_position(p) -> np.ndarray:
    """Right-handed Y-up metres -> Unity (left-handed Y-up) metres: mirror X."""
    return MIRROR_X @ np.asarray(p, dtype=np.float64)


def to_unity_rotation(rotation: np.ndarray) -> np.ndarray:
    """Right-handed rotation matrix -> the Unity quaternion (x, y, z, w) acting the same way on
    mirrored vectors: R_unity = M R M."""
    return quaternion_xyzw(MIRROR_X @ np.asarray(rotation, dtype=np.float64) @ MIRROR_X)


def resolve_unity_bones(names) -> list[tuple[str, int, str | None]]:
    """(Unity name, skeleton bone index, Unity parent) for the bones this skeleton has."""
    index = {name: i for i, name in enumerate(names)}
    out = []
    present = set()
    for unity, candidates, parent in UNITY_BONES:
        bone = next((index[c] for c in candidates if c in index), None)
        if bone is None or (parent is not None and parent not in present):
            continue
        out.append((unity, bone, parent))
        present.add(unity)
    return out


def unity_bone_poses(bone_start: np.ndarray, bone_rotation: np.ndarray,
                     bones: list[tuple[str, int, str | None]], world_from_camera=None):
    """{Unity bone: (local position (3,), local quaternion (4,))} in Unity's frame.

    bone_start (B, 3), bone_rotation (B, 3, 3): forward kinematics in the pose's frame;
    world_from_camera (4, 4) takes that frame to our world frame (identity when None).
    """
    w = np.eye(4) if world_from_camera is None else np.asarray(world_from_camera, float)
    start = bone_start @ w[:3, :3].T + w[:3, 3]
    rotation = w[:3, :3] @ bone_rotation
    by_name = {unity: bone for unity, bone, _ in bones}
    out = {}
    for unity, bone, parent in bones:
        if parent is None:
            local_rot = rotation[bone]
            local_pos = start[bone]
        else:
            p = by_name[parent]
            local_rot = rotation[p].T @ rotation[bone]
            local_pos = rotation[p].T @ (start[bone] - start[p])
        out[unity] = (to_unity_position(local_pos), to_unity_rotation(local_rot))
    return out


def _message(address: str, *args) -> bytes:
    builder = OscMessageBuilder(address=address)
    for arg in args:
        if isinstance(arg, str):
            builder.add_arg(arg, "s")
        elif isinstance(arg, (int, np.integer)) and not isinstance(arg, bool):
            builder.add_arg(int(arg), "i")
        else:
            builder.add_arg(float(arg), "f")
    return builder.build()


def vmc_bundle(t: float, poses: dict | None, tracking: bool) -> bytes:
    """One frame's OSC bundle (bytes). poses: output of `unity_bone_poses`, or None."""
    bundle = OscBundleBuilder(IMMEDIATELY)
    bundle.add_content(_message("/VMC/Ext/OK", 1, 3, 0, 1 if tracking else 0))
    bundle.add_content(_message("/VMC/Ext/T", float(t)))
    bundle.add_content(_message("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                1.0))
    for name, (position, quat) in (poses or {}).items():
        bundle.add_content(_message("/VMC/Ext/Bone/Pos", name, *position, *quat))
    return bundle.build().dgram


class VmcSink(PoseSink):
    """skeleton: the tracker's `Skeleton` (bone names, FK); fk: forward kinematics function
    `fk(skeleton, pose) -> result with bone_start (B,3), bone_rotation (B,3,3)`."""

    name = "vmc"

    def __init__(self, skeleton, host: str = "127.0.0.1", port: int = DEFAULT_PORT, fk=None):
        super().__init__()
        self.skeleton = skeleton
        self.host = host
        self.port = int(port)
        if fk is None:
            from edgemocap.skeleton.kinematics import KinematicModel, forward_kinematics

            model = KinematicModel.of(skeleton)

            def fk(_skeleton, pose):
                return forward_kinematics(model, pose)

        self._fk = fk
        self._bones = resolve_unity_bones(skeleton.names)
        self._socket: socket.socket | None = None
        self.bytes_sent = 0

    def open(self) -> None:
        infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        family, _, _, _, address = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.connect(address)
        self._socket = sock

    def write(self, result: PoseResult) -> None:
        if self._socket is None:
            raise ValueError("VmcSink is not open")
        poses = None
        if result.ok and result.pose is not None:
            fk = self._fk(self.skeleton, np.asarray(result.pose, dtype=np.float64))
            poses = unity_bone_poses(np.asarray(fk.bone_start), np.asarray(fk.bone_rotation),
                                     self._bones)
        data = vmc_bundle(result.t, poses, poses is not None)
        try:
            self._socket.send(data)
        except ConnectionRefusedError as exc:  # an earlier datagram's ICMP "port unreachable"
            raise ConnectionRefusedError(
                exc.errno, f"no VMC receiver listening at {self.host}:{self.port} (yet); "
                "sending goes on") from None
        self.bytes_sent += len(data)
        self.frames += 1

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None
