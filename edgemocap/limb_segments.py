"""Upper or lower limb part from the tracked pose: on which side of the knee or elbow a pixel is.

The forest's knee and elbow boundaries wander from frame to frame: tracked held-out runs give
14-16% of the lower legs' pixels to the upper leg (`tools/eval_forest.py --tracked`), and the
lower-leg marker, a mode of the lower leg's pixels, moves along the shin with them. While
tracking, the previous pose says where each limb's two segments are. A pixel of a side's
upper or lower part (after `edgemocap.limb_sides` has settled the side) clearly nearer one of
them than the other (by the margin) and within `reach_m` of it gets both parts' probability
on that one; near the joint, where the two segments are about as near, the forest's labels
stand. The segments (`PoseEstimator.predicted_segments`): the leg's upper one hip -> knee, its
lower one knee -> ankle -> toe end (the lower-leg part carries the foot); the arm's shoulder
-> elbow and elbow -> wrist -> hand end.

Chosen on the tuning motions (heldout.TUNING_MOTIONS and TUNING_MOTIONS_2, 120 frames, three
noise seeds; deg / MPJPE mm / mAP@10cm % on a treadmill, crossing the room, turning at 90
deg/s, starting back to the camera turning at 45 deg/s, random builds):
- without this step 1.32 / 6.8 / 99.8, 2.50 / 15.3 / 90.6, 1.94 / 10.5 / 98.7, 2.20 / 12.6 /
  98.3, 2.22 / 14.2 / 99.5;
- legs and arms, margin 0.04 m (shipped) 1.32 / 6.7 / 99.8, 2.35 / 14.7 / 90.8, 1.90 / 10.3 /
  98.8, 2.25 / 11.8 / 98.4, 2.15 / 13.7 / 99.6; the tracked labels (`tools/eval_forest.py
  --tracked --frames 120 --motions tuning`) 82.2 -> 84.2% of pixels right (the lower legs
  76 -> 84-86%), markers' 90th percentile 11.9 -> 10.7 cm;
- the legs only 1.32 / 6.7, 2.48 / 16.0, 1.96 / 10.6, 2.21 / 11.6, 2.21 / 14.2 (deg / mm);
- margin 0.02 m 1.32 / 6.7, 2.35 / 14.6, 1.87 / 10.2, 2.16 / 12.6, 2.14 / 13.6; 0.06 m 1.33 /
  6.8, 2.39 / 14.7, 1.98 / 10.6, 2.26 / 12.3, 2.16 / 13.6.
Not kept: the same split on single frames, by the first pass's upper and lower markers (no
pose; the nearer marker by the margin, then mean-shift again): tuning, 40 frames, 77.5 ->
78.6% of pixels right but markers' 90th percentile 14.7 -> 15.1 cm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap._numba import jit
from edgemocap.frames import PART_INDEX
from edgemocap.limb_sides import back_project, give_to_nearer, segment_distance, too_weak

CHAINS = ("leg", "arm")
# per chain, per side (left, right): the upper and the lower part
_UPPER = np.array([[PART_INDEX[f"{s}_upper_{c}"] for s in "lr"] for c in CHAINS], np.int64)
_LOWER = np.array([[PART_INDEX[f"{s}_lower_{c}"] for s in "lr"] for c in CHAINS], np.int64)


@dataclass(frozen=True)
class LimbSegmentParams:
    """margin_m: a pixel must be this much nearer one segment than the other; reach_m: and at
    most this far from it. min_probability: as `limb_sides.LimbSideParams`."""

    margin_m: float = 0.04
    reach_m: float = 0.20
    min_probability: float = 0.1


@jit
def _assign(rows, cols, probs, depth, fx, fy, cx, cy, joints, margin, reach, min_probability,
            upper, lower):
    moved = 0.0
    for i in range(rows.shape[0]):
        z = -1.0  # the pixel's point, back-projected when a limb first needs it
        px = py = 0.0
        for c in range(upper.shape[0]):
            for s in range(2):
                u, lo = upper[c, s], lower[c, s]
                if too_weak(probs, i, u, lo, min_probability):
                    continue
                if z < 0.0:
                    px, py, z = back_project(depth, rows[i], cols[i], fx, fy, cx, cy)
                j = joints[c, s]
                d_upper = segment_distance(px, py, z, j[0], j[1])
                d_lower = min(segment_distance(px, py, z, j[1], j[2]),
                              segment_distance(px, py, z, j[2], j[3]))
                moved += give_to_nearer(probs, i, u, lo, d_upper, d_lower, margin, reach)
    return moved


def assign_limb_segments(parts, depth: np.ndarray, intrinsics, joints_camera: np.ndarray,
                         params: LimbSegmentParams | None = None) -> float:
    """Move upper/lower limb probability to the predicted segment, in place (`parts.probs`).

    parts: `PartProbabilities` of this frame; depth: the frame's depth (metres);
    joints_camera: (2, 2, 4, 3) per chain of `CHAINS`, per side (left, right), the four joints
    along it on the previous pose (hip, knee, ankle, toe end; shoulder, elbow, wrist, hand
    end), camera frame (`PoseEstimator.predicted_segments`). Returns the probability mass
    moved (pixels' worth).
    """
    params = params or LimbSegmentParams()
    joints = np.ascontiguousarray(joints_camera, dtype=np.float64)
    if joints.shape != (len(CHAINS), 2, 4, 3):
        raise ValueError(f"joints_camera must be ({len(CHAINS)}, 2, 4, 3), got {joints.shape}")
    return float(_assign(parts.rows, parts.cols, parts.probs, depth, float(intrinsics.fx),
                         float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy),
                         joints, params.margin_m, params.reach_m, params.min_probability,
                         _UPPER, _LOWER))


def warmup() -> None:
    probs = np.zeros((1, len(PART_INDEX)), np.float32)
    probs[0, _UPPER[0, 0]] = probs[0, _LOWER[0, 0]] = 0.5
    joints = np.zeros((len(CHAINS), 2, 4, 3))
    joints[..., 1:, 1] = 1.0
    _assign(np.zeros(1, np.int32), np.zeros(1, np.int32), probs, np.ones((1, 1), np.float32),
            1.0, 1.0, 0.0, 0.0, joints, 0.04, 0.2, 0.1, _UPPER, _LOWER)
