"""Bone lengths s and marker offsets v from T-pose markers (method.md, actor calibration).

    (s, v) = argmin sum_t || f(s, v; q*) - a*_t ||^2 + gamma || (H H^T - I)(s - s_mean) ||^2

q* is the T-pose (all joint angles zero) placed at an unknown root position P and heading theta.
At fixed joint angles every marker is linear in the bone lengths (a sum of rest bone vectors),
so for a given theta the problem is linear least squares in (s, v, P); theta comes from a
Procrustes step, and the two alternate until theta settles (a few iterations).
Extra rows, each optional: the sole on the floor, the head top at the measured height, and the
RANSAC-cylinder lengths s0 as a weak pull.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edgemocap.calibration.skeleton_prior import (
    SYMMETRIC_BONES,
    SkeletonPrior,
    expand_lengths,
    expansion_matrix,
    symmetric_lengths,
)
from edgemocap.errors import BadFileError
from edgemocap.frames import BODY_PARTS, N_PARTS
from edgemocap.markerset import anchor_terms
from edgemocap.skeleton.skeleton import Skeleton, axis_rotation

ACTOR_FORMAT = "edgemocap-actor"
ACTOR_VERSION = 1
GAMMA = 0.5
SOLE_HEIGHT_M = 0.02  # the toes' bone end above the floor, in `rest_height`'s definition
# The fit stands the skeleton on the floor by its ankles (tibia ends): ankle height / standing
# height, median over 200 random T-posed performers of the body model (thin to heavy, 150-195
# cm, proportions +-10%; spread +-0.3%); anthropometric tables give 4-5% for adults. The toes'
# end, used before, sits 6 cm up on the model (the sole is under the bones), not 2: that
# stretched every leg by ~4 cm.
ANKLE_HEIGHT_FRACTION = 0.053
SCALP_M = 0.015  # head top above the head bone's end (measured on renders)


@dataclass(frozen=True)
class Actor:
    """A calibrated performer: the content of actor.json."""

    bone_lengths: dict[str, float]  # metres, by CMU bone name
    marker_offsets: np.ndarray  # (15, 3) metres, in the anchor bone's rest frame
    limb_radii: dict[str, float]  # metres, by body part
    height_m: float
    info: dict = field(default_factory=dict)

    def skeleton(self, base: Skeleton) -> Skeleton:
        return base.with_lengths(self.bone_lengths)

    def body_shape(self, skeleton: Skeleton):
        """The performer's build from the calibration's radii (`calibration.build`), on the
        actor's `skeleton`; None when the file has no torso radius."""
        from edgemocap.calibration.build import build_from_radii

        return build_from_radii(self.limb_radii, skeleton)

    def to_json(self) -> dict:
        return {
            "format": ACTOR_FORMAT, "version": ACTOR_VERSION,
            "height_m": round(self.height_m, 4),
            "bone_lengths_m": {k: round(v, 5) for k, v in self.bone_lengths.items()},
            "marker_offsets_m": {p: [round(float(x), 5) for x in self.marker_offsets[i]]
                                 for i, p in enumerate(BODY_PARTS)},
            "limb_radii_m": {k: round(v, 4) for k, v in self.limb_radii.items()},
            "info": self.info,
        }

    def save(self, path) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1) + "\n")
        tmp.replace(path)


def load_actor(path) -> Actor:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise BadFileError(f"{path}: actor file not found") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise BadFileError(f"{path}: not a readable actor JSON ({exc})") from None
    if data.get("format") != ACTOR_FORMAT or data.get("version") != ACTOR_VERSION:
        raise BadFileError(f"{path}: not an {ACTOR_FORMAT} v{ACTOR_VERSION} file "
                           "(make one with `edgemocap calibrate`)")
    try:
        lengths = {str(k): float(v) for k, v in data["bone_lengths_m"].items()}
        offsets = np.array([data["marker_offsets_m"].get(p, [0, 0, 0]) for p in BODY_PARTS],
                           dtype=np.float64)
        radii = {str(k): float(v) for k, v in data.get("limb_radii_m", {}).items()}
        height = float(data["height_m"])
    except (KeyError, TypeError, ValueError) as exc:
        raise BadFileError(f"{path}: malformed actor file ({exc})") from None
    bad = [k for k, v in lengths.items() if not 0.0 <= v < 1.0]
    if bad or offsets.shape != (N_PARTS, 3) or not 0.8 < height < 2.5:
        raise BadFileError(f"{path}: implausible values (bones {bad}, height {height})")
    return Actor(lengths, offsets, radii, height, data.get("info", {}))


def _chain_to(skeleton: Skeleton, bone: int, fraction: float) -> np.ndarray:
    """(3, B): the rest position (T-pose, root at the origin) of the point `fraction` along
    `bone`, as a linear map of the bone lengths."""
    g = np.zeros((3, skeleton.n_bones))
    g[:, bone] = fraction * skeleton.directions[bone]
    a = skeleton.parents[bone]
    while a >= 0:
        g[:, a] = skeleton.directions[a]
        a = skeleton.parents[a]
    return g


def _rest_design(skeleton: Skeleton):
    """Linear maps from bone lengths (B,) to rest positions at the T-pose, root at the origin:
    anchors (15, 3, B), head end (3, B), toes end (3, B), ankles (tibia ends, 3, B)."""

    def chain_to(bone: int, fraction: float) -> np.ndarray:
        return _chain_to(skeleton, bone, fraction)

    anchors = np.stack([sum(weight * chain_to(skeleton.index(bone), fraction)
                            for bone, fraction, weight in anchor_terms(part))
                        for part in BODY_PARTS])
    head = chain_to(skeleton.index("head"), 1.0)
    toes = 0.5 * (chain_to(skeleton.index("ltoes"), 1.0) + chain_to(skeleton.index("rtoes"), 1.0))
    ankles = 0.5 * (chain_to(skeleton.index("ltibia"), 1.0) + chain_to(skeleton.index("rtibia"), 1.0))
    return anchors, head, toes, ankles


def rest_height(skeleton: Skeleton) -> float:
    """A skeleton's size (metres): head end to toe joint, + SOLE_HEIGHT_M + SCALP_M. The
    convention performers are sized by (forest training views, evaluation performers); it
    puts the toe joint 2 cm up, 4 cm under the body model's, so it reads ~2.5% under the
    height a person measures: `standing_height` is that one."""
    _, head, toes, _ = _rest_design(skeleton)
    return float((head - toes)[1] @ skeleton.lengths) + SOLE_HEIGHT_M + SCALP_M


def standing_height(skeleton: Skeleton) -> float:
    """Height (metres) of the head's top above the floor when the skeleton stands as the fit
    stands it: ankles at ANKLE_HEIGHT_FRACTION of this height, the scalp SCALP_M above the
    head's end. What actor.json reports and calibration measures."""
    _, head, _, ankles = _rest_design(skeleton)
    return (float((head - ankles)[1] @ skeleton.lengths) + SCALP_M) / (1.0 - ANKLE_HEIGHT_FRACTION)


@dataclass(frozen=True)
class FitResult:
    actor: Actor
    skeleton: Skeleton
    root_position: np.ndarray
    heading: float
    marker_rms_m: float


def fit_actor(base: Skeleton, prior: SkeletonPrior, markers: np.ndarray, present: np.ndarray,
              measured_height: float | None = None, initial_lengths: dict | None = None,
              limb_radii: dict | None = None, gamma: float = GAMMA,
              offset_weight: float = 2.0, initial_weight: float = 0.0,
              default_offsets: np.ndarray | None = None,
              joint_heights: dict | None = None,
              joint_spans: dict | None = None) -> FitResult:
    """Fit from T-pose markers in the WORLD frame: markers (T, 15, 3), present (T, 15).

    initial_weight: pull towards `initial_lengths` (the RANSAC cylinders' lengths); 0 by
    default: a part's cylinder runs past its joints (the thigh label into the hip), and with
    the label-boundary joints the pull only added error (femur +2 to +5 cm on the evaluation
    performers at 2.0); the cylinders still give the limb radii.
    default_offsets: (15, 3) the typical marker offsets v0 that v is pulled towards (zeros when
    None: markers at the anchors, as with ideal markers in tests).
    joint_heights: {bone: measured height (m) of that bone's END above the floor}, e.g. the
    knees where upper- and lower-leg labels meet: they split femur and tibia, which the
    markers alone leave loose.
    joint_spans: {bone: measured world point of that bone's END}, used only along the T-pose's
    arm axis (the performer's left, from the current heading), e.g. the elbows where upper-
    and lower-arm labels meet: they split humerus and radius.
    """
    offsets_prior = (np.zeros(3 * N_PARTS) if default_offsets is None
                     else np.asarray(default_offsets, dtype=np.float64).reshape(-1))
    markers = np.asarray(markers, dtype=np.float64)
    present = np.asarray(present, dtype=bool)
    counts = present.sum(axis=0)
    seen = counts >= max(1, present.shape[0] // 2)
    if seen.sum() < 10:
        raise ValueError(f"only {int(seen.sum())} body parts seen in the T-pose frames")
    mean_markers = np.zeros((N_PARTS, 3))
    for i in np.flatnonzero(seen):
        mean_markers[i] = np.median(markers[present[:, i], i], axis=0)
    design, head, _toes, ankles = _rest_design(base)
    ankle_height = ANKLE_HEIGHT_FRACTION * (measured_height if measured_height is not None
                                            else standing_height(base))
    expand = expansion_matrix(base)  # (B, 18)
    n_s = len(SYMMETRIC_BONES)
    n_v = 3 * N_PARTS
    n_unknown = n_s + n_v + 3
    # heading from the shoulder line: the performer's left (+x in the body frame) direction
    left = mean_markers[BODY_PARTS.index("l_shoulder")] - mean_markers[BODY_PARTS.index("r_shoulder")]
    theta = float(np.arctan2(-left[2], left[0]))
    s_mean = prior.mean
    projector = prior.residual_projector()
    s0 = symmetric_lengths(base) if initial_lengths is None else np.array(
        [np.mean([initial_lengths.get(b, np.nan) for b in _pair(e)]) for e in SYMMETRIC_BONES])
    solution = None
    for _ in range(6):
        rot = axis_rotation(1, theta)
        rows, rhs = [], []
        for i in np.flatnonzero(seen):
            for k in range(3):
                row = np.zeros(n_unknown)
                row[:n_s] = (rot @ design[i])[k] @ expand
                row[n_s + 3 * i:n_s + 3 * i + 3] = rot[k]
                row[n_s + n_v + k] = 1.0
                rows.append(row)
                rhs.append(mean_markers[i, k])
        w = np.sqrt(gamma)
        for j in range(n_s):
            row = np.zeros(n_unknown)
            row[:n_s] = w * projector[j]
            rows.append(row)
            rhs.append(w * projector[j] @ s_mean)
        w = np.sqrt(offset_weight)
        for j in range(n_v):  # v is pulled towards the typical marker offset v0
            row = np.zeros(n_unknown)
            row[n_s + j] = w
            rows.append(row)
            rhs.append(w * offsets_prior[j])
        w = np.sqrt(initial_weight)
        for j in range(n_s):
            if np.isfinite(s0[j]):
                row = np.zeros(n_unknown)
                row[j] = w
                rows.append(row)
                rhs.append(w * s0[j])
        row = np.zeros(n_unknown)  # standing on the floor: the ankles at ankle_height
        row[:n_s] = 10.0 * ankles[1] @ expand
        row[n_s + n_v + 1] = 10.0
        rows.append(row)
        rhs.append(10.0 * ankle_height)
        if measured_height is not None:
            row = np.zeros(n_unknown)
            row[:n_s] = 10.0 * head[1] @ expand
            row[n_s + n_v + 1] = 10.0
            rows.append(row)
            rhs.append(10.0 * (measured_height - SCALP_M))
        for bone, height in (joint_heights or {}).items():
            row = np.zeros(n_unknown)
            row[:n_s] = 5.0 * _chain_to(base, base.index(bone), 1.0)[1] @ expand
            row[n_s + n_v + 1] = 5.0
            rows.append(row)
            rhs.append(5.0 * height)
        left_axis = rot[:, 0]  # the body's +x (its left) in the world at heading theta
        for bone, point in (joint_spans or {}).items():
            row = np.zeros(n_unknown)
            row[:n_s] = 5.0 * _chain_to(base, base.index(bone), 1.0)[0] @ expand
            row[n_s + n_v:n_s + n_v + 3] = 5.0 * left_axis
            rows.append(row)
            rhs.append(5.0 * float(left_axis @ np.asarray(point, dtype=np.float64)))
        solution, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
        # re-estimate the heading by yaw Procrustes of the model points onto the markers
        s_full = expand @ solution[:n_s]
        v = solution[n_s:n_s + n_v].reshape(N_PARTS, 3)
        model = np.einsum("pkb,b->pk", design, s_full) + v
        idx = np.flatnonzero(seen)
        a = mean_markers[idx] - mean_markers[idx].mean(axis=0)
        m = model[idx] - model[idx].mean(axis=0)
        num = np.sum(m[:, 2] * a[:, 0] - m[:, 0] * a[:, 2])
        den = np.sum(m[:, 0] * a[:, 0] + m[:, 2] * a[:, 2])
        new_theta = float(np.arctan2(num, den))
        if abs(new_theta - theta) < 1e-6:
            theta = new_theta
            break
        theta = new_theta
    s_sym = np.clip(solution[:n_s], 0.005, None)
    v = solution[n_s:n_s + n_v].reshape(N_PARTS, 3)
    root = solution[n_s + n_v:]
    lengths = expand_lengths(s_sym)
    skeleton = base.with_lengths(lengths)
    rot = axis_rotation(1, theta)
    design_fit = np.einsum("pkb,b->pk", design, skeleton.lengths) + v
    predicted = root + design_fit @ rot.T
    rms = float(np.sqrt(np.mean(np.sum((predicted[seen] - mean_markers[seen]) ** 2, axis=1))))
    # marker offsets are stored in the anchor bone's rest frame = world-aligned at the T-pose
    actor = Actor(lengths, v, dict(limb_radii or {}), standing_height(skeleton),
                  {"marker_rms_m": round(rms, 4), "parts_seen": int(seen.sum()),
                   "frames": int(present.shape[0])})
    return FitResult(actor, skeleton, root, theta, rms)


def _pair(entry: str) -> tuple[str, ...]:
    from edgemocap.calibration.skeleton_prior import bones_of

    return bones_of(entry)
