"""Left/right limb labels from the tracked pose: which side a limb pixel belongs to.

In depth the two legs look alike, and the forest gives 17-25% of a lower leg's pixels to the
other one (held-out renders, tools/eval_forest.py); mean-shift then pulls both lower-leg
markers towards the wrong leg, and the knees and ankles follow. While tracking, the previous
pose says where each limb is. A pixel clearly nearer one side's predicted limb (by at least
the margin) and within `reach_m` of it has the other side's probability of that part moved to
this side. Where the two predicted limbs are close (crossing, feet together) the margin leaves
the forest's labels alone, so a prediction that is a little off is not enforced there.

Which parts: the lower and upper legs on every tracked frame (`margin_m`, `EVERY_FRAME`). All
six left/right parts (shoulders, upper and lower arms, waist halves, upper and lower legs;
`turned_margin_m`, the upper legs too) when
the last pose is turned more than `turned_away_deg` from the camera: seen from the side or
behind, front and back look alike in depth and the forest's sides are little better than a
guess (a performer turning in place: ~60% of side pixels right at 90 deg, mostly mirrored from
behind), while facing the camera it is mostly right. The upper legs on every frame gained
nothing when first tried (tuning motions on a treadmill: 41.2 vs 41.1 mm; the arms 41.5),
but did with the tracker as it is now (poses nearer the truth, so nearer limbs to
relabel from): tuning, three noise seeds, deg / MPJPE mm / mAP@10cm % on a treadmill, crossing
the room, turning at 90 deg/s, starting from behind turning at 45 deg/s: lower legs only
3.82 / 17.3 / 98.3, 4.95 / 28.9 / 88.8, 4.57 / 24.8 / 96.3, 4.98 / 27.8 / 95.7; upper legs too
3.81 / 17.2 / 98.3, 4.92 / 28.4 / 88.8, 4.54 / 24.8 / 96.3, 4.91 / 26.9 / 96.0 (the tracked
r_upper_leg marker was swapped in 4.2% of held-out frames, 1.1% now, `tools/eval_forest.py
--tracked`); held out (docs/results.md), every scene's MPJPE 0.2-0.5 mm better.
Not kept, one seed: margin 0.05 / 0.15 m for them (treadmill 17.4 / 17.3 mm, back start 26.1 /
27.1, against 17.2 / 26.2 at 0.10); the waist halves too (17.4 on the treadmill); the arms
too (three seeds: treadmill 3.88 deg / 17.6 mm; with a 0.15 m margin 3.87 / 17.5, the other
scenes 0.2-0.3 mm better: mixed). The other parameters re-tried with the upper legs, one seed,
none better in all four scenes (treadmill / crossing the room / turning / back start mm,
against 17.2 / 28.7 / 24.8 / 26.2): reach_m 0.35 17.2 / 28.5 / 24.5 / 26.9, turned_away_deg
45 17.1 / 28.8 / 24.3 / 27.2, margin_m 0.08 17.5 / 28.7 / 25.0 / 29.0, turned_margin_m 0.08
17.9 / 28.5 / 25.4 / 26.8.

The predicted limb of a side is two segments through the solver's own points on the previous
pose (`PoseEstimator.predicted_limbs`, `LIMBS`): e.g. upper-leg anchor -> lower-leg anchor ->
sole for the lower leg, upper-arm anchor -> lower-arm anchor -> hand for the lower arm.

The failure mode: a pose tracked with a limb's sides swapped is kept (the step enforces what
the pose says). Scored per frame on held-out runs that cross the view (`tools/eval_forest.py
--tracked`), lower-leg marker swaps rose from 9.5% to 17%, though tracking was still better on
average; skipping frames where the forest's sides disagree with the prediction did worse on
the tuning motions (42.0-42.7 vs 41.1 mm), so there is no such check.

Chosen on the tuning motions (heldout.TUNING_MOTIONS and TUNING_MOTIONS_2, 14 motions, never
the held-out ones). Lower legs (90 frames each): without this step 45.8 mm MPJPE, 7.13 deg,
mAP@10cm 92.1%; with margin 0.05 / 0.10 / 0.15 m: 42.2 / 41.1 / 41.3 mm (0.10: 7.03 deg,
93.7%); reach 0.35 instead of 0.25 m: 41.4 mm; no motion got worse by more than 2 mm. All
parts when turned away (`edgemocap eval --turn 90`, 120 frames each): lower legs only 110.5 mm;
turned_away_deg 30 / 45 / 60 / 90: 74.5 / 73.8 / 72.4 / 99.6 mm; at 60, turned margin 0.03 /
0.05 / 0.10 m: 72.2 / 72.4 / 82.8 mm, reach 0.18 / 0.35 m: 75.6 / 73.7 mm (this sweep with the
forearm line ending a little past the hand; as shipped 72.7 mm); walks crossing the room
(`--travel`) 96.5 -> 68.8 mm; on a treadmill 43.1 -> 43.1 mm. On the bundled walk the share of
lower-leg pixels given the right side rose from 89% to 97%, and turning it round at 90 deg/s
tracks at 70 mm against 161 with the lower legs only (tests; 86 frames, solver sigma 2.5 cm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap._numba import jit
from edgemocap.frames import PART_INDEX
from edgemocap.prior import turned_more_than

# the left/right parts, those relabelled on every tracked frame first
LIMBS = ("lower_leg", "upper_leg", "shoulder", "upper_arm", "lower_arm", "waist")
EVERY_FRAME = LIMBS[:2]
_LEFT = np.array([PART_INDEX["l_" + limb] for limb in LIMBS], dtype=np.int64)
_RIGHT = np.array([PART_INDEX["r_" + limb] for limb in LIMBS], dtype=np.int64)


@dataclass(frozen=True)
class LimbSideParams:
    """margin_m: a leg pixel must be this much nearer one predicted leg than the other;
    reach_m: and at most this far from it (a stray arm pixel is left alone).
    turned_away_deg / turned_margin_m: beyond this heading from the camera every left/right
    part is relabelled, with this margin."""

    margin_m: float = 0.10
    reach_m: float = 0.25
    turned_away_deg: float = 60.0
    turned_margin_m: float = 0.05
    # pixels whose two probabilities of a part sum to less are skipped for it (most of the
    # body): below mean-shift's prob_threshold (MarkerParams, 0.1) no marker would change
    min_probability: float = 0.1


@jit
def segment_distance(px, py, pz, a, b):
    """The point (px, py, pz)'s distance from the segment a -> b (3-vectors). Also
    `limb_segments`'s."""
    abx, aby, abz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    length2 = abx * abx + aby * aby + abz * abz
    t = 0.0
    if length2 > 1e-12:
        t = ((px - a[0]) * abx + (py - a[1]) * aby + (pz - a[2]) * abz) / length2
        t = min(1.0, max(0.0, t))
    dx, dy, dz = px - a[0] - t * abx, py - a[1] - t * aby, pz - a[2] - t * abz
    return np.sqrt(dx * dx + dy * dy + dz * dz)


@jit
def too_weak(probs, i, a, b, min_probability):
    """True when pixel i's probabilities of parts a and b together are below min_probability
    (or none): nothing to move."""
    total = probs[i, a] + probs[i, b]
    return total < min_probability or total <= 0.0


@jit
def back_project(depth, row, col, fx, fy, cx, cy):
    """The pixel's camera-frame point (x, y, z)."""
    z = depth[row, col]
    return (col - cx) * z / fx, (row - cy) * z / fy, z


@jit
def give_to_nearer(probs, i, a, b, d_a, d_b, margin, reach):
    """Pixel i's probabilities of parts a and b, both to a when the pixel is clearly nearer a's
    limb (`d_a + margin < d_b`) and within reach of it, or both to b the other way round; the
    mass moved (0 when it is near neither or both). Also `limb_segments`'s step."""
    p_a, p_b = probs[i, a], probs[i, b]
    if d_a + margin < d_b and d_a < reach:
        probs[i, a] = p_a + p_b
        probs[i, b] = 0.0
        return p_b
    if d_b + margin < d_a and d_b < reach:
        probs[i, b] = p_a + p_b
        probs[i, a] = 0.0
        return p_a
    return 0.0


@jit
def _assign(rows, cols, probs, depth, fx, fy, cx, cy, limbs, n_limbs, margins, reach,
            min_probability, left, right):
    moved = 0.0
    for i in range(rows.shape[0]):
        z = -1.0  # the pixel's point, back-projected when a limb first needs it (most don't)
        px = py = 0.0
        for k in range(n_limbs):
            lk, rk = left[k], right[k]
            if too_weak(probs, i, lk, rk, min_probability):
                continue
            if z < 0.0:
                px, py, z = back_project(depth, rows[i], cols[i], fx, fy, cx, cy)
            d_left = min(segment_distance(px, py, z, limbs[k, 0, 0], limbs[k, 0, 1]),
                         segment_distance(px, py, z, limbs[k, 0, 1], limbs[k, 0, 2]))
            d_right = min(segment_distance(px, py, z, limbs[k, 1, 0], limbs[k, 1, 1]),
                          segment_distance(px, py, z, limbs[k, 1, 1], limbs[k, 1, 2]))
            moved += give_to_nearer(probs, i, lk, rk, d_left, d_right, margins[k], reach)
    return moved


def turned_away(heading_rad: float, params: LimbSideParams | None = None) -> bool:
    """True when a pose's heading (0 = facing the camera, `PoseEstimator.predicted_heading`)
    is more than `turned_away_deg` from the camera."""
    return turned_more_than(heading_rad, (params or LimbSideParams()).turned_away_deg)


def assign_limb_sides(parts, depth: np.ndarray, intrinsics, limbs_camera: np.ndarray,
                      all_limbs: bool = False, params: LimbSideParams | None = None) -> float:
    """Move left/right probability to the predicted side, in place (`parts.probs`).

    parts: `PartProbabilities` of this frame; depth: the frame's depth (metres);
    limbs_camera: (6, 2, 3, 3) per limb of `LIMBS`, per side (left, right), three points of the
    predicted limb in the camera frame (`PoseEstimator.predicted_limbs`); all_limbs: relabel
    every limb (the pose is `turned_away`), else the legs only (`EVERY_FRAME`). Returns the
    probability mass moved (pixels' worth).
    """
    params = params or LimbSideParams()
    limbs = np.ascontiguousarray(limbs_camera, dtype=np.float64)
    if limbs.shape != (len(LIMBS), 2, 3, 3):
        raise ValueError(f"limbs_camera must be ({len(LIMBS)}, 2, 3, 3), got {limbs.shape}")
    margins = np.full(len(LIMBS), params.turned_margin_m)
    if all_limbs:  # only the lower legs keep the wider margin: the turned-away rule was
        n_limbs = len(LIMBS)  # chosen with the upper legs at turned_margin_m
        margins[0] = params.margin_m
    else:
        n_limbs = len(EVERY_FRAME)
        margins[:n_limbs] = params.margin_m
    return float(_assign(parts.rows, parts.cols, parts.probs, depth, float(intrinsics.fx),
                         float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy),
                         limbs, n_limbs, margins, params.reach_m,
                         params.min_probability, _LEFT, _RIGHT))


def warmup() -> None:
    probs = np.zeros((1, len(PART_INDEX)), np.float32)
    probs[0, _LEFT] = probs[0, _RIGHT] = 0.5
    limbs = np.zeros((len(LIMBS), 2, 3, 3))
    limbs[:, 1] += 1.0
    _assign(np.zeros(1, np.int32), np.zeros(1, np.int32), probs, np.ones((1, 1), np.float32),
            1.0, 1.0, 0.0, 0.0, limbs, len(LIMBS), np.full(len(LIMBS), 0.1), 0.25, 0.1,
            _LEFT, _RIGHT)
