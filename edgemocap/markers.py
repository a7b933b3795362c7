"""Sparse 3D virtual markers from per-pixel part probabilities: weighted mean-shift per part.

For part k and classified pixel i with 3D point x_i (camera frame, metres):

    w_ik = P(k | i) * a_i,   a_i = z_i^2 * stride^2 / (fx * fy)

a_i is the surface area (m^2) the pixel covers facing the camera (Shotton's d^2 weighting makes
the density world-area invariant). Pixels with P(k | i) < `prob_threshold` are ignored.
The part's support is sum_i w_ik (m^2 of visible surface); below `min_support_m2` (or fewer than
`min_points` pixels) the part is reported missing.

Mean-shift with a Gaussian kernel of per-part bandwidth h_k (metres):

    m <- sum_i w_ik K(x_i - m) x_i / sum_i w_ik K(x_i - m),   K(e) = exp(-|e|^2 / (2 h_k^2))

(truncated at 3 h_k), from seeds: the previous frame's marker (pushed forward again by its
push-back) when given, the part's weighted centroid, then greedily the `n_seeds` (default 0)
highest-weight points at least h_k from every seed so far. At most `max_iterations` steps per
seed, stopping when a step is under `tolerance_m` (converged), or when the point comes within
`merge_fraction` * h_k of a converged mode of an earlier seed: it would end there too, so that
seed is dropped (~15% less work, markers move < 5 mm).
The mode of highest density sum_i w_ik K(x_i - m) is the marker; that density (m^2) is its
confidence. A mode lies on the visible surface; with `push_back` it is moved away from the
camera along its ray by PUSH_BACK_M[k] (about the limb radius) so it sits near the bone.

Votes (a forest with leaf offsets, `edgemocap.forest.votes`): for the parts `votes` selects,
each pixel's point is first moved by its vote for part k, x_i + o_ik, where the pixel's trees
say the part's centre lies (a pixel without a vote for k is pushed back along its ray by
PUSH_BACK_M[k] instead); mean-shift then runs on the moved points and the mode is the marker,
not pushed back again. The pushed-back surface mode is off the part's centre by however much of
the part is hidden; the votes of the visible pixels point past that.

The kernel is serial: a parallel loop over the 15 parts (dominated by the torso) gained little
when idle but cost a scheduler time slice (~8 ms) whenever another process held the second core.
Defaults chosen by measurement (tools/eval_forest.py, held-out motions, shipped forest; demo walk
frames, ~3.7k stride-2 points, loaded 2-core box): n_seeds 1 -> 0 and max_iterations 10 -> 4
took the stage from 1.18 to 0.67 ms with marker error unchanged (median 4.8 cm, 90th pct
29.4 -> 28.7 cm, missing 0.6%): tracking seeds from the previous marker, which starts next to
its mode; a point seed or more iterations mostly refine modes that are not picked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap._numba import jit
from edgemocap.errors import ConfigError
from edgemocap.frames import BODY_PARTS, N_PARTS, PART_INDEX, CameraIntrinsics, Markers

# per part, BODY_PARTS order: head, neck, l/r shoulder, l/r upper arm, l/r lower arm, torso,
# l/r waist, l/r upper leg, l/r lower leg.
# The lower leg carries the foot and the lower arm the hand: with a narrow kernel their mode
# jumps between shin and foot (hand) from frame to frame (lower-leg marker 10-14 cm from the
# anchor even on true labels). A wide kernel makes the mode the part's centroid minus far
# outliers; the offset to the anchor is then steady and data/marker_bias.json absorbs it.
# Chosen on the tuning motions (edgemocap eval, heldout.TUNING_MOTIONS, 120 frames each):
# lower legs 0.07 -> 0.14 / 0.20 / 0.28 / 0.40 m: mean angle error 10.1 -> 9.6 / 9.2 / 8.8 /
# 8.9 deg; lower arms 0.06 -> 0.12 m with it: 8.8 -> 8.7 deg, better on 6 of 7 motions;
# upper legs 0.16 m did worse (9.0 deg).
# Re-checked with the forest's votes (marker table re-measured; tuning, 14 x 120 frames, MPJPE
# on a treadmill / turning / travelling / back start): lower legs 0.28 37.8 / 62.9 / 63.3 /
# 62.9 mm, 0.18 39.0 / 76.5 / 79.2 / 63.9, 0.12 40.4 / 76.2 / 70.6 / 72.7. A narrow kernel
# finds one leg, and on a single frame it is the wrong one in a fifth to a third of frames
# (l_lower_leg swapped 9.6% -> 30% at 0.14 m with 2 point seeds): 29-34% of a lower leg's
# mean-shift weight comes from the other leg's pixels (11-12% while tracking, after
# `edgemocap.limb_sides`), and the wide kernel averages the two instead.
# Re-tried with the upper legs' limb sides (one seed, tuning, the marker table not re-measured,
# treadmill / crossing the room / turning / back start mm, against 17.2 / 28.7 / 24.8 / 26.2):
# lower legs 0.20 m 18.5 / 28.8 / 24.5 / 26.6, 0.36 m 17.1 / 29.0 / 24.8 / 26.3: 0.28 kept.
# previous_stickiness 1.2 / 2.0 the same way: 17.1 / 29.2 / 24.9 / 27.3, 17.2 / 28.3 / 25.6 /
# 26.6: 1.5 kept.
BANDWIDTH_M = np.array([0.08, 0.05, 0.06, 0.06, 0.06, 0.06, 0.12, 0.12, 0.12, 0.08, 0.08, 0.08,
                        0.08, 0.28, 0.28])
# approximate radius of each part (adult): how far the surface mode sits in front of the bone
PUSH_BACK_M = np.array([0.09, 0.05, 0.05, 0.05, 0.045, 0.045, 0.035, 0.035, 0.10, 0.08, 0.08,
                        0.07, 0.07, 0.05, 0.05])
# The weakest mode (density, m^2) kept per part when the frame shows no floor: the performer is
# close and the legs leave the view, and the forest labels the cut-off thighs' lower edge as
# lower legs (renders cut at mid-thigh, `tools/eval_forest.py --cut-legs`: markers reported
# for 38% of the parts with no pixel in view on the tuning motions, 20% on the held-out ones;
# with this rule 17% and 3.8%). A whole lower leg in
# view gives 0.01-0.02 (median 0.016). Applied only then: on every frame it also drops raised
# and turned lower legs (0.006 on every frame, tuning motions: kicks on a treadmill 87.6 ->
# 91.8 and 62.2 -> 67.9 mm, turning at 90 deg/s 64.7 -> 78.0 mm). Chosen on the tuning motions
# tracked with the legs cut off at mid-thigh after the first frame (14 x 90 frames, MPJPE):
# 68.3 mm without; lower legs 0.006 / 0.01 / all dropped: 64.2 / 63.6 / 63.7 mm; upper legs at
# 0.003 too: 64.3 mm. At 0.01 the markers reported out of view fall from 37.7% to 17.0%, and
# the missing where visible rise from 2.3% to 2.6% (slivers of shin 36-56 cm off, median).
NO_FLOOR_MIN_CONFIDENCE_M2 = np.array([0.0] * 13 + [0.01, 0.01])
# per part: whether its marker comes from the pixels' votes (forests with leaf offsets). Not the
# torso: its centre lies deep behind a wide surface, and its votes are the noisiest; the
# surface mode pushed back keeps it steadier. Chosen on the tuning motions (heldout.TUNING_MOTIONS
# + TUNING_MOTIONS_2, 14 x 120 frames, marker table re-measured for each; deg / MPJPE mm / mAP %
# on a treadmill, turning at 90 deg/s, travelling, starting from behind turning at 45 deg/s):
# no votes 6.84 / 41.2 / 93.2, 8.71 / 64.2 / 85.8, 8.56 / 67.2 / 79.6, 9.53 / 84.9 / 81.4;
# every part 6.64 / 40.0 / 93.8, 8.49 / 61.7 / 87.1, 8.37 / 68.2 / 80.2, 9.06 / 81.5 / 83.4;
# all but the torso 6.60 / 39.3 / 93.9, 8.69 / 64.7 / 86.0, 8.38 / 64.3 / 81.0, 8.74 / 74.8 /
# 84.9; all but the torso and lower arms 6.62 / 39.1 / 93.7, 8.39 / 62.0 / 86.7, 8.25 / 66.2 /
# 80.4, 8.98 / 77.3 / 83.4 (turning swings by a few mm with single motions that lose the turn).
# Measured before the spread rule of `edgemocap.forest.votes` (which came after); with it,
# every part voting: treadmill 6.71 / 38.5 / 93.8, turning 8.55 / 64.6 / 85.8, against
# 6.55 / 37.8 / 94.0 and 8.49 / 62.9 / 86.6 without the torso: the torso stays out. Lower
# arms out too: treadmill 38.2, turning 59.7, but travel 68.5 (63.3) and back start 65.4 (62.9).
USE_VOTES = np.array([k != PART_INDEX["torso"] for k in range(N_PARTS)], np.bool_)
# Tried: the legs' markers from the pixels with a vote alone (about 74% of a lower leg's pixels
# have none, their leaves' offsets spread too far: the knee, the foot; pushed back, they draw
# the marker 3-10 cm below the part's centroid, motion by motion). The marker metric gains
# (`tools/eval_forest.py --tracked --frames 120`, median / 90th pct cm, missing %: held out
# 3.3 / 9.4 / 0.7 -> 3.1 / 7.8 / 2.0; tuning 3.7 / 11.9 / 0.8 -> 3.5 / 10.6 / 2.4; the lower
# arms too: tuning 10.0, missing 4.9), but tracking loses, the marker offsets re-measured
# (`tools/measure_marker_bias.py`; tuning, three seeds, with the look-ahead, deg / mm / %):
# treadmill 1.32 / 6.8 / 99.8 -> 1.41 / 7.3 / 99.8, crossing the room 2.50 / 15.3 / 90.6 ->
# 3.04 / 15.8 / 90.4. With the lower arms too and every pixel used where the voters lack the
# support (held out 3.2 / 8.1 / 0.7): treadmill 1.46 / 7.5 / 99.7, crossing the room 2.51 /
# 15.9 / 90.5. The pushed-back pixels' bias is steady enough for the offsets to absorb; the
# markers from fewer pixels, and more missing legs, cost the solver more.
_NO_VOTES = np.zeros((0, N_PARTS, 3), np.float32)
_CUTOFF_SIGMAS = 3.0


@dataclass(frozen=True)
class MarkerParams:
    prob_threshold: float = 0.1
    min_support_m2: float = 0.002  # ~ a 4.5 x 4.5 cm patch of visible surface
    min_points: int = 4
    n_seeds: int = 0  # point seeds besides the previous marker and the centroid (see doc)
    max_iterations: int = 4
    tolerance_m: float = 1e-3
    merge_fraction: float = 0.1  # a seed coming within this * h of an earlier seed's mode stops
    bandwidth_m: tuple = tuple(BANDWIDTH_M)
    push_back: bool = True
    push_back_m: tuple = tuple(PUSH_BACK_M)
    # per part, BODY_PARTS order: use the pixels' votes where the forest has leaf offsets
    votes: tuple = tuple(USE_VOTES)
    # the previous marker's mode wins unless another mode is this many times denser
    previous_stickiness: float = 1.5  # chosen on tuning motions, not the held-out ones
    # per part, BODY_PARTS order: weaker modes are reported missing when no floor is in view
    no_floor_min_confidence_m2: tuple = tuple(NO_FLOOR_MIN_CONFIDENCE_M2)

    def __post_init__(self):
        if not (np.isfinite(self.previous_stickiness) and self.previous_stickiness >= 1.0):
            raise ConfigError("markers.previous_stickiness must be a finite number >= 1")
        for name in ("prob_threshold", "min_support_m2", "tolerance_m", "merge_fraction"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"markers.{name} must be a finite number >= 0, got {v!r}")
        if not self.prob_threshold <= 1.0:
            raise ConfigError("markers.prob_threshold must be <= 1")
        for name in ("min_points", "n_seeds", "max_iterations"):
            if int(getattr(self, name)) < (0 if name == "n_seeds" else 1):
                raise ConfigError(f"markers.{name} must be >= 1")
        if len(tuple(self.votes)) != N_PARTS:
            raise ConfigError(f"markers.votes needs {N_PARTS} true/false values (BODY_PARTS order)")
        for name in ("bandwidth_m", "push_back_m", "no_floor_min_confidence_m2"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (N_PARTS,) or not np.all(np.isfinite(a)):
                raise ConfigError(f"markers.{name} needs {N_PARTS} finite values (BODY_PARTS order)")
        if np.any(np.asarray(self.bandwidth_m) <= 0):
            raise ConfigError("markers.bandwidth_m values must be > 0")
        if np.any(np.asarray(self.no_floor_min_confidence_m2) < 0):
            raise ConfigError("markers.no_floor_min_confidence_m2 values must be >= 0")


@jit
def _backproject(rows, cols, depth, fx, fy, cx, cy, stride, points, area):
    s2 = float(stride * stride) / (fx * fy)
    for i in range(rows.shape[0]):
        z = np.float64(depth[rows[i], cols[i]])
        points[i, 0] = (cols[i] - cx) * z / fx
        points[i, 1] = (rows[i] - cy) * z / fy
        points[i, 2] = z
        area[i] = z * z * s2


@jit
def _density_step(xs, ws, m, inv2h2, cut2, new_m):
    """One mean-shift evaluation at m: density and weighted mean (into new_m)."""
    den = 0.0
    sx = 0.0
    sy = 0.0
    sz = 0.0
    for i in range(xs.shape[0]):
        dx = xs[i, 0] - m[0]
        dy = xs[i, 1] - m[1]
        dz = xs[i, 2] - m[2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 >= cut2:
            continue
        kw = ws[i] * np.exp(-d2 * inv2h2)
        den += kw
        sx += kw * xs[i, 0]
        sy += kw * xs[i, 1]
        sz += kw * xs[i, 2]
    if den > 0.0:
        new_m[0] = sx / den
        new_m[1] = sy / den
        new_m[2] = sz / den
    else:
        new_m[:] = m
    return den


@jit
def _one_part(points, probs, area, k, thr, h, n_seeds, max_iter, tol, merge, prev, has_prev, push,
              min_support, min_points, stick, votes, use_votes, out_pos):
    """Marker of part k; returns (present, confidence) and writes out_pos[k]. The mode reached
    from the previous marker wins unless another is `stick` times denser (temporal stickiness:
    a forest that labels both legs "left" for a frame should not make the marker jump).
    use_votes: each point is moved by its vote for part k (votes[i, k]; pushed back along its
    ray where it has none) before mean-shift, and the mode is the marker as it is."""
    n = points.shape[0]
    m_k = 0
    for i in range(n):
        if probs[i, k] >= thr:
            m_k += 1
    xs = np.empty((m_k, 3))
    ws = np.empty(m_k)
    j = 0
    support = 0.0
    for i in range(n):
        p = probs[i, k]
        if p >= thr:
            xs[j] = points[i]
            if use_votes:
                if np.isnan(votes[i, k, 0]):
                    norm = np.sqrt(points[i, 0] ** 2 + points[i, 1] ** 2 + points[i, 2] ** 2)
                    for a in range(3):
                        xs[j, a] += push * points[i, a] / norm
                else:
                    for a in range(3):
                        xs[j, a] += votes[i, k, a]
            ws[j] = p * area[i]
            support += ws[j]
            j += 1
    if m_k < min_points or support < min_support:
        return False, 0.0
    if use_votes:
        push = 0.0  # the points are where the part's centre is: the mode needs no push-back
    seeds = np.empty((n_seeds + 2, 3))
    n_s = 0
    if has_prev:
        norm = np.sqrt(prev[0] ** 2 + prev[1] ** 2 + prev[2] ** 2)
        for a in range(3):
            seeds[0, a] = prev[a] - push * prev[a] / norm
        n_s = 1
    for a in range(3):
        acc = 0.0
        for i in range(m_k):
            acc += ws[i] * xs[i, a]
        seeds[n_s, a] = acc / support
    n_s += 1
    h2 = h * h
    for _ in range(n_seeds):
        best = -1
        best_w = -1.0
        for i in range(m_k):
            if ws[i] <= best_w:
                continue
            far = True
            for s in range(n_s):
                d2 = ((xs[i, 0] - seeds[s, 0]) ** 2 + (xs[i, 1] - seeds[s, 1]) ** 2
                      + (xs[i, 2] - seeds[s, 2]) ** 2)
                if d2 < h2:
                    far = False
                    break
            if far:
                best = i
                best_w = ws[i]
        if best < 0:
            break
        seeds[n_s] = xs[best]
        n_s += 1
    inv2h2 = 0.5 / h2
    cut2 = (_CUTOFF_SIGMAS * h) ** 2
    best_den = -1.0
    best_score = -1.0
    best_m = np.zeros(3)
    m = np.empty(3)
    new_m = np.empty(3)
    modes = np.empty((n_s, 3))  # converged modes of earlier seeds
    n_modes = 0
    tol2 = tol * tol
    merge2 = (merge * h) ** 2
    for s in range(n_s):
        m[:] = seeds[s]
        merged = False
        converged = False
        for _ in range(max_iter):
            _density_step(xs, ws, m, inv2h2, cut2, new_m)
            step2 = ((new_m[0] - m[0]) ** 2 + (new_m[1] - m[1]) ** 2 + (new_m[2] - m[2]) ** 2)
            m[:] = new_m
            if step2 < tol2:
                converged = True
                break
            for q in range(n_modes):
                if ((m[0] - modes[q, 0]) ** 2 + (m[1] - modes[q, 1]) ** 2
                        + (m[2] - modes[q, 2]) ** 2) < merge2:
                    merged = True
                    break
            if merged:
                break
        if merged:
            continue
        if converged:
            modes[n_modes] = m
            n_modes += 1
        den = _density_step(xs, ws, m, inv2h2, cut2, new_m)
        score = den * stick if (has_prev and s == 0) else den
        if score > best_score:
            best_score = score
            best_den = den
            best_m[:] = m
    if best_den <= 0.0:
        return False, 0.0
    norm = np.sqrt(best_m[0] ** 2 + best_m[1] ** 2 + best_m[2] ** 2)
    for a in range(3):
        out_pos[k, a] = best_m[a] + push * best_m[a] / norm
    return True, best_den


@jit
def _markers(points, probs, area, thr, bandwidth, n_seeds, max_iter, tol, merge, prev_pos, prev_ok,
             push, min_support, min_points, stick, votes, use_votes, out_pos, out_present,
             out_conf):
    for k in range(bandwidth.shape[0]):
        ok, conf = _one_part(points, probs, area, k, thr, bandwidth[k], n_seeds, max_iter, tol,
                             merge, prev_pos[k], prev_ok[k], push[k], min_support, min_points,
                             stick, votes, use_votes[k], out_pos)
        out_present[k] = ok
        out_conf[k] = conf
        if not ok:
            out_pos[k, 0] = np.nan
            out_pos[k, 1] = np.nan
            out_pos[k, 2] = np.nan


def markers_from_points(points: np.ndarray, probs: np.ndarray, area: np.ndarray,
                        previous: Markers | None = None,
                        params: MarkerParams = MarkerParams(),
                        floor_in_view: bool = True, votes: np.ndarray | None = None) -> Markers:
    """Markers from 3D points (n, 3) metres (camera frame), their part probabilities (n, 15)
    and the surface area each point stands for (n,) m^2 (see module doc). floor_in_view=False
    (the frame shows no floor) reports modes weaker than `no_floor_min_confidence_m2` missing.
    votes: (n, 15, 3) each point's offset to each part's centre, NaN for none
    (`PartProbabilities.votes`), used for the parts `params.votes` selects."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    probs = np.ascontiguousarray(probs, dtype=np.float32)
    area = np.ascontiguousarray(area, dtype=np.float64)
    n = points.shape[0]
    if points.shape != (n, 3) or probs.shape != (n, N_PARTS) or area.shape != (n,):
        raise ValueError(f"points (n, 3), probs (n, {N_PARTS}), area (n,) expected; got "
                         f"{points.shape}, {probs.shape}, {area.shape}")
    if votes is None:
        votes, use_votes = _NO_VOTES, np.zeros(N_PARTS, np.bool_)
    else:
        votes = np.ascontiguousarray(votes, dtype=np.float32)
        if votes.shape != (n, N_PARTS, 3):
            raise ValueError(f"votes (n, {N_PARTS}, 3) expected; got {votes.shape}")
        use_votes = np.asarray(params.votes, np.bool_)
    if n and not (np.all(np.isfinite(points)) and np.all(points[:, 2] > 0)):
        raise ValueError("points must be finite and in front of the camera (z > 0)")
    p = params
    if previous is not None:
        prev_pos = np.ascontiguousarray(previous.positions, dtype=np.float64)
        prev_ok = np.ascontiguousarray(previous.present, dtype=np.bool_)
        prev_ok = prev_ok & np.all(np.isfinite(prev_pos), axis=1) & (prev_pos[:, 2] > 0)
        prev_pos = np.where(prev_ok[:, None], prev_pos, 1.0)
    else:
        prev_pos = np.ones((N_PARTS, 3))
        prev_ok = np.zeros(N_PARTS, np.bool_)
    push = np.asarray(p.push_back_m, np.float64) if p.push_back else np.zeros(N_PARTS)
    pos = np.empty((N_PARTS, 3))
    present = np.zeros(N_PARTS, np.bool_)
    conf = np.zeros(N_PARTS)
    _markers(points, probs, area, np.float32(p.prob_threshold), np.asarray(p.bandwidth_m, np.float64),
             int(p.n_seeds), int(p.max_iterations), float(p.tolerance_m), float(p.merge_fraction),
             prev_pos, prev_ok, push,
             float(p.min_support_m2), int(p.min_points), float(p.previous_stickiness), votes,
             use_votes, pos, present, conf)
    if not floor_in_view:
        weak = present & (conf < np.asarray(p.no_floor_min_confidence_m2))
        present[weak] = False
        pos[weak] = np.nan
        conf[weak] = 0.0
    return Markers(pos, present, conf)


def find_markers(rows: np.ndarray, cols: np.ndarray, probs: np.ndarray, depth: np.ndarray,
                 intrinsics: CameraIntrinsics, stride: int = 1, previous: Markers | None = None,
                 params: MarkerParams = MarkerParams(), floor_in_view: bool = True,
                 votes: np.ndarray | None = None) -> Markers:
    """Markers from the forest's output (e.g. `PartProbabilities` fields): pixels (rows, cols)
    with depth > 0 in `depth` (H, W) float32 metres, probabilities (n, 15), optionally votes
    (n, 15, 3); each pixel stands for stride x stride image pixels. floor_in_view, votes: see
    `markers_from_points`."""
    rows = np.ascontiguousarray(rows, dtype=np.int32)
    cols = np.ascontiguousarray(cols, dtype=np.int32)
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth shape {depth.shape} differs from the intrinsics")
    if rows.shape != cols.shape or rows.ndim != 1 or probs.shape[0] != rows.shape[0]:
        raise ValueError("rows, cols and probs must describe the same pixels")
    if rows.size and (rows.min() < 0 or rows.max() >= depth.shape[0] or cols.min() < 0
                      or cols.max() >= depth.shape[1]):
        raise ValueError("pixel coordinates outside the image")
    if stride < 1:
        raise ValueError("stride must be >= 1")
    points = np.empty((rows.size, 3))
    area = np.empty(rows.size)
    _backproject(rows, cols, depth, intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy,
                 int(stride), points, area)
    valid = points[:, 2] > 0
    if votes is not None and np.shape(votes)[0] != rows.size:
        raise ValueError("votes and probs must describe the same pixels")
    if not valid.all():
        points, area, probs = points[valid], area[valid], np.asarray(probs)[valid]
        votes = None if votes is None else np.asarray(votes)[valid]
    return markers_from_points(points, probs, area, previous, params, floor_in_view, votes)


def markers_as_dict(markers: Markers) -> dict:
    """{part name: [x, y, z] or None} in BODY_PARTS order, as the pose JSONL writes them."""
    return {name: (markers.positions[k].tolist() if markers.present[k] else None)
            for k, name in enumerate(BODY_PARTS)}


def warmup() -> None:
    """Compile the kernels on a tiny cloud."""
    intr = CameraIntrinsics(8, 8, 8.0, 8.0, 3.5, 3.5)
    depth = np.full((8, 8), 2.0, np.float32)
    rr, cc = np.nonzero(np.ones((8, 8), bool))
    probs = np.full((rr.size, N_PARTS), 1.0 / N_PARTS, np.float32)
    probs[:, 0] = 1.0
    m = find_markers(rr, cc, probs, depth, intr, params=MarkerParams(min_support_m2=0.0))
    find_markers(rr, cc, probs, depth, intr, previous=m, params=MarkerParams(min_support_m2=0.0))
    votes = np.zeros((rr.size, N_PARTS, 3), np.float32)  # the vote path compiles the same kernel
    find_markers(rr, cc, probs, depth, intr, previous=m, params=MarkerParams(min_support_m2=0.0),
                 votes=votes)
