"""The 15 body parts: which bones make each part, and each part's virtual-marker anchor.

A part's marker is the 3D centre of that body region, a point fixed in one bone's frame (or, for
the lower legs, a blend of a point on the shin and one on the foot, `ANCHOR_BLENDS`): the
forward kinematics of these anchors, f(q; s, v) in the method, is what the solver fits to the
mean-shift markers. The fraction in `PART_ANCHORS` places the anchor along the bone (0 = start,
1 = end), so it scales with the performer's bone lengths; calibration may add per-part offsets
v, which move the anchor by v at the rest pose.
"""

from __future__ import annotations

import numpy as np

from edgemocap.frames import BODY_PARTS
from edgemocap.skeleton.kinematics import PointSet
from edgemocap.skeleton.skeleton import Skeleton

# part -> (anchor bone, fraction along that bone). Lower arm and lower leg include hand and foot.
PART_ANCHORS: dict[str, tuple[str, float]] = {
    "head": ("head", 0.2),
    "neck": ("lowerneck", 0.9),
    "l_shoulder": ("lclavicle", 0.85),
    "r_shoulder": ("rclavicle", 0.85),
    "l_upper_arm": ("lhumerus", 0.5),
    "r_upper_arm": ("rhumerus", 0.5),
    "l_lower_arm": ("lradius", 0.6),
    "r_lower_arm": ("rradius", 0.6),
    "torso": ("upperback", 0.6),
    "l_waist": ("lhipjoint", 0.7),
    "r_waist": ("rhipjoint", 0.7),
    "l_upper_leg": ("lfemur", 0.5),
    "r_upper_leg": ("rfemur", 0.5),
    "l_lower_leg": ("ltibia", 0.6),
    "r_lower_leg": ("rtibia", 0.6),
}
assert tuple(PART_ANCHORS) == BODY_PARTS

# part -> (second bone, its weight w, fraction along it): the anchor is (1 - w) x the point
# above + w x this one. The lower-leg label covers the foot, and the mode of its wide kernel
# (`markers.BANDWIDTH_M`) is the shin and foot's visible centroid, which moves with the foot's
# pitch; a point fixed on the shin cannot follow it (true labels, tuning motions: knees 8.3-8.8
# deg against 4.3-4.7 with perfect markers; fitted to true-label markers, the residual median
# 3.4 -> 2.8 cm, 90th percentile 12.9 -> 11.7 cm). Chosen on the tuning motions (14 x 120
# frames, marker table re-measured for each; angle deg / MPJPE mm), the foot point at the toe
# joint (fraction 1; 0.5 at w 0.7: 6.75 / 41.05): on a treadmill w 0 / 0.2 / 0.3 / 0.4 / 0.5 /
# 0.6 / 0.7 / 0.8: 6.94 / 6.93 / 6.83 / 6.79 / 6.81 / 6.69 / 6.60 / 6.67 deg, 41.46 / 41.70 /
# 41.09 / 40.87 / 40.63 / 40.12 / 39.79 / 40.77 mm; but turning at 90 deg/s (w 0 / 0.3 / 0.5 /
# 0.7: 64.7 / 63.2 / 66.5 / 77.4 mm) the larger weights fail: from behind the foot is hidden
# and the visible centroid is the shin's. At 0.3 (table measured twice) every scene is better:
# treadmill 6.94 -> 6.84 deg, 41.46 -> 41.19 mm; turning 8.85 -> 8.71 deg, 64.7 -> 64.2 mm;
# crossing the room 8.68 -> 8.56 deg, 69.0 -> 67.2 mm (knees 10.5 / 11.7 -> 9.8 / 11.1 deg).
ANCHOR_BLENDS: dict[str, tuple[str, float, float]] = {
    "l_lower_leg": ("lfoot", 0.3, 1.0),
    "r_lower_leg": ("rfoot", 0.3, 1.0),
}

# part -> the CMU bones whose surface carries that part's label (the body model uses this).
PART_BONES: dict[str, tuple[str, ...]] = {
    "head": ("upperneck", "head"),
    "neck": ("lowerneck",),
    "l_shoulder": ("lclavicle",),
    "r_shoulder": ("rclavicle",),
    "l_upper_arm": ("lhumerus",),
    "r_upper_arm": ("rhumerus",),
    "l_lower_arm": ("lradius", "lwrist", "lhand", "lfingers", "lthumb"),
    "r_lower_arm": ("rradius", "rwrist", "rhand", "rfingers", "rthumb"),
    "torso": ("lowerback", "upperback", "thorax"),
    "l_waist": ("lhipjoint",),
    "r_waist": ("rhipjoint",),
    "l_upper_leg": ("lfemur",),
    "r_upper_leg": ("rfemur",),
    "l_lower_leg": ("ltibia", "lfoot", "ltoes"),
    "r_lower_leg": ("rtibia", "rfoot", "rtoes"),
}


def mirrored_part(part: str) -> str:
    """The body part on the other side ("l_upper_arm" <-> "r_upper_arm"); central parts map to themselves."""
    side = {"l_": "r_", "r_": "l_"}.get(part[:2])
    return side + part[2:] if side else part


# per part (BODY_PARTS order), the index of its mirror (itself for head, neck and torso)
MIRRORED = np.array([BODY_PARTS.index(mirrored_part(p)) for p in BODY_PARTS])
# per part, the part whose marker it takes with the two lower legs exchanged (the others kept)
LOWER_LEGS_EXCHANGED = np.array([BODY_PARTS.index(mirrored_part(p)) if p.endswith("lower_leg")
                                 else i for i, p in enumerate(BODY_PARTS)])
# the same with both legs exchanged, upper and lower (the arms and the trunk kept)
LEGS_EXCHANGED = np.array([BODY_PARTS.index(mirrored_part(p)) if p.endswith("_leg") else i
                           for i, p in enumerate(BODY_PARTS)])


def anchor_terms(part: str, blended: bool = True) -> tuple[tuple[str, float, float], ...]:
    """The anchor of `part` as (bone, fraction along it, weight) terms whose weighted sum it is:
    one term, or two for a blended anchor (`ANCHOR_BLENDS`; blended=False: the first alone)."""
    bone, fraction = PART_ANCHORS[part]
    if not (blended and part in ANCHOR_BLENDS):
        return ((bone, fraction, 1.0),)
    second, weight, second_fraction = ANCHOR_BLENDS[part]
    return ((bone, fraction, 1.0 - weight), (second, second_fraction, weight))


def anchor_points(skeleton: Skeleton, marker_offsets: np.ndarray | None = None,
                  blended: bool = True) -> PointSet:
    """The 15 marker anchors as a PointSet for `PointKinematics`.

    marker_offsets: optional (15, 3) metres added in the anchor bone's rest frame (calibration v);
    on a blended anchor it is carried by the first point, scaled so the anchor moves by v at rest.
    blended=False: every anchor on its one bone (`ANCHOR_BLENDS` ignored).
    """
    bones = np.empty(len(BODY_PARTS), dtype=np.int32)
    offsets = np.empty((len(BODY_PARTS), 3))
    blend = np.zeros((len(BODY_PARTS), 5))
    for i, part in enumerate(BODY_PARTS):
        terms = anchor_terms(part, blended)
        for k, (bone, fraction, weight) in enumerate(terms):
            b = skeleton.index(bone)
            point = fraction * skeleton.lengths[b] * skeleton.directions[b]
            if k == 0:
                bones[i], offsets[i] = b, point
            else:
                blend[i] = (b, weight, *point)
    if marker_offsets is not None:
        # an offset moves the (blended) anchor by itself at rest
        offsets = offsets + (np.asarray(marker_offsets, dtype=np.float64).reshape(-1, 3)
                             / (1.0 - blend[:, 1:2]))
    return PointSet(bones, offsets, blend)


def default_marker_offsets(tpose: bool = False, girth: float | None = None) -> np.ndarray:
    """(15, 3) metres: where mean-shift markers land relative to the anchors on average.

    Measured on synthetic renders by tools/measure_marker_bias.py (data/marker_bias.json): the
    visible-surface mode, pushed back by the part radius, still sits off the anchor (e.g. the
    lower-leg mode is pulled towards the thicker calf). The tracker uses it when no actor file
    is given, and calibration stores it in the actor; calibration's fit starts from the T-pose
    table (`tpose=True`, data/marker_bias_tpose.json, measured on T-poses only).

    girth: the performer's build (`BodyShape.girth`, e.g. from calibration), None when unknown.
    On a heavier performer the torso and waist modes sit further forward and the leg modes
    lower down the bone (per unit girth: torso +11 cm forward, legs 11-12 cm down, measured
    while tracking, the file's girth_slope_m); for a girth above the table's population
    (girth_reference) the offsets move by slope * (girth - reference). Below it the table is
    kept: on the tuning motions with random builds (true build), the slope applied both ways
    made the slighter performers (girth 0.81-1.01) 0.8-3.8 mm worse while the heavy ones gained
    2-9 mm. MPJPE, table / slope both ways / above only: seed 0 24.22 / 21.87 / 21.54 mm (a
    table per girth bin 22.43), seed 1 20.15 / 19.86 / 19.47; the calibrated build, table /
    above only: 24.38 / 21.76, 20.90 / 19.75.
    """
    import json
    from importlib import resources

    from edgemocap.errors import BadFileError

    name = "marker_bias_tpose.json" if tpose else "marker_bias.json"
    path = resources.files("edgemocap") / "data" / name
    data = json.loads(path.read_text())
    if data.get("format") != "edgemocap-marker-bias" or data.get("version") != 1:
        raise BadFileError(f"{path}: not an edgemocap-marker-bias v1 file")
    offsets = np.array([data["offsets_m"][p] for p in BODY_PARTS], dtype=np.float64)
    if girth is not None and not (np.isfinite(girth) and girth > 0):
        raise ValueError(f"girth must be a positive number, got {girth!r}")
    if girth is not None and not tpose and "girth_slope_m" in data:
        slope = np.array([data["girth_slope_m"][p] for p in BODY_PARTS], dtype=np.float64)
        offsets += slope * max(float(girth) - float(data["girth_reference"]), 0.0)
    return offsets


SOLE_BONES = ("lfoot", "rfoot")
# the sole point sits this far below the rest floor level: in the frames the contacts find, the
# true mid-sole point is 1.9 cm up in the median (a walk: the foot is rarely quite flat), so
# pinning it at 0 drew the legs straight (knees 4-5 deg under-flexed, ankles 3-4 cm low).
# Tuning motions (edgemocap eval): 0 / 1.5 / 2 / 2.5 / 4 cm: 6.72 / 6.50 / 6.54 / 6.55 / 6.71
# deg, 45.8 / 45.3 / 45.6 / 45.6 / 45.6 mm; on the second tuning set (heldout.TUNING_MOTIONS_2)
# 0 / 2 cm gave 7.73 / 7.84 deg, 50.7 / 51.1 mm: over both sets a tie, kept for the reason above.
SOLE_DROP_M = 0.02


def sole_points(skeleton: Skeleton, forward_fraction: float = 0.5) -> PointSet:
    """The two sole points (left, right) for floor contacts (`edgemocap.contacts`): under the
    foot bone at `forward_fraction` of its length from the ankle, at floor level when the
    skeleton stands at rest (its ankles ANKLE_HEIGHT_FRACTION of the standing height up, as
    calibration stands it), less SOLE_DROP_M. Tuning motions (edgemocap eval): fraction
    0 / 0.25 / 0.5 / 0.75 gave 47.6 / 46.6 / 45.5 / 45.7 mm."""
    from edgemocap.calibration.fit import ANKLE_HEIGHT_FRACTION, standing_height

    ankle_height = ANKLE_HEIGHT_FRACTION * standing_height(skeleton)
    bones = np.array([skeleton.index(b) for b in SOLE_BONES], dtype=np.int32)
    offsets = np.empty((2, 3))
    for i, b in enumerate(bones):
        half = forward_fraction * skeleton.lengths[b] * skeleton.directions[b]
        offsets[i] = (half[0], -ankle_height - SOLE_DROP_M, half[2])
    return PointSet(bones, offsets)
