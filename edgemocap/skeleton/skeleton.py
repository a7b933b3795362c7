"""The skeleton as arrays, in metres: the shape of a body, kept apart from per-frame poses.

Glossary (the whole geometry code follows it):
- World frame of a motion: right-handed, Y up, metres (CMU's frame, scaled to metres).
- Bone b has a rest direction `directions[b]` (unit, world-aligned rest frame), a length in
  metres and an axis frame C_b (`axis_rotations[b]`, from the ASF `axis` line).
- A bone's local rotation for dof angles (rx, ry, rz) is L_b = C_b Rz(rz) Ry(ry) Rx(rx) C_b^T;
  its world rotation W_b = W_parent L_b; it starts at its parent's end and ends at
  start + length * W_b direction. At the zero pose every W_b is the identity (CMU's T-pose).
- Euler angles in radians inside the package, degrees in files.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from edgemocap.skeleton.asf import AsfSkeleton, read_asf


def euler_matrix(angles_rad, order: str = "XYZ") -> np.ndarray:
    """Rotation applying the angles about fixed axes in `order` (x first for "XYZ").

    For "XYZ" that is Rz @ Ry @ Rx, the ASF convention for both `axis` and dof values.
    """
    out = np.eye(3)
    for axis_name, angle in zip(order.upper(), angles_rad):
        out = axis_rotation("XYZ".index(axis_name), angle) @ out
    return out


def axis_rotation(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == 0:
        return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    if axis == 1:
        return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


@dataclass(frozen=True)
class Skeleton:
    """Bone hierarchy and rest geometry. Bone 0 is 'root' (length 0); parents[b] < b.

    names: CMU bone names. parents: (B,) int32, -1 for the root.
    directions: (B, 3) float64 unit rest directions. lengths: (B,) float64 metres.
    axis_rotations: (B, 3, 3) float64 C_b. dofs: per bone, the ASF dof names in file order.
    limits_deg: per bone, one (min, max) per dof.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    directions: np.ndarray
    lengths: np.ndarray
    axis_rotations: np.ndarray
    dofs: tuple[tuple[str, ...], ...]
    limits_deg: tuple[tuple[tuple[float, float], ...], ...]
    name: str = "skeleton"

    @property
    def n_bones(self) -> int:
        return len(self.names)

    def index(self, bone: str) -> int:
        try:
            return self.names.index(bone)
        except ValueError:
            raise KeyError(f"skeleton has no bone {bone!r}") from None

    def children(self, bone: int) -> list[int]:
        return [int(i) for i in np.flatnonzero(self.parents == bone)]

    def offsets(self) -> np.ndarray:
        """(B, 3) rest bone vectors length * direction, metres."""
        return self.directions * self.lengths[:, None]

    def with_lengths(self, lengths_by_name: dict[str, float]) -> Skeleton:
        """A copy with some bone lengths replaced (metres), e.g. from a calibration."""
        lengths = self.lengths.copy()
        for bone, value in lengths_by_name.items():
            lengths[self.index(bone)] = float(value)
        return replace(self, lengths=lengths)

    def scaled(self, factor: float) -> Skeleton:
        return replace(self, lengths=self.lengths * float(factor))

    def lengths_by_name(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.lengths)}

    @staticmethod
    def from_asf(asf: AsfSkeleton | str) -> Skeleton:
        if not isinstance(asf, AsfSkeleton):
            asf = read_asf(asf)
        order = asf.bone_order()
        index = {name: i for i, name in enumerate(order)}
        scale = asf.metres_per_unit
        parents, directions, lengths, axes, dofs, limits = [], [], [], [], [], []
        for name in order:
            bone = asf.bones[name]
            parents.append(-1 if asf.parent[name] is None else index[asf.parent[name]])
            directions.append(bone.direction)
            lengths.append(bone.length * scale)
            if name == "root":
                axes.append(euler_matrix(np.radians(asf.root_orientation_deg),
                                         asf.root_axis_order))
            else:
                axes.append(euler_matrix(np.radians(bone.axis_deg), bone.axis_order))
            dofs.append(bone.dofs)
            limits.append(bone.limits_deg)
        return Skeleton(
            names=tuple(order),
            parents=np.asarray(parents, dtype=np.int32),
            directions=np.asarray(directions, dtype=np.float64),
            lengths=np.asarray(lengths, dtype=np.float64),
            axis_rotations=np.asarray(axes, dtype=np.float64),
            dofs=tuple(dofs),
            limits_deg=tuple(limits),
            name=asf.name,
        )

    def height_estimate(self) -> float:
        """Standing height (metres): the head top above the lowest foot point at the zero pose."""
        from edgemocap.skeleton.kinematics import rest_bone_ends

        ends = rest_bone_ends(self)
        return float(ends[:, 1].max() - min(ends[:, 1].min(), 0.0)) + 0.03  # heel/sole + scalp
