"""A body model for synthetic depth: rounded primitives carried by the bones of a Skeleton.

Every primitive is a capsule in a locally scaled frame (the same shape test covers round limbs,
the elliptic torso and pelvis, the flat hands and feet and the egg-shaped head):

    primitive = { x : dist(S A (x - p0), segment [0, (0, 0, L / r_c)]) <= 1 }

with A the rows (u, v, w) of `axes` (w along p1 - p0, u and v across it), L = |p1 - p0| and
S = diag(1 / r_u, 1 / r_v, 1 / r_c), r_c = min(r_u, r_v). So the cross-section is an ellipse of
half-axes r_u (along u) and r_v (along v) and the two ends are half-ellipsoids with half-axes
(r_u, r_v, r_c). A round capsule has r_u = r_v. S A is linear, so a ray x = o + t d maps to a ray
with the same parameter t: a renderer can intersect in the unit frame and keep t.

Frames and units follow `edgemocap.skeleton.skeleton`: world frame, Y up, metres. Primitives are
built once per (skeleton, shape) as templates in the rest frame of their bone (world-aligned at
the zero pose, since every W_b is the identity there) and posed by W_b and the bone start.
Part labels follow `markerset.PART_BONES` (label k = BODY_PARTS[k - 1]).

Sizes are those of an adult of 1.70 m at girth 1 (upper arm 4.7 cm, thigh 8.2 cm, chest
half-widths 15.5 x 10.5 cm), scaled by the skeleton's standing height / 1.70 and by the shape.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from edgemocap._numba import jit
from edgemocap.frames import PART_INDEX
from edgemocap.markerset import PART_BONES
from edgemocap.skeleton.kinematics import KinematicModel, _pose_one
from edgemocap.skeleton.pose import N_DOF
from edgemocap.skeleton.skeleton import Skeleton

REFERENCE_HEIGHT_M = 1.70
BONE_PART = {bone: part for part, bones in PART_BONES.items() for bone in bones}


@dataclass(frozen=True)
class BodyShape:
    """Body-shape parameters on top of a skeleton's bone lengths.

    height_scale: multiplies every bone length (`Skeleton.scaled`), 1 = the skeleton as given.
    girth: thin 0.8 .. heavy 1.4; multiplies torso, pelvis and limb radii (neck ^0.7, head,
        hands and feet ^0.3).
    torso_depth: extra factor on the front-back half-depth of chest and pelvis.
    limb_girth: extra factor on arm and leg radii.
    head_scale: factor on the head's radii.
    """

    height_scale: float = 1.0
    girth: float = 1.0
    torso_depth: float = 1.0
    limb_girth: float = 1.0
    head_scale: float = 1.0

    def __post_init__(self):
        for name, lo, hi in (("height_scale", 0.5, 2.0), ("girth", 0.5, 2.0),
                             ("torso_depth", 0.5, 2.0), ("limb_girth", 0.5, 2.0),
                             ("head_scale", 0.5, 2.0)):
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ValueError(f"BodyShape.{name} must be in [{lo}, {hi}], got {value}")

    @staticmethod
    def random(rng: np.random.Generator) -> BodyShape:
        """A plausible random adult build (for training variety)."""
        return BodyShape(
            height_scale=float(rng.uniform(0.92, 1.08)),
            girth=float(rng.uniform(0.8, 1.4)),
            torso_depth=float(rng.uniform(0.85, 1.2)),
            limb_girth=float(rng.uniform(0.9, 1.12)),
            head_scale=float(rng.uniform(0.93, 1.07)),
        )

    def apply_to(self, skeleton: Skeleton) -> Skeleton:
        return skeleton if self.height_scale == 1.0 else skeleton.scaled(self.height_scale)


@dataclass(frozen=True)
class Primitives:
    """Posed primitives, world frame (or any frame the caller transformed them to).

    p0, p1: (P, 3) float64 segment ends, metres. radii: (P, 2) float64 r_u, r_v, metres.
    axes: (P, 3, 3) float64, rows u, v, w (unit, w = direction p0 -> p1).
    labels: (P,) uint8 part label 1..15. bones: (P,) int32 carrying bone index.
    """

    p0: np.ndarray
    p1: np.ndarray
    radii: np.ndarray
    axes: np.ndarray
    labels: np.ndarray
    bones: np.ndarray

    def __len__(self) -> int:
        return int(self.p0.shape[0])

    def transformed(self, transform: np.ndarray) -> Primitives:
        """The primitives in another frame: x' = R x + t for a (4, 4) rigid `transform`."""
        rot, t = transform[:3, :3], transform[:3, 3]
        return replace(self, p0=self.p0 @ rot.T + t, p1=self.p1 @ rot.T + t,
                       axes=np.ascontiguousarray(self.axes @ rot.T))

    def part_centres(self, n_parts: int = 15) -> np.ndarray:
        """(n_parts, 3) volume-weighted centroid of each part's primitives (label k -> row
        k - 1), NaN for a part with none: "the part's centre on the true body"."""
        length = np.linalg.norm(self.p1 - self.p0, axis=1)
        r_min = self.radii.min(axis=1)
        # scaled capsule: elliptic cylinder plus two half-ellipsoid caps; symmetric about its
        # middle, so each primitive's centroid is its segment's midpoint
        volume = np.pi * self.radii[:, 0] * self.radii[:, 1] * (length + 4.0 / 3.0 * r_min)
        mid = 0.5 * (self.p0 + self.p1)
        out = np.full((n_parts, 3), np.nan)
        for k in range(1, n_parts + 1):
            sel = self.labels == k
            if sel.any():
                out[k - 1] = (volume[sel, None] * mid[sel]).sum(axis=0) / volume[sel].sum()
        return out

    def lowest_point(self, labels=None) -> float:
        """Lowest world y over the primitives (optionally only those with the given labels)."""
        keep = np.ones(len(self), bool) if labels is None else np.isin(self.labels, labels)
        low = np.inf
        for i in np.flatnonzero(keep):
            # Extent of the scaled capsule along world y: |A^T S^-1 e_y| per end.
            r = np.array([self.radii[i, 0], self.radii[i, 1], self.radii[i, :].min()])
            ext = np.sqrt(((self.axes[i][:, 1] * r) ** 2).sum())
            low = min(low, self.p0[i, 1] - ext, self.p1[i, 1] - ext)
        return float(low)


def _frame(w: np.ndarray, u_hint: np.ndarray | None) -> np.ndarray:
    w = w / np.linalg.norm(w)
    if u_hint is None:
        u_hint = np.array([1.0, 0, 0]) if abs(w[0]) < 0.9 else np.array([0, 0, 1.0])
    u = u_hint - (u_hint @ w) * w
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(w, u), w])


@dataclass(frozen=True)
class _Templates:
    bone: np.ndarray  # (P,) int32
    p0: np.ndarray  # (P, 3) rest-frame offsets from the bone start
    p1: np.ndarray
    radii: np.ndarray  # (P, 2)
    axes: np.ndarray  # (P, 3, 3) rest frame rows u, v, w
    labels: np.ndarray  # (P,) uint8


def _build_templates(skeleton: Skeleton, shape: BodyShape) -> _Templates:
    size = skeleton.height_estimate() / REFERENCE_HEIGHT_M
    g = shape.girth
    limb = size * g * shape.limb_girth
    trunk = size * g
    rows: list[tuple] = []
    names = set(skeleton.names)
    X, Y, Z = np.eye(3)

    def vec(bone: str) -> np.ndarray:
        b = skeleton.index(bone)
        return skeleton.lengths[b] * skeleton.directions[b]

    def add(bone, p0, p1, ru, rv=None, u_hint=None):
        if bone not in names:
            return
        p0 = np.asarray(p0, float)
        p1 = np.asarray(p1, float)
        w = p1 - p0
        if np.linalg.norm(w) < 1e-6:  # a sphere / ellipsoid: any axis along the bone
            w = skeleton.directions[skeleton.index(bone)].copy()
            if np.linalg.norm(w) < 1e-6:
                w = Y.copy()
        rows.append((skeleton.index(bone), p0, p1, ru, ru if rv is None else rv,
                     _frame(w, u_hint), PART_INDEX[BONE_PART[bone]] + 1))

    def along(bone, a, b, r):
        v = vec(bone)
        add(bone, a * v, b * v, r)

    # Head: egg from the chin (upperneck start) to the scalp above the head bone's end.
    if {"head", "upperneck"} <= names:
        hs = size * g**0.3 * shape.head_scale
        ru, rv = 0.078 * hs, 0.095 * hs
        top = vec("head") + 0.015 * size * skeleton.directions[skeleton.index("head")]
        bottom = -0.95 * vec("upperneck")
        w = (top - bottom) / np.linalg.norm(top - bottom)
        fwd = 0.012 * hs * Z
        rc = min(ru, rv)
        add("head", bottom + rc * w + fwd, top - rc * w + fwd, ru, rv, X)
    if "lowerneck" in names:
        add("lowerneck", -0.25 * vec("lowerneck"), vec("lowerneck"), 0.058 * size * g**0.7)
    # Torso: three elliptic cylinders along the spine, wider and deeper towards the chest.
    depth = shape.torso_depth
    for bone, half_w, half_d, top_cut in (("lowerback", 0.135, 0.10, 0.0),
                                          ("upperback", 0.146, 0.105, 0.0),
                                          ("thorax", 0.155, 0.105, 0.04)):
        if bone in names:
            v = vec(bone)
            p1 = v - top_cut * size * v / np.linalg.norm(v)
            add(bone, np.zeros(3), p1, half_w * trunk, half_d * trunk * depth, X)
    # Pelvis halves: lateral elliptic cylinders from the midline to each hip joint.
    for bone in ("lhipjoint", "rhipjoint"):
        if bone in names:
            hip = vec(bone)
            centre = np.array([0.0, 0.55 * hip[1], 0.2 * hip[2] - 0.01 * size])
            end = centre + np.array([hip[0], 0.0, 0.0])
            add(bone, centre, end, 0.095 * trunk, 0.105 * trunk * depth, Y)
    for s in ("l", "r"):
        # Shoulder: the outer clavicle and the deltoid cap over the top of the arm.
        if f"{s}clavicle" in names:
            v = vec(f"{s}clavicle")
            # Lowered a little: the shoulder line slopes from the neck, not up to the joint.
            add(f"{s}clavicle", 0.4 * v, v - 0.02 * size * Y, 0.05 * size * g)
        # The arm starts a little below the joint, so its round top does not stand above it.
        along(f"{s}humerus", 0.12, 0.5, 0.047 * limb)
        along(f"{s}humerus", 0.5, 1.0, 0.040 * limb)
        along(f"{s}radius", 0.0, 1.0, 0.040 * limb)
        along(f"{s}wrist", 0.0, 1.0, 0.030 * limb)
        # Hand: a flat paddle, palm down at the T-pose (wide along Z, thin along Y).
        if f"{s}hand" in names:
            hand = size * g**0.3
            d = skeleton.directions[skeleton.index(f"{s}hand")]
            length = 0.108 * skeleton.height_estimate()
            thick = 0.014 * hand
            add(f"{s}hand", 0.01 * size * d, (length - thick) * d, 0.042 * hand, thick, Z)
        if f"{s}thumb" in names:
            d = skeleton.directions[skeleton.index(f"{s}thumb")]
            add(f"{s}thumb", 0.01 * size * d, 0.05 * size * d, 0.011 * size * g**0.3)
        along(f"{s}femur", 0.0, 0.45, 0.082 * limb)
        along(f"{s}femur", 0.45, 1.0, 0.060 * limb)
        along(f"{s}tibia", 0.0, 0.35, 0.056 * limb)
        along(f"{s}tibia", 0.35, 1.0, 0.040 * limb)
        # Foot: a flat sole from the heel (behind and below the ankle) to the toe tips.
        if f"{s}foot" in names:
            foot = size * g**0.3
            toes = vec(f"{s}foot") + (vec(f"{s}toes") if f"{s}toes" in names else 0.0)
            heel = np.array([0.0, -0.045, -0.03]) * size
            tip = toes + np.array([0.0, -0.012, -0.03]) * size
            add(f"{s}foot", heel, tip, 0.045 * foot, 0.032 * foot, X)
    bone, p0, p1, ru, rv, axes, labels = zip(*rows)
    return _Templates(
        np.asarray(bone, np.int32), np.asarray(p0, np.float64), np.asarray(p1, np.float64),
        np.stack([np.asarray(ru, np.float64), np.asarray(rv, np.float64)], axis=1),
        np.ascontiguousarray(np.asarray(axes, np.float64)), np.asarray(labels, np.uint8),
    )


@jit
def _pose_templates(q, parents, offsets, axis_rotations, dof_index, t_bone, t_p0, t_p1, t_axes,
                    p0, p1, axes):
    """FK of one pose (the kinematics module's serial `_pose_one`: no thread launch per frame)
    then every template moved by its bone: x_world = start_b + W_b x_rest, rows a_world = W_b a."""
    n_bones = parents.shape[0]
    rot = np.empty((n_bones, 3, 3))
    start = np.empty((n_bones, 3))
    end = np.empty((n_bones, 3))
    axis_world = np.empty((n_bones, 3, 3))
    _pose_one(q, parents, offsets, axis_rotations, dof_index, rot, start, end, axis_world)
    for i in range(t_bone.shape[0]):
        b = t_bone[i]
        for k in range(3):
            p0[i, k] = start[b, k]
            p1[i, k] = start[b, k]
            for j in range(3):
                p0[i, k] += rot[b, k, j] * t_p0[i, j]
                p1[i, k] += rot[b, k, j] * t_p1[i, j]
        for r in range(3):
            for k in range(3):
                acc = 0.0
                for j in range(3):
                    acc += rot[b, k, j] * t_axes[i, r, j]
                axes[i, r, k] = acc


class BodyModel:
    """Primitive templates of one (skeleton, shape), posed per frame by `primitives(pose)`."""

    def __init__(self, skeleton: Skeleton, shape: BodyShape | None = None):
        self.shape = shape or BodyShape()
        self.skeleton = self.shape.apply_to(skeleton)
        self.kinematics = KinematicModel.of(self.skeleton)
        self.templates = _build_templates(self.skeleton, self.shape)

    def __len__(self) -> int:
        return int(self.templates.bone.shape[0])

    def primitives(self, pose) -> Primitives:
        """World-frame primitives for one 36-DoF pose (metres, radians)."""
        q = np.ascontiguousarray(pose, dtype=np.float64)
        if q.shape != (N_DOF,):
            raise ValueError(f"pose must have shape ({N_DOF},), got {q.shape}")
        t = self.templates
        m = self.kinematics
        n = len(self)
        p0 = np.empty((n, 3))
        p1 = np.empty((n, 3))
        axes = np.empty((n, 3, 3))
        _pose_templates(q, m.parents, m.offsets, m.axis_rotations, m.dof_index, t.bone, t.p0,
                        t.p1, t.axes, p0, p1, axes)
        return Primitives(p0, p1, t.radii.copy(), axes, t.labels.copy(), t.bone.copy())


def warmup() -> None:
    """Compile the posing kernel on a two-bone skeleton's arrays."""
    parents = np.array([-1, 0], dtype=np.int32)
    offsets = np.array([[0.0, 0, 0], [0, 1.0, 0]])
    axes = np.ascontiguousarray(np.broadcast_to(np.eye(3), (2, 3, 3)))
    dofs = np.array([[3, 4, 5], [6, 7, 8]], dtype=np.int32)
    out = (np.empty((1, 3)), np.empty((1, 3)), np.empty((1, 3, 3)))
    _pose_templates(np.zeros(N_DOF), parents, offsets, axes, dofs, np.array([1], np.int32),
                    np.zeros((1, 3)), np.ones((1, 3)), axes[:1].copy(), *out)


def body_primitives(skeleton: Skeleton, pose, shape: BodyShape | None = None) -> Primitives:
    """World-frame primitives of `skeleton` in `pose` (build a `BodyModel` to pose many frames)."""
    return BodyModel(skeleton, shape).primitives(pose)
