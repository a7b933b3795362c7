"""Left/right leg labels from the tracked pose: which leg a lower-leg pixel belongs to.

In depth the two lower legs look alike, and the forest gives 17-25% of a lower leg's pixels to
the other one (held-out renders, tools/eval_forest.py); mean-shift then pulls both lower-leg
markers towards the wrong leg, and the knees and ankles follow. While tracking, the previous
pose says where each leg is. A pixel clearly nearer one predicted leg (by at least `margin_m`)
and within `reach_m` of it has the other side's lower-leg probability moved to this side.
Where the predicted legs are close (crossing, feet together) the margin leaves the forest's
labels alone, so a prediction that is a little off is not enforced there; the upper legs,
which the forest seldom confuses (2% of markers), are not touched.

The predicted leg of a side is two segments through the solver's own points on the previous
pose (`PoseEstimator.predicted_legs`): upper-leg marker anchor -> lower-leg anchor -> sole.

The failure mode: a pose tracked with its legs swapped is kept (the step enforces what the
pose says). Scored per frame on held-out runs that cross the view (`tools/eval_forest.py
--tracked`), lower-leg marker swaps rose from 9.5% to 17%, though tracking was still better on
average; skipping frames where the forest's sides disagree with the prediction did worse on
the tuning motions (42.0-42.7 vs 41.1 mm), so there is no such check.

Chosen on the tuning motions (heldout.TUNING_MOTIONS and TUNING_MOTIONS_2, 14 motions, 90
frames each, never the held-out ones): without this step 45.8 mm MPJPE, 7.13 deg, mAP@10cm
92.1%; with margin 0.05 / 0.10 / 0.15 m: 42.2 / 41.1 / 41.3 mm (0.10: 7.03 deg, 93.7%); reach
0.35 instead of 0.25 m: 41.4 mm. The walk 02_02 went 47 -> 33 mm, the dances 05_04 43 -> 34 and
05_12 51 -> 32, the kick 135_07 94 -> 67; no motion got worse by more than 2 mm. On the
bundled walk the share of lower-leg pixels given the right side rose from 89% to 97% (test).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap._numba import jit
from edgemocap.frames import PART_INDEX

_LEFT = PART_INDEX["l_lower_leg"]
_RIGHT = PART_INDEX["r_lower_leg"]


@dataclass(frozen=True)
class LegSideParams:
    """margin_m: a pixel must be this much nearer one predicted leg than the other;
    reach_m: and at most this far from it (a stray arm pixel is left alone)."""

    margin_m: float = 0.10
    reach_m: float = 0.25
    # pixels whose two lower-leg probabilities sum to less are skipped (most of the body):
    # below mean-shift's prob_threshold (MarkerParams, 0.1) the move would change no marker
    min_leg_probability: float = 0.1


@jit
def _segment_distance(px, py, pz, a, b):
    abx, aby, abz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    length2 = abx * abx + aby * aby + abz * abz
    t = 0.0
    if length2 > 1e-12:
        t = ((px - a[0]) * abx + (py - a[1]) * aby + (pz - a[2]) * abz) / length2
        t = min(1.0, max(0.0, t))
    dx, dy, dz = px - a[0] - t * abx, py - a[1] - t * aby, pz - a[2] - t * abz
    return np.sqrt(dx * dx + dy * dy + dz * dz)


@jit
def _assign(rows, cols, probs, depth, fx, fy, cx, cy, legs, margin, reach, min_probability,
            left, right):
    moved = 0.0
    for i in range(rows.shape[0]):
        p_left, p_right = probs[i, left], probs[i, right]
        if p_left + p_right < min_probability or p_left + p_right <= 0.0:
            continue
        z = depth[rows[i], cols[i]]
        px, py = (cols[i] - cx) * z / fx, (rows[i] - cy) * z / fy
        d_left = min(_segment_distance(px, py, z, legs[0, 0], legs[0, 1]),
                     _segment_distance(px, py, z, legs[0, 1], legs[0, 2]))
        d_right = min(_segment_distance(px, py, z, legs[1, 0], legs[1, 1]),
                      _segment_distance(px, py, z, legs[1, 1], legs[1, 2]))
        if d_left + margin < d_right and d_left < reach:
            probs[i, left] = p_left + p_right
            probs[i, right] = 0.0
            moved += p_right
        elif d_right + margin < d_left and d_right < reach:
            probs[i, right] = p_left + p_right
            probs[i, left] = 0.0
            moved += p_left
    return moved


def assign_leg_sides(parts, depth: np.ndarray, intrinsics, legs_camera: np.ndarray,
                     params: LegSideParams | None = None) -> float:
    """Move lower-leg probability to the predicted side, in place (`parts.probs`).

    parts: `PartProbabilities` of this frame; depth: the frame's depth (metres);
    legs_camera: (2, 3, 3) per side (left, right) the predicted upper-leg anchor, lower-leg
    anchor and sole point, camera frame. Returns the probability mass moved (pixels' worth).
    """
    params = params or LegSideParams()
    legs = np.ascontiguousarray(legs_camera, dtype=np.float64)
    if legs.shape != (2, 3, 3):
        raise ValueError(f"legs_camera must be (2, 3, 3), got {legs.shape}")
    return float(_assign(parts.rows, parts.cols, parts.probs, depth, float(intrinsics.fx),
                         float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy), legs,
                         params.margin_m, params.reach_m, params.min_leg_probability, _LEFT,
                         _RIGHT))


def warmup() -> None:
    probs = np.zeros((1, len(PART_INDEX)), np.float32)
    probs[0, _LEFT] = probs[0, _RIGHT] = 0.5
    legs = np.zeros((2, 3, 3))
    legs[1] += 1.0
    _assign(np.zeros(1, np.int32), np.zeros(1, np.int32), probs, np.ones((1, 1), np.float32),
            1.0, 1.0, 0.0, 0.0, legs, 0.1, 0.25, 0.1, _LEFT, _RIGHT)
