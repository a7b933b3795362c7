"""BVH writing and reading (interfaces.md "BVH").

Layout: one BVH joint per skeleton bone, named after the CMU bone and placed at the bone's
START (its parent's end), so the END point of bone X is where X's children (or its End Site)
sit. Joint X's OFFSET is its parent bone's rest vector (length * direction); the root has
6 channels (Xposition Yposition Zposition Zrotation Yrotation Xrotation), every other joint
3 rotation channels in the same Z, Y, X order. With that order the BVH matrix is
Rz Ry Rx, the ASF convention, so a bone whose axis frame C is identity carries its AMC angles
unchanged; in general a joint's channels are the Euler angles of its local rotation C M C^T.
World frame Y up, right-handed; units metres or centimetres (`units`, default cm).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from edgemocap.errors import BadFileError
from edgemocap.skeleton.asf import AmcMotion
from edgemocap.skeleton.kinematics import forward_kinematics
from edgemocap.skeleton.skeleton import Skeleton

UNIT_SCALE = {"m": 1.0, "cm": 100.0}
ROT_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")
POS_CHANNELS = ("Xposition", "Yposition", "Zposition")


def _fmt(value: float) -> str:
    text = f"{value:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def format_frame(values) -> str:
    """One MOTION line: channel values separated by spaces (no newline)."""
    return " ".join(_fmt(float(v)) for v in values)


@dataclass(frozen=True)
class BvhLayout:
    """How a skeleton maps to BVH joints and channels."""

    skeleton: Skeleton
    units: str = "cm"

    @staticmethod
    def from_skeleton(skeleton: Skeleton, units: str = "cm") -> BvhLayout:
        if units not in UNIT_SCALE:
            raise ValueError(f"units must be one of {sorted(UNIT_SCALE)}, got {units!r}")
        return BvhLayout(skeleton, units)

    @property
    def scale(self) -> float:
        return UNIT_SCALE[self.units]

    @property
    def channel_count(self) -> int:
        return 6 + 3 * (self.skeleton.n_bones - 1)

    def hierarchy_text(self) -> str:
        """The HIERARCHY section (ends with a newline, MOTION not included)."""
        skel = self.skeleton
        offsets = skel.offsets() * self.scale
        lines = ["HIERARCHY"]

        def emit(b: int, depth: int) -> None:
            pad = "  " * depth
            p = skel.parents[b]
            offset = np.zeros(3) if p < 0 else offsets[p]
            keyword = "ROOT" if p < 0 else "JOINT"
            lines.append(f"{pad}{keyword} {skel.names[b]}")
            lines.append(f"{pad}{{")
            lines.append(f"{pad}  OFFSET {format_frame(offset)}")
            channels = (POS_CHANNELS + ROT_CHANNELS) if p < 0 else ROT_CHANNELS
            lines.append(f"{pad}  CHANNELS {len(channels)} {' '.join(channels)}")
            kids = skel.children(b)
            for c in kids:
                emit(c, depth + 1)
            if not kids:
                lines.append(f"{pad}  End Site")
                lines.append(f"{pad}  {{")
                lines.append(f"{pad}    OFFSET {format_frame(offsets[b])}")
                lines.append(f"{pad}  }}")
            lines.append(f"{pad}}}")

        emit(0, 0)
        return "\n".join(lines) + "\n"

    def values_from_local(self, root_position: np.ndarray, local_rotations: np.ndarray):
        """(N, channel_count) channel values from root positions (N, 3) in metres and local
        rotations (N, B, 3, 3). Bones are written in depth-first order (= skeleton order)."""
        root_position = np.atleast_2d(root_position)
        n, b = local_rotations.shape[:2]
        euler = Rotation.from_matrix(local_rotations.reshape(-1, 3, 3)).as_euler("ZYX",
                                                                                  degrees=True)
        out = np.empty((n, self.channel_count))
        out[:, :3] = root_position * self.scale
        out[:, 3:] = euler.reshape(n, b * 3)
        return out

    def frame_values(self, pose: np.ndarray, world_transform: np.ndarray | None = None):
        """Channel values (channel_count,) for one 36-DoF pose, or (N, C) for (N, 36).

        world_transform: optional (4, 4) rigid transform applied to the whole body (e.g. to put
        a pose solved in another frame into the BVH world frame).
        """
        pose = np.asarray(pose, dtype=np.float64)
        poses = np.atleast_2d(pose)
        rot = forward_kinematics(self.skeleton, poses).bone_rotation
        root = poses[:, :3]
        if world_transform is not None:
            world_transform = np.asarray(world_transform, dtype=np.float64)
            root = root @ world_transform[:3, :3].T + world_transform[:3, 3]
            rot = world_transform[:3, :3] @ rot  # every bone turns with the body
        local = local_from_world(self.skeleton, rot)
        values = self.values_from_local(root, local)
        return values[0] if pose.ndim == 1 else values


def local_from_world(skeleton: Skeleton, world: np.ndarray) -> np.ndarray:
    """(N, B, 3, 3) local rotations W_parent^T W_b from world rotations."""
    local = world.copy()
    for b in range(1, skeleton.n_bones):
        p = skeleton.parents[b]
        local[:, b] = np.swapaxes(world[:, p], -1, -2) @ world[:, b]
    return local


def amc_local_rotations(amc: AmcMotion, skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Root positions (F, 3) metres and every bone's local rotation (F, B, 3, 3) of an AMC
    motion, with all of its dofs (not only the 36 of the pose vector)."""
    from edgemocap.skeleton.pose import CMU_METRES_PER_UNIT

    n = amc.n_frames
    local = np.broadcast_to(np.eye(3), (n, skeleton.n_bones, 3, 3)).copy()
    root_pos = np.zeros((n, 3))
    for b, bone in enumerate(skeleton.names):
        if bone not in amc.channels:
            continue
        values = amc.channels[bone]
        angles = np.zeros((n, 3))
        for j, dof in enumerate(skeleton.dofs[b]):
            if dof in ("rx", "ry", "rz"):
                angles[:, "xyz".index(dof[1])] = np.radians(values[:, j])
            elif dof in ("tx", "ty", "tz") and b == 0:
                root_pos[:, "xyz".index(dof[1])] = values[:, j] * CMU_METRES_PER_UNIT
        c = skeleton.axis_rotations[b]
        local[:, b] = c @ Rotation.from_euler("xyz", angles).as_matrix() @ c.T
    return root_pos, local


def fk_from_local(skeleton: Skeleton, root_position: np.ndarray, local: np.ndarray):
    """World bone starts/ends (F, B, 3) from local rotations (the full-dof path of `convert`)."""
    n, b = local.shape[:2]
    world = np.empty_like(local)
    start = np.empty((n, b, 3))
    end = np.empty((n, b, 3))
    offsets = skeleton.offsets()
    for i in range(b):
        p = skeleton.parents[i]
        if p < 0:
            world[:, i] = local[:, i]
            start[:, i] = root_position
        else:
            world[:, i] = world[:, p] @ local[:, i]
            start[:, i] = end[:, p]
        end[:, i] = start[:, i] + world[:, i] @ offsets[i]
    return start, end


def write_bvh(path, layout: BvhLayout, values: np.ndarray, frame_time: float) -> None:
    """Write a whole BVH file atomically (temp file + rename)."""
    values = np.atleast_2d(values)
    if values.shape[1] != layout.channel_count:
        raise ValueError(f"expected {layout.channel_count} channels, got {values.shape[1]}")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(layout.hierarchy_text())
        f.write(f"MOTION\nFrames: {values.shape[0]}\nFrame Time: {frame_time:.8f}\n")
        for row in values:
            f.write(format_frame(row) + "\n")
    os.replace(tmp, path)


@dataclass(frozen=True)
class BvhFile:
    """A parsed BVH: joints in file order with parents, offsets, channels, and the motion."""

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray  # (J, 3) file units
    channels: tuple[tuple[str, ...], ...]
    end_sites: dict[int, np.ndarray]  # joint index -> End Site offset
    frame_time: float
    motion: np.ndarray  # (F, total channels)

    def world_positions(self) -> np.ndarray:
        """(F, J, 3) joint positions by BVH forward kinematics (file units)."""
        n_frames = self.motion.shape[0]
        n = len(self.names)
        pos = np.zeros((n_frames, n, 3))
        rot = np.zeros((n_frames, n, 3, 3))
        col = 0
        for j in range(n):
            translation = np.zeros((n_frames, 3))
            local = np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy()
            for ch in self.channels[j]:
                v = self.motion[:, col]
                col += 1
                if ch.endswith("position"):
                    translation[:, "XYZ".index(ch[0])] = v
                else:
                    r = Rotation.from_euler(ch[0].lower(), v[:, None], degrees=True).as_matrix()
                    local = local @ r  # intrinsic: in the listed order
            p = self.parents[j]
            if p < 0:
                pos[:, j] = self.offsets[j] + translation
                rot[:, j] = local
            else:
                pos[:, j] = pos[:, p] + np.einsum("fij,j->fi", rot[:, p], self.offsets[j])
                rot[:, j] = rot[:, p] @ local
        return pos


def read_bvh(path) -> BvhFile:
    """Parse a BVH file. Errors name the file and line."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise BadFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    tokens: list[tuple[str, int]] = []
    lines = text.splitlines()
    motion_line = None
    for line_no, line in enumerate(lines, start=1):
        if line.strip() == "MOTION":
            motion_line = line_no
            break
        tokens.extend((t, line_no) for t in line.split())
    if motion_line is None:
        raise BadFileError(f"{path}: no MOTION section")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []
    i = 0

    def fail(msg, at):
        return BadFileError(f"{path}:{tokens[min(at, len(tokens) - 1)][1]}: {msg}")

    def floats(at, count):
        try:
            return [float(tokens[at + k][0]) for k in range(count)]
        except (ValueError, IndexError):
            raise fail("expected numbers", at) from None

    if not tokens or tokens[0][0] != "HIERARCHY":
        raise BadFileError(f"{path}:1: expected HIERARCHY")
    i = 1
    pending_end = False
    while i < len(tokens):
        tok = tokens[i][0]
        if tok in ("ROOT", "JOINT"):
            names.append(tokens[i + 1][0])
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append(())
            i += 2
        elif tok == "End":
            pending_end = True
            i += 2
        elif tok == "{":
            stack.append(-2 if pending_end else len(names) - 1)
            i += 1
        elif tok == "}":
            if not stack:
                raise fail("unbalanced '}'", i)
            stack.pop()
            pending_end = False
            i += 1
        elif tok == "OFFSET":
            values = floats(i + 1, 3)
            if stack and stack[-1] == -2:
                end_sites[len(names) - 1] = np.array(values)
            else:
                offsets[-1] = values
            i += 4
        elif tok == "CHANNELS":
            try:
                count = int(tokens[i + 1][0])
            except (ValueError, IndexError):
                raise fail("CHANNELS needs a count", i) from None
            channels[-1] = tuple(t for t, _ in tokens[i + 2:i + 2 + count])
            i += 2 + count
        else:
            raise fail(f"unexpected {tok!r}", i)
    if stack:
        raise BadFileError(f"{path}: unbalanced braces in HIERARCHY")
    header = lines[motion_line:motion_line + 2]
    try:
        n_frames = int(header[0].split(":")[1])
        frame_time = float(header[1].split(":")[1])
    except (IndexError, ValueError):
        raise BadFileError(f"{path}:{motion_line + 1}: expected 'Frames:' and 'Frame Time:'") from None
    n_channels = sum(len(c) for c in channels)
    rows = []
    for k, line in enumerate(lines[motion_line + 2:motion_line + 2 + n_frames]):
        try:
            row = [float(v) for v in line.split()]
        except ValueError:
            raise BadFileError(f"{path}:{motion_line + 3 + k}: bad number") from None
        if len(row) != n_channels:
            raise BadFileError(f"{path}:{motion_line + 3 + k}: {len(row)} values, "
                               f"expected {n_channels}")
        rows.append(row)
    if len(rows) != n_frames:
        raise BadFileError(f"{path}: header says {n_frames} frames, file has {len(rows)}")
    return BvhFile(tuple(names), np.array(parents), np.array(offsets), tuple(channels),
                   end_sites, frame_time, np.array(rows).reshape(n_frames, n_channels))
