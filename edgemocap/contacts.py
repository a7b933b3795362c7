"""Floor contacts: which foot stands on the floor, read from the person's lowest points.

The 15 markers say little about the feet: the lower-leg part carries shin and foot, and its
marker is 10 cm from the part's centre in the median (tools/eval_forest.py). Tracking then
left the ankles 100-150 mm off (and 4-5 cm too low on average, the knees under-flexed), the
largest error of the pose. The floor plane, found anyway, adds what the markers lack: a foot whose sole is on
the floor has visible points just above the segmentation's floor margin, a lifted foot has not.

Per frame (`low_points`): the person's pixels in the lowest `search_fraction` of the mask's
bounding box, back-projected to the world frame (Y up, floor at 0), those below
`max_height_m`. Per foot (`foot_contacts`), while tracking: the low points nearer this foot's
predicted sole (from the previous pose) than the other's, within `assign_radius_m`; with at
least `min_points` of them, and this side's lower-leg marker low (a kick's raised foot is not
standing, whatever the prediction says) and near them, the foot is in contact. Its observed
sole point is at floor level below the points' horizontal median. The solver fits the sole
points (`markerset.sole_points`) to these like markers, the height fully and the horizontal
position at half weight (`axes`): the visible points sit on the foot's camera-facing top,
so their median is a few cm off the mid-sole.

Chosen on the tuning motions (edgemocap eval, heldout.TUNING_MOTIONS, 120 frames; without
contacts 7.35 deg, 49.3 mm): height only 7.02 deg / 48.0 mm; height + horizontal at weight
0.25 / 0.5 / 1: 45.5 / 45.5 / 46.1 mm (6.90 / 6.75 / 6.83 deg), no motion worse than
without contacts at 0.5; the lower-leg-marker check took the kick from 115 to 100 mm;
min_points 6 / 20 / 30 and max_height 0.10 / 0.12 m within 0.2 mm of each other. A foot
pivoting on its toes still reads as standing (the mid-sole is then ~10 cm up): ~20% of the
contact frames of a walk.
Re-tried with the depth term of up to ten rounds (tuning, three seeds, deg / MPJPE mm / mAP %;
treadmill, crossing the room, turning, back start, random builds), shipped 2.68 / 10.9 / 99.3,
3.68 / 19.1 / 90.1, 3.29 / 15.6 / 97.9, 3.54 / 17.2 / 97.6, 3.29 / 17.3 / 98.9: without
contacts 2.59 / 10.7 / 99.2, 3.64 / 18.7 / 90.0, 3.23 / 15.2 / 97.9, 3.54 / 18.7 / 97.1, 3.16 /
16.7 / 98.9 (the angles better, but from behind 135_07 24.8 -> 61.1 mm, seed 0); at half the
weight (`axes` x 0.5) 2.72 / 10.8 / 99.3, 3.65 / 18.2 / 90.3, 3.27 / 15.4 / 97.8, 3.54 / 17.6
/ 97.5, 3.27 / 17.2 / 98.9 (mixed): kept as they are. Where they cost most is a dancer on her
toes: held-out 05_02 with perfect markers (`eval --feed anchors`, seed 0) 5.14 deg / 14.1 mm
with contacts, 4.75 / 13.2 without, the left foot's pitch 27.0 -> 16.6 deg (the mid-sole put on
the floor flattens the pointed foot); telling a foot on its toes from a flat one is the next
step for the feet. No contact where the predicted mid-sole is over 5 cm up (a foot on its
toes in the pose before) was tried: 2.79 / 10.8 / 99.4, 3.65 / 18.9 / 90.1, 3.28 / 15.5 /
97.8, 3.53 / 17.2 / 97.6, 3.27 / 17.2 / 99.0 (the treadmill's angles 0.11 deg worse): dropped.
Nor did pinning the toe end instead of the mid-sole (`sole_points` forward_fraction 1, three
scenes: 2.69 / 10.5 / 99.4, 3.72 / 19.1 / 90.1, 3.31 / 15.7 / 97.8), or the toe end by its
height alone (2.77 / 10.5 / 99.4, 3.69 / 18.5 / 90.3, 3.33 / 15.9 / 97.7), help overall.
Nor a one-sided pin, the lower of heel and toe tip put on the floor (re-chosen on the pose of
each depth round; the foot bone's 0 and 1.5 lengths forward, the tip past the ball, 2 cm
drop): 05_02 with perfect markers 5.14 -> 5.10 deg, with the mid-sole's horizontal position
dropped too 4.71 (the left foot's pitch 27.2 -> 16.1: the tendu's low points are the toes, and
their median drew the mid-sole forward), but on the tuning treadmill (three seeds) 2.68 ->
2.75 deg with the mid-sole's horizontal kept, 2.86 with it only while both ends are within 2
cm (flat), 2.78 within 4 cm with the heel 0.3 lengths back: the walkers' feet pitched worse
(lfoot.rx 4.35 -> 4.8-5.7 deg), so the mid-sole, pinned, is the better guess of a standing
foot. The true sole points of the tuning motions in their lowest 30% of frames (drop 0) lie at
heel +1, mid-sole 0, ball -0.5, tip -1.5 cm in the median: the stance foot is rarely flat on
the rest skeleton's floor level either way.
Re-tried once the solver held the joints within the database's range (`database_limits`) with
the markers' weight 0.5 (tuning, three seeds, deg / MPJPE mm / mAP %; treadmill, crossing the
room, turning, back start, random builds): shipped 1.54 / 7.4 / 99.7, 2.79 / 16.2 / 90.1, 2.17
/ 11.2 / 98.5, 2.48 / 14.1 / 97.5, 2.41 / 14.6 / 99.3; without contacts 1.49 / 7.3 / 99.5,
2.69 / 15.7 / 90.0, 2.10 / 10.6 / 98.6, 2.54 / 15.2 / 97.2, 2.36 / 14.6 / 99.3 (held out on a
treadmill, seed 0: every motion's angles better, the mean of 7 1.80 -> 1.64 deg; 05_02's left
foot pitch 15.3 -> 10.2 deg); `axes` (0.25, 0.5, 0.25) 1.53 / 7.3 / 99.7, 2.76 / 16.1 / 90.1,
2.17 / 11.2 / 98.4, 2.48 / 14.2 / 97.3, 2.40 / 14.6 / 99.3; (0.5, 0.5, 0.5) 1.54 / 7.4 / 99.7,
2.73 / 15.7 / 90.2, 2.19 / 11.5 / 98.4, 2.49 / 14.1 / 97.5, 2.43 / 14.8 / 99.3. The weight
hardly matters; contacts or none does, run by run: without them the dances gain (05_04 7.4 ->
5.4 mm) and the spinning kick 135_07 loses (treadmill seeds 1-2 10.5 / 10.8 -> 18.6 / 24.2 mm,
from behind seed 0 26 -> 48). In the kick (seed 2) the two trackers agree to within a few mm
until frame 107, where the forest's right-arm markers go 16-28 cm wrong; with the contacts the
median residual, over the markers and the standing foot's sole, stays under `lost_residual_m`
and the pose rides it out, without them tracking is declared lost at frame 113 and the re-
initialisation from the database lands 30-40 cm off (the left foot 0.8-1.2 m) for the last
frames. So the contacts' gain there was the loss test's: with that test loosened to a median
residual of 0.16 m (`EstimatorParams.lost_residual_m`) no contacts is better in every figure
of every scene (the runs, tuning and held out: `edgemocap.pose_estimator`, "States"), so
the contacts are off by default now
(`EstimatorParams.floor_contacts`); this module is what switching them on runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap._numba import jit


@dataclass(frozen=True)
class ContactParams:
    max_height_m: float = 0.10  # the floor margin (0.05) cuts the sole: points 5-10 cm
    search_fraction: float = 0.3  # of the mask's bounding-box height, from its bottom
    stride: int = 2
    assign_radius_m: float = 0.25
    min_points: int = 20
    # a foot can stand only if its lower-leg marker is this low and this near its points
    max_leg_marker_height_m: float = 0.40
    leg_marker_radius_m: float = 0.35
    axes: tuple = (0.5, 1.0, 0.5)  # weights of a contact's x, y (height), z residuals


@jit
def _low_points(depth, mask, top, bottom, left, right, stride, fx, fy, cx, cy, rot, trans,
                max_height, out):
    n = 0
    for r in range(top, bottom, stride):
        for c in range(left, right, stride):
            if not mask[r, c]:
                continue
            z = depth[r, c]
            if z <= 0.0:
                continue
            x = (c - cx) * z / fx
            y = (r - cy) * z / fy
            wy = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2] * z + trans[1]
            if wy > max_height or n >= out.shape[0]:
                continue
            out[n, 0] = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2] * z + trans[0]
            out[n, 1] = wy
            out[n, 2] = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2] * z + trans[2]
            n += 1
    return n


def low_points(depth: np.ndarray, segmentation, intrinsics,
               params: ContactParams = ContactParams()) -> np.ndarray:
    """(N, 3) world points of the person below params.max_height_m (module doc); empty when
    the frame has no floor plane (heights would be guesses)."""
    seg = segmentation
    if seg.floor_plane is None or seg.n_pixels == 0:
        return np.zeros((0, 3))
    top, left, bottom, right = (int(b) for b in seg.bbox)
    start = max(top, bottom - int(np.ceil(params.search_fraction * (bottom - top))))
    cap = ((bottom - start) // params.stride + 1) * ((right - left) // params.stride + 1)
    out = np.empty((cap, 3))
    rot = np.ascontiguousarray(seg.world_from_camera[:3, :3])
    trans = np.ascontiguousarray(seg.world_from_camera[:3, 3])
    n = _low_points(depth, seg.mask, start, bottom, left, right, params.stride,
                    float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx),
                    float(intrinsics.cy), rot, trans, params.max_height_m, out)
    return out[:n]


def foot_contacts(points: np.ndarray, predicted_soles: np.ndarray, leg_markers=None,
                  leg_present=None,
                  params: ContactParams = ContactParams()) -> tuple[np.ndarray, np.ndarray]:
    """(observed (2, 3), present (2,)) sole points of the feet in contact, left then right.

    points: `low_points` (world); predicted_soles: (2, 3) world sole points of the predicted
    pose (e.g. the previous frame's); leg_markers, leg_present: the (2, 3) world lower-leg
    markers (left, right) and whether they were found (None: not checked)."""
    observed = np.zeros((2, 3))
    present = np.zeros(2, dtype=bool)
    if points.shape[0] < params.min_points:
        return observed, present
    d = np.linalg.norm(points[:, None, [0, 2]] - predicted_soles[None, :, [0, 2]], axis=2)
    nearest = np.argmin(d, axis=1)
    for foot in range(2):
        mine = (nearest == foot) & (d[:, foot] < params.assign_radius_m)
        if np.count_nonzero(mine) < params.min_points:
            continue
        median = np.median(points[mine][:, [0, 2]], axis=0)
        if leg_markers is not None:
            leg = leg_markers[foot]
            if not leg_present[foot] or leg[1] > params.max_leg_marker_height_m or \
                    np.hypot(*(leg[[0, 2]] - median)) > params.leg_marker_radius_m:
                continue
        observed[foot] = (median[0], 0.0, median[1])
        present[foot] = True
    return observed, present


def warmup() -> None:
    depth = np.full((4, 4), 2.0, np.float32)
    _low_points(depth, np.ones((4, 4), np.bool_), 0, 4, 0, 4, 1, 2.0, 2.0, 2.0, 2.0, np.eye(3),
                np.zeros(3), 0.1, np.empty((16, 3)))
