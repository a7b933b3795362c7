"""Steps 5-7 in one object: KNN search, local pose prior, MAP solve, with (re)initialisation.

Frames. Markers come in the WORLD frame (Y up). Database poses are canonical (root x/z = 0,
heading removed). Each frame the estimator works in a local frame: the world rotated about +Y
by psi and shifted by o, where psi and o are the heading and floor position of the best KNN
match once aligned to the markers. In that frame the root yaw of the aligned neighbours, of the
previous poses and of the solution is small, so their root Euler angles can be averaged,
differenced and optimised without gimbal lock or +-pi wraps; the pose is mapped back to the
world at the end (`edgemocap.prior.transform_root`, matrices, not angle sums).

Left/right duplicates: while tracking, two markers of a lateral pair (l/r shoulder, arms,
waist, legs) on the same blob mean the forest labelled one limb both sides; the one the
previous pose predicts farther away is dropped (`drop_duplicate_sides`): a wrong marker
costs the solver more than a missing one.

Far markers: while tracking, markers farther than `marker_gate_m` (25 cm) from where the last
pose puts them are left out for the frame, if no more than `marker_gate_max` (6) are
(`drop_far_markers`; more, and it is the last pose that is off, not they, and all are kept).
These are the forest's worst mistakes: a kick's raised shin labelled head and arms leaves the
lower-leg marker on the standing leg, and such a marker skews the KNN's rigid alignment, a
least-squares fit over the markers. Only once the performer has been clear of the image's left
and right edges for `marker_gate_in_view` frames (10; the tracker counts them, `frames_in_view`):
a performer walking into view is initialised from part of the body, that first pose can be
poor, and the markers correct it over the next frames only if the gate lets them.
Chosen on the tuning motions with three sensor-noise seeds each (14 motions x 3 x 120 frames;
MPJPE mm / angle deg on a treadmill, turning at 90 deg/s, crossing the room, starting from
behind turning at 45 deg/s): without 38.2 / 65.2 / 64.8 / 63.8 mm (6.55 / 8.69 / 8.27 / 8.54
deg); the gate on every tracked frame 37.5 / 58.8 / 66.7 / 59.3; after 10 frames clear of the
side edges 37.6 / 58.9 / 61.4 / 59.2 (6.51 / 8.22 / 8.21 / 8.19 deg; mAP better in all four);
after 30 frames 37.8 / 64.4 / 66.1 / 59.0. Held out (7 motions x 3 seeds, `edgemocap eval
--seeds 3`): crossing the room without 78.8 mm, the gate on every tracked frame 93.7 (two walks
entering the view kept a poor first pose: 02_01 108 -> 271, 16_16 75 -> 194 mm in single
runs), after 10 frames clear of the edges 78.0; all four scenes with it (docs/results.md)
33.0 / 52.2 / 78.8 / 63.2 -> 32.6 / 49.6 / 78.0 / 62.1 mm, angles and mAP better in all four
too.
`marker_gate_max` 6, not 4 as first chosen (before the depth check): in a spinning kick
(tuning 135_07 turning) five markers go wrong at once as the leg comes up (the raised leg
labelled arm and shoulder), all five were kept, the pose followed them and was 200-340 mm off
for ten frames. Tuning, three seeds (deg / mm / %, treadmill / crossing the room / turning /
back start), 4 -> 6: 3.87 / 18.0 / 98.1 -> 3.85 / 17.7 / 98.2, 5.05 / 30.3 / 88.4 -> 5.05 /
30.3 / 88.5, 4.74 / 27.2 / 95.8 -> 4.65 / 26.0 / 96.1, 5.03 / 28.3 / 95.6 -> 5.02 / 28.0 /
95.7; no limit at all (15) the same but the back start 27.9 / 95.8; 5 (one seed) half way.
Held out (three seeds, docs/results.md's history table, ten rows) the same to the last digit:
no held-out run has five or six far markers at once.
Re-tried with it, not kept: `marker_gate_m` 0.20 (one seed all four better, 31.6 / 26.2 / 27.8
-> 30.7 / 25.4 / 26.7 mm crossing the room / turning / back start; three seeds mixed: 17.7 ->
18.1 treadmill, 26.0 -> 26.9 turning, 30.3 -> 29.7 and 28.0 -> 27.3 the others); 0.15 (one seed,
treadmill 17.6 -> 18.7); 0.30 worse in three scenes; `marker_gate_in_view` 5 / 15 within 0.3 mm.
Earlier variants (single seeds, tuning, before the in-view rule): gates of 0.18 / 0.35 m 38.1 /
60.6 / 59.9 / 56.5 and 37.3 / 60.5 / 60.1 / 59.1 mm against 37.0 / 57.2 / 59.6 / 60.1 at 0.25;
not kept: a marker far for more
than 6 frames in a row used again (turning 71.7: the spinning kick 135_07 lost); no gate for 15
frames after an initialisation (held-out travel 84.9); the gate on the KNN only (held-out
travel 109.2); only markers whose confidence fell below 0.7 / 0.5 of the last frame's (tuning
38.3 / 62.0 / 67.1 / 60.9 and 38.3 / 61.6 / 63.9 / 62.3: the gains come from gating confident
markers).

Tried and not kept: a first pose only from 9 (or 11) markers or more, not 6 (a
performer entering at the image edge was initialised from 7 markers 650 mm off, tuning walk
02_02 crossing the room): tuning travel 63.3 -> 60.8 (60.6) mm, the other scenes unchanged;
held-out travel 68.9 -> 79.1 mm (16_16 75 -> 146, the rest unchanged); 8 database matches
tried as first poses, not 3 (`init_candidates`): tuning 37.8 / 62.9 / 63.1 / 63.7. Crossing
the room, single motions swing the mean by 10-30 mm either way with any change at the first
frames: judging such changes needs more motions or start points than these seven and
fourteen.

Tried and not kept, a travel-direction check (scratch prototype): crossing the room, a walk
entering the view side-on can be tracked turned round for good (held-out 02_01, 3 of 3 seeds,
and 16_16, 1 of 3, with the prior along its subspace: a pose fitting the markers within 2-3 cm,
21-35 cm from the truth, heading 170 deg off). Such a pose walks backwards. The check: while
tracking, when the root has moved faster than 0.6 m/s over the last second against the pose's
heading (cosine below -0.5), re-initialise from the labelled and from the swapped markers and
take the one facing the travel if its median residual is no worse than the normal solve's (or
at most 1.5 times it: the same held-out figures). Held out it fired exactly on those four runs
(02_01 274 / 264 / 261 -> 131 / 128 / 119 mm, 16_16 215 -> 114; crossing-the-room mean 93.2 ->
68.3 mm, 7.67 -> 7.11 deg), on the tuning motions never (42 runs, unchanged); but 8.8% of the
CMU frames that move faster than 0.6 m/s over a second move backwards (martial arts 135_*,
dance 05_*), and on such motions crossing the room (480 frames, 8 motions) it turned 5 of 20
checks round (1.5 times) and made three worse: 135_06 131 -> 153 mm, 05_08 231 -> 362, 135_09
104 -> 113; with "no worse" 3 of 17, and 135_09 unchanged. A performer who steps back is turned
round by it; a check needs a cue besides the residual (the forest's own front/back evidence,
knees bending forwards) before it can ship. That cue is now the depth image: the tracker
renders each pose against it and restarts (`restart`) when it disagrees (`edgemocap.depth_check`;
held out, crossing the room, 93.2 -> 56.4 mm).

Mirrored labels: in a depth image front and back hardly differ, so the forest labels a performer
turned away from the camera as if facing it, left as right; while tracking, when the swapped
left/right markers lie nearer the last pose than the markers as labelled, all pairs are swapped
(`labels_mirrored`). On (re)initialisation there is no last pose: the swapped set is searched
too, and taken when its best database match is clearly nearer (`init_mirror_ratio`); a body
seen from behind as if from the front bends its knees and elbows the wrong way, which no
database pose does.

Lower legs exchanged: seen side-on or from behind the two lower legs look alike; where they
pass each other in a stride their labels can flip, the tracked pose follows (the far-marker
gate does not see a change of 10-15 cm), and the limb sides (`edgemocap.limb_sides`) then
label the pixels by that pose, so the flip stays as the legs part: held out, a walk crossing
the room (16_16, noise seed 0) was tracked with its shins crossed for 15 frames, up to 17 cm
off, its markers fitted within 5 cm. No database pose crosses its shins behind its thighs: on
frames whose last pose is turned `leg_swap_turned_deg` or more from the camera, the markers
with the two lower legs exchanged are searched (markers' term only, best pose) and taken when
that beats the best of this frame's neighbours for the markers as labelled by
`leg_swap_ratio` (there, with both sets' global best, 0.43-0.80 at the onsets against 0.89 and
up on the frames tracked right).
Chosen on the tuning motions (one seed, MPJPE mean of 14, crossing the room / turning /
starting back to the camera / treadmill): off 31.63 / 26.98 / 30.44 / 17.72 mm; ratio 0.75
31.63 / 27.00 / 29.45 / 17.72; 0.85 31.45 / 27.01 / 29.26 / 17.72 (the labelled set's global
best instead of its neighbours' best: the same to the digit, one search more); searched only
where the exchanged set already beats the labelled one among the neighbours (no search on
most frames) 31.45 / 27.20 / 29.78; on every second turned frame 31.63 / 26.94 / 29.36. The
45 deg gate changes none of the tuning figures (every exchange came at 78-177 deg from the
camera) and leaves frames facing the camera without the search, which costs as much as the
frame's own KNN search (both read the whole database): held-out walk 02_01 turning in place,
64 of 86 frames searched, 1.7-1.9 ms each; the bench walk turning, one thread 59.3-61.9 ->
55.3-57.5 fps (a third round 43.4, the box), pipelined 76-98 -> 53-91 (noisy).

States: "init" on the first frame and after a loss (start from the best aligned database match,
no smoothness term), "ok" while tracking (warm start from the previous pose, smoothness on),
"lost" when fewer than `min_present` markers are seen or the median marker residual exceeds
`lost_residual_m` (over the 15 markers: with the floor contacts on, their two sole points are
fitted too and, fitted well, had kept a median over all 17 low through a loss; eight markers
thrown 0.3-0.6 m off gave 0.41 m over the 15 and 0.08 over the 17,
tests/test_pose_estimator.py); `ok` is then False and the next frame re-initialises.
`lost_residual_m` 0.16 m, not 0.12, since the floor contacts are off (`floor_contacts`): the
contacts' sole points, fitted well, had kept the median residual down through frames where the
forest's markers go wrong together (the spinning kick 135_07: right-arm markers 16-28 cm off),
the pose rode them out; without contacts a 0.12 m residual declared such frames lost and the
re-initialisation from the database landed 30-40 cm off. Tuning, three seeds (deg / MPJPE mm /
mAP %; treadmill, crossing the room, turning, back start, random builds): contacts, 0.12 (as
shipped before) 1.54 / 7.4 / 99.7, 2.79 / 16.2 / 90.1, 2.17 / 11.2 / 98.5, 2.48 / 14.1 / 97.5,
2.41 / 14.6 / 99.3; no contacts, 0.12 1.49 / 7.3 / 99.5, 2.69 / 15.7 / 90.0, 2.10 / 10.6 / 98.6,
2.54 / 15.2 / 97.2, 2.36 / 14.6 / 99.3; no contacts, 0.16 1.45 / 6.8 / 99.8, 2.68 / 15.6 / 90.5,
2.09 / 10.5 / 98.6, 2.35 / 12.7 / 98.2, 2.34 / 14.3 / 99.4 (every figure of every scene better
than as shipped before); contacts, 0.16 1.54 / 7.4 / 99.7, 2.75 / 16.1 / 90.5, 2.16 / 11.2 /
98.5, 2.35 / 12.6 / 98.3, 2.41 / 14.6 / 99.4 (the loss test alone gains crossing the room and
the back start; the contacts off, the angles everywhere). Held out: docs/results.md, the
history table.
Those runs took the median over the soles too; over the 15 markers alone, contacts on, 0.16:
1.54 / 7.4 / 99.7, 2.74 / 16.0 / 90.5, 2.17 / 11.2 / 98.5, 2.36 / 12.6 / 98.3, 2.41 / 14.6 /
99.4, the same within 0.01 deg / 0.1 mm / 0.1 point: 0.16 serves both.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from edgemocap import knn as knn_mod
from edgemocap import prior as prior_mod
from edgemocap.contacts import ContactParams, foot_contacts
from edgemocap.depth_term import DepthPoints, DepthTermParams, SurfaceMatcher
from edgemocap.frames import BODY_PARTS, N_PARTS, PART_INDEX, Markers
from edgemocap.markerset import LOWER_LEGS_EXCHANGED, MIRRORED, anchor_points, sole_points
from edgemocap.prior import fit_local_model, heading, transform_root
from edgemocap.skeleton.kinematics import PointKinematics, PointSet
from edgemocap.skeleton.pose import BODY_ANGLES, N_DOF, database_limits
from edgemocap.skeleton.skeleton import Skeleton
from edgemocap.solver import PoseSolver, SolverParams


@dataclass(frozen=True)
class EstimatorParams:
    """k_grid / b_max: the cross-validation grid of the local model; alpha, beta, sigma_m: the
    KNN distance; min_present: fewer present markers = lost; lost_residual_m: median marker
    residual (metres) above which tracking is declared lost; init_candidates: database matches
    tried as starting poses when (re)initialising (the best solve is kept).
    side_check / side_duplicate_m: drop one of two lateral markers on one blob while tracking
    (`drop_duplicate_sides`). marker_gate_m / marker_gate_max / marker_gate_in_view: while
    tracking, leave out markers farther than marker_gate_m from the last pose's if no more than
    marker_gate_max are, once the performer has been clear of the image's side edges for
    marker_gate_in_view frames (`drop_far_markers`, module doc). mirror_check: swap every
    left/right marker pair while tracking when the swapped set lies nearer the last pose
    (`labels_mirrored`). init_mirror_ratio: on
    (re)initialisation, swap them when the swapped set's best KNN distance is below this times
    the labelled set's (0 = never).

    single_thread_blas: limit BLAS/LAPACK to one thread for the whole process (threadpoolctl),
    on purpose. The only BLAS work per frame is the local model's eigendecompositions (20 x 20
    and 30 x 30 Gram matrices, LAPACK syevd through numba); OpenBLAS splits even these over
    its threads, which then spin against numba's and the camera's on two cores: a 30 x 30 eigh
    took 1.8 ms with 2 BLAS threads against 0.11 ms with one (same process, load ~4). A scoped
    limit per frame costs more than the stage (threadpoolctl re-queries the libraries), so
    the limit is process-wide and set once; a process that also runs large BLAS work (forest
    training, database builds) should not build a PoseEstimator, or pass False and set
    OPENBLAS_NUM_THREADS=1 for the tracker process instead."""

    k_grid: tuple[int, ...] = prior_mod.K_GRID
    b_max: int = prior_mod.B_MAX
    alpha: float = knn_mod.ALPHA
    beta: float = knn_mod.BETA
    sigma_m: float = knn_mod.SIGMA_M
    min_present: int = 6
    lost_residual_m: float = 0.16  # 0.12 while the floor contacts were on (module doc, "States")
    init_candidates: int = 3
    side_check: bool = True
    side_duplicate_m: float = 0.06
    # far markers left out while tracking (module doc, `drop_far_markers`); 0 m = never
    marker_gate_m: float = 0.25
    marker_gate_max: int = 6
    marker_gate_in_view: int = 10
    # the KNN's smoothness term covers the root heading too (`knn.knn_search`'s heading)
    heading_continuity: bool = True
    mirror_check: bool = True  # while tracking, un-mirror a left/right-mirrored labelling
    # Chosen on the tuning motions (TUNING_MOTIONS + _2, 120 frames) started back to the camera
    # (turning at 45 deg/s). With surface markers the swapped/labelled distance ratio was
    # 0.52-0.85 on 10 of 14 starts (1.09-1.13 on kicks and a run: stance poses), 0.93-4.1 on
    # starts facing the camera or side-on (travel, turning, treadmill), and 1.0 flipped a
    # side-on walk (81 -> 280 mm), so 0.9. With the forest's votes (`edgemocap.markers`) the
    # first frames' ratios are 0.37-0.95 from behind, 1.71-10.7 facing the camera; 0.9 -> 1.0:
    # back start 74.8 -> 73.7 mm, turning 64.7 -> 64.8, travel and treadmill the same to the
    # last digit; the bundled walk from behind sits at 0.92 (244 mm at 0.9, tracked at 1.0).
    init_mirror_ratio: float = 1.0
    # while tracking, the two lower-leg markers exchanged when that matches the database
    # better (`_lower_legs_fit_better_exchanged`), on frames the last pose is turned at least
    # leg_swap_turned_deg from the camera; 0 = never (module doc, "Lower legs exchanged")
    leg_swap_ratio: float = 0.85
    leg_swap_turned_deg: float = 45.0
    # fit the soles of feet on the floor (`edgemocap.contacts`): off since the joint limits of
    # `database_limits` (its module doc: a foot on its toes flattened; the dances gain)
    floor_contacts: bool = False
    contacts: ContactParams = field(default_factory=ContactParams)
    single_thread_blas: bool = True
    solver: SolverParams = field(default_factory=SolverParams)
    # the person's depth points fitted to the body surface after the markers (`depth_term`)
    depth_term: DepthTermParams = field(default_factory=DepthTermParams)

    def __post_init__(self):
        if not self.k_grid or min(self.k_grid) < 3:
            raise ValueError("EstimatorParams.k_grid needs values >= 3")
        if not 1 <= self.b_max <= 20:
            raise ValueError("EstimatorParams.b_max must be in 1..20")
        if not 2 <= self.min_present <= N_PARTS:
            raise ValueError(f"EstimatorParams.min_present must be in 2..{N_PARTS}")
        if not (np.isfinite(self.marker_gate_m) and self.marker_gate_m >= 0):
            raise ValueError("EstimatorParams.marker_gate_m must be a finite number >= 0")
        if not 0 <= self.marker_gate_max <= N_PARTS or self.marker_gate_in_view < 0:
            raise ValueError(f"EstimatorParams.marker_gate_max must be in 0..{N_PARTS} and "
                             "marker_gate_in_view >= 0")
        if not 0 <= self.init_mirror_ratio <= 1:
            raise ValueError("EstimatorParams.init_mirror_ratio must be in 0..1")
        if self.lost_residual_m <= 0 or self.init_candidates < 1:
            raise ValueError("EstimatorParams.lost_residual_m and init_candidates must be > 0")


@dataclass(frozen=True)
class EstimateResult:
    """pose: (36,) float64 world pose (the last good pose, or NaN, when ok is False).
    ok: a pose was produced and fits the markers. residual_m: median |f_i(q) - a_i| over present
    markers (NaN if not solved). timings_ms: {knn, prior, solve}. n_iterations: LM
    linearisations. state: "init" | "ok" | "lost". k, b: the local model chosen.
    neighbours: (K,) database rows found by the KNN search. side_fixes: lateral markers
    `drop_duplicate_sides` dropped this frame. far_markers: markers `drop_far_markers` left out
    this frame. mirrored: the left/right markers were swapped (`labels_mirrored`; on
    initialisation `EstimatorParams.init_mirror_ratio`). legs_exchanged: the two lower-leg
    markers were exchanged (`EstimatorParams.leg_swap_ratio`)."""

    pose: np.ndarray
    ok: bool
    residual_m: float
    timings_ms: dict
    n_iterations: int
    state: str
    k: int = 0
    b: int = 0
    neighbours: np.ndarray | None = None
    side_fixes: int = 0
    mirrored: bool = False
    far_markers: int = 0
    legs_exchanged: bool = False


class EstimatorState(NamedTuple):
    """A `PoseEstimator`'s per-stream history (`save_state` / `load_state`): the last two
    world poses (oldest first; empty when not tracking) and their headings (radians), the
    last pose's predicted anchors (or None: posed again on use), the last KNN neighbours (or
    None), and the last good pose (NaN before any)."""

    history: list
    headings: list
    predicted: np.ndarray | None
    neighbours: np.ndarray | None
    last_pose: np.ndarray


def _turned(points: np.ndarray, c: float, s: float) -> np.ndarray:
    """Points (..., 3) turned about the vertical (Y) axis, c, s = cos, sin of the angle: world
    -> the solver's local frame (the estimator's markers, depth points and root shifts)."""
    return np.stack([c * points[..., 0] + s * points[..., 2], points[..., 1],
                     -s * points[..., 0] + c * points[..., 2]], axis=-1)


_LOWER_LEGS = [PART_INDEX["l_lower_leg"], PART_INDEX["r_lower_leg"]]
# rows of `PoseEstimator._prediction`: the 15 marker anchors, then the soles, then the hands
_SOLES = [N_PARTS, N_PARTS + 1]
_HANDS = {"l": N_PARTS + 2, "r": N_PARTS + 3}
# the hand point: the far end of this bone, or of the next one found up the arm
_HAND_BONES = ("hand", "wrist", "radius")


def _limb_rows() -> np.ndarray:
    """(6, 2, 3) rows of `_prediction` along each limb of `limb_sides.LIMBS`, per side."""
    from edgemocap.limb_sides import LIMBS

    def row(name, side):
        if name == "sole":
            return _SOLES[0] if side == "l" else _SOLES[1]
        if name == "hand":
            return _HANDS[side]
        return PART_INDEX[f"{side}_{name}"]

    path = {"lower_leg": ("upper_leg", "lower_leg", "sole"),
            "shoulder": ("shoulder", "shoulder", "upper_arm"),
            "upper_arm": ("shoulder", "upper_arm", "lower_arm"),
            "lower_arm": ("upper_arm", "lower_arm", "hand"),
            "waist": ("waist", "waist", "upper_leg"),
            "upper_leg": ("waist", "upper_leg", "lower_leg")}
    return np.array([[[row(n, side) for n in path[limb]] for side in "lr"] for limb in LIMBS])


_LIMB_ROWS = _limb_rows()
# rows of `_prediction` after the hands: per side (left, right) the joints of `_JOINT_BONES`
_JOINTS_FROM = N_PARTS + 4
# the limbs' joints (`_joint_points`), for the limb segments (`edgemocap.limb_segments`)
_JOINT_BONES = ("femur", "tibia", "foot", "toes_end", "humerus", "radius", "wrist")


def _joint_rows() -> np.ndarray:
    """(2, 2, 4) rows of `_prediction` along each chain of `limb_segments.CHAINS`, per side."""
    n = len(_JOINT_BONES)
    leg = [[_JOINTS_FROM + n * s + k for k in range(4)] for s in range(2)]
    arm = [[_JOINTS_FROM + n * s + k for k in range(4, 7)] + [_HANDS[side]]
           for s, side in enumerate("lr")]
    return np.array([leg, arm])


_JOINT_ROWS = _joint_rows()


def _joint_points(skeleton: Skeleton) -> PointSet:
    """The points of `_JOINT_BONES` per side: a bone's start; the toes' end (the foot's
    where the skeleton has no toes); the wrist's start, or the radius's end without one."""
    bones, offsets = [], []

    def end_of(bone):
        b = skeleton.index(bone)
        bones.append(b)
        offsets.append(skeleton.lengths[b] * skeleton.directions[b])

    for side in "lr":
        for name in _JOINT_BONES:
            if name == "toes_end":
                end_of(side + ("toes" if side + "toes" in skeleton.names else "foot"))
            elif name == "wrist" and side + "wrist" not in skeleton.names:
                end_of(side + "radius")
            else:
                bones.append(skeleton.index(side + name))
                offsets.append(np.zeros(3))
    return PointSet(np.array(bones, np.int32), np.array(offsets, np.float64))


# each part's index on the other side (central parts map to themselves)
_LATERAL = MIRRORED != np.arange(len(BODY_PARTS))


def labels_mirrored(positions: np.ndarray, present: np.ndarray, predicted: np.ndarray) -> bool:
    """True when the present left/right markers (15, 3) lie nearer the `predicted` (15, 3)
    marker positions of the other side than of their own, summed over them: the forest took
    the performer's back for their front and labelled left as right throughout.

    In this depth model front and back hardly differ (the body is near-symmetric front to
    back; the feet and the bend of knees and elbows tell them apart), so the forest labels a
    performer who turns their back on the camera as if facing it, mirrored. The pose that
    fits such markers is the mirror image turned 180 deg; tracking knows better from the last
    pose. Measured (`edgemocap eval --turn 90`: treadmill motions turned in place at 90
    deg/s, 120 frames; `--travel`: the walks crossing the room): tuning motions turning
    134 -> 111 mm (at a stricter rule, mirrored fit < 0.7 / 0.85 / 0.95 x the own fit: 131 /
    119 / 117 mm);
    held-out turning 108 -> 89 mm, travelling 105 -> 94 mm; treadmill motions unchanged to
    the 0.1 mm (there the forest is right and the swapped set never fits better). Measured
    before the limb sides covered every part when turned away (`edgemocap.limb_sides`);
    with them it changes nothing on the tuning runs (turning 72.4 mm with or without)."""
    use = present & _LATERAL
    if not use.any():
        return False
    own = np.linalg.norm(positions[use] - predicted[use], axis=1).sum()
    other = np.linalg.norm(positions[use] - predicted[MIRRORED][use], axis=1).sum()
    return bool(other < own)


LATERAL_PAIRS = tuple((i, int(MIRRORED[i])) for i, p in enumerate(BODY_PARTS)
                      if p.startswith("l_"))


def drop_duplicate_sides(positions: np.ndarray, present: np.ndarray, predicted: np.ndarray,
                         duplicate_m: float = 0.06):
    """`present` with one marker of each lateral pair (l, r) dropped where both lie within
    `duplicate_m` of each other: the forest labelled one limb both sides (crossing legs seen
    from the side), so one of them is wrong; the one whose `predicted` (15, 3) position is
    farther from the blob goes. Returns (present copy, n_dropped).

    Measured on the tuning motions (edgemocap eval, 120 frames each): mean angle error 8.51 ->
    8.30 deg, MPJPE 66 -> 60 mm; 4 or 10 cm did worse (8.51, 8.35 deg). Swapping a pair that
    fits the prediction better swapped gained nothing (8.30 deg with or without it) and lost
    at a 0.5 margin (8.66 deg): it also keeps a wrong pose wrong, so it is not done.
    """
    ok = np.array(present, dtype=bool, copy=True)
    dropped = 0
    for left, right in LATERAL_PAIRS:
        if ok[left] and ok[right] and np.sum((positions[left] - positions[right]) ** 2) < duplicate_m ** 2:
            blob = 0.5 * (positions[left] + positions[right])
            near_left = np.sum((blob - predicted[left]) ** 2) < np.sum((blob - predicted[right]) ** 2)
            ok[right if near_left else left] = False
            dropped += 1
    return ok, dropped


def drop_far_markers(positions: np.ndarray, present: np.ndarray, predicted: np.ndarray,
                     gate_m: float, max_far: int = N_PARTS) -> tuple[np.ndarray, int]:
    """`present` without the markers (15, 3) farther than `gate_m` from their `predicted`
    (15, 3) positions, unless more than `max_far` are: then the pose is what is off, not they,
    and all are kept. Returns (present copy, n_dropped)."""
    present = np.array(present, dtype=bool)
    far = present & (np.linalg.norm(positions - predicted, axis=1) > gate_m)
    n_far = int(far.sum())
    if n_far > max_far:
        return present, 0
    return present & ~far, n_far


_BLAS_LIMITED = []


def _limit_blas_threads() -> None:
    if _BLAS_LIMITED:
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it, set OPENBLAS_NUM_THREADS=1 before starting
        return
    _BLAS_LIMITED.append(threadpool_limits(limits=1, user_api="blas"))


class PoseEstimator:
    """KNN + local prior + LM for one actor; keeps the per-stream history (two last poses)."""

    def __init__(self, skeleton: Skeleton, database_poses, marker_offsets=None,
                 params: EstimatorParams | None = None, body_shape=None):
        self.params = params or EstimatorParams()
        if self.params.single_thread_blas:
            _limit_blas_threads()
        poses = getattr(database_poses, "poses", database_poses)
        poses = np.asarray(poses)
        if poses.ndim != 2 or poses.shape[1] != N_DOF or poses.shape[0] < max(self.params.k_grid):
            raise ValueError(f"database_poses must be (N >= {max(self.params.k_grid)}, {N_DOF})")
        self.skeleton = skeleton
        self.db_poses = np.ascontiguousarray(poses, dtype=np.float64)
        self.root_axis = np.ascontiguousarray(skeleton.axis_rotations[0], dtype=np.float64)
        self.db: knn_mod.KnnDatabase | None = None
        self._limits = self._joint_limits()  # the build does not change them (`set_build`)
        self._build_models(marker_offsets, body_shape)
        self.k_search = min(max(self.params.k_grid), self.db.n_poses)
        self.reset()

    def _build_models(self, marker_offsets, body_shape) -> None:
        """What the marker offsets and the build decide: the database's markers, the solver's
        anchors, the depth term's surface and the last pose's predicted points."""
        skeleton = self.skeleton
        kin = PointKinematics(skeleton, anchor_points(skeleton, marker_offsets))
        markers = kin.positions(self.db_poses)  # ~45 ms for the 39,322 poses shipped
        if self.db is None:
            self.db = knn_mod.prepare_database(markers, self.db_poses)
        else:  # another build (`set_build`): the same poses, their angle layouts kept
            self.db = knn_mod.with_markers(self.db, markers)
        self.solver = PoseSolver(skeleton, marker_offsets, self.params.solver,
                                 sole_points(skeleton) if self.params.floor_contacts else None,
                                 self.params.contacts.axes, self._limits)
        self.surface = SurfaceMatcher(skeleton, self.params.depth_term, body_shape)
        # where this frame's markers, soles and limbs should be: the 15 marker anchors, the
        # 2 sole points, the 2 hands and the limbs' joints on the last pose, posed once per
        # pose (`_prediction`)
        anchors, soles = anchor_points(skeleton, marker_offsets), sole_points(skeleton)
        hands = np.array([next(skeleton.index(side + b) for b in _HAND_BONES
                               if side + b in skeleton.names) for side in "lr"], dtype=np.int32)
        hand_ends = skeleton.lengths[hands, None] * skeleton.directions[hands]
        self._prediction_kinematics = PointKinematics(skeleton, PointSet.join(
            anchors, soles, PointSet(hands, hand_ends), _joint_points(skeleton)))
        self._predicted = None

    def _joint_limits(self):
        """The database's (`database_limits`) with the prior; without it (IK, the ablation's
        markers only) the ASF's: the database's range is what it knows of poses, as the prior
        is, and IK within it reached poses no one holds (held out, seed 0: 19.1 deg, the
        femurs and feet 90-170 deg off, against 4.5 within the ASF's: docs/eval)."""
        return database_limits(self.skeleton, self.db_poses) if self.params.solver.use_prior \
            else None

    def set_build(self, marker_offsets, body_shape) -> None:
        """Another performer's build mid-stream (`edgemocap.build_estimate`): the models
        rebuilt for its marker offsets and body shape, the tracked history kept (~80 ms here:
        the database's markers posed again)."""
        self._build_models(marker_offsets, body_shape)

    def reset(self) -> None:
        """Forget the history: the next frame initialises from the database."""
        self._stop_tracking()
        self._last_pose = np.full(N_DOF, np.nan)

    def _stop_tracking(self) -> None:
        """Drop the tracked history and what is derived from it (the last pose stays)."""
        self._history: list[np.ndarray] = []
        self._headings: list[float] = []  # of the _history poses, taken once per pose
        self._predicted: np.ndarray | None = None  # `_prediction` of _history[-1]
        self._neighbours: np.ndarray | None = None

    @property
    def tracking(self) -> bool:
        return bool(self._history)

    def save_state(self) -> EstimatorState:
        """The per-stream history, for `load_state` (the tracker's depth check tries restarts
        and keeps the tracked pose when none is better)."""
        return EstimatorState(list(self._history), list(self._headings), self._predicted,
                              self._neighbours, self._last_pose.copy())

    def load_state(self, state: EstimatorState) -> None:
        self._history, self._headings = list(state.history), list(state.headings)
        self._predicted, self._neighbours = state.predicted, state.neighbours
        self._last_pose = np.array(state.last_pose, dtype=np.float64)

    def restart(self, markers: Markers, swapped: bool = False,
                depth_points: DepthPoints | None = None,
                init_candidates: int | None = None) -> EstimateResult:
        """Forget the history and initialise from `markers`, as labelled or with every
        left/right pair swapped (`swapped`), without the mirror choice of `estimate`'s
        initialisation: a candidate pose for the tracker's depth check. depth_points,
        init_candidates: as for `estimate`."""
        self.reset()
        if swapped:
            markers = markers.reordered(MIRRORED)
        return self.estimate(markers, choose_mirror=False, depth_points=depth_points,
                             init_candidates=init_candidates)

    def _prediction(self) -> np.ndarray:
        """(33, 3) world marker anchors, sole points (left, right), hands (left, right) and
        the limbs' joints (`_JOINT_ROWS`) on the last tracked pose; posed on first use after
        each new pose (the tracker's limb sides and segments, then the mirror and side checks
        and the contacts of `estimate`, read it in one frame). Only while tracking."""
        if self._predicted is None:
            self._predicted = self._prediction_kinematics.positions(self._history[-1])
        return self._predicted

    def predicted_limbs(self) -> np.ndarray | None:
        """(6, 2, 3, 3) world points along each left/right limb of `limb_sides.LIMBS` on the
        last tracked pose (e.g. the lower leg: upper-leg and lower-leg marker anchors, sole
        point), None when not tracking."""
        if not self.tracking:
            return None
        return self._prediction()[_LIMB_ROWS]

    def predicted_segments(self) -> np.ndarray | None:
        """(2, 2, 4, 3) world joints along each chain of `limb_segments.CHAINS` (leg, arm)
        and side (left, right) on the last tracked pose: hip, knee, ankle, toe end; shoulder,
        elbow, wrist, hand end. None when not tracking."""
        if not self.tracking:
            return None
        return self._prediction()[_JOINT_ROWS]

    def predicted_heading(self) -> float | None:
        """The last tracked pose's heading (radians about +Y; 0 faces the camera, whose side of
        the world is +Z), None when not tracking."""
        if not self.tracking:
            return None
        return self._headings[-1]

    def _to_local(self, poses, yaw, origin):
        shift = -_turned(origin, np.cos(-yaw), np.sin(-yaw))
        return transform_root(poses, -yaw, shift, self.root_axis)

    def estimate(self, markers: Markers, floor_points: np.ndarray | None = None,
                 frames_in_view: int = 0, choose_mirror: bool = True,
                 depth_points: DepthPoints | None = None,
                 init_candidates: int | None = None) -> EstimateResult:
        """The world pose for one frame of world-frame markers. floor_points: the person's
        lowest world points (`contacts.low_points`), for the floor contacts while tracking.
        frames_in_view: for how many frames, this one included, the performer has been clear
        of the image's side edges (`Tracker`; the far-marker gate waits for
        `marker_gate_in_view`). choose_mirror: on initialisation, search the swapped markers
        too (`init_mirror_ratio`); False takes them as given (`restart`). depth_points: the
        person's world points (`depth_term.person_points`) with the camera's centre
        (`DepthPoints`), fitted to the body surface after the markers' solve when
        `EstimatorParams.depth_term` is enabled. init_candidates: on initialisation, this many
        database matches as first poses instead of `EstimatorParams.init_candidates`."""
        p = self.params
        positions = np.asarray(markers.positions, dtype=np.float64)
        present = np.asarray(markers.present, dtype=bool) & np.isfinite(positions).all(axis=1)
        tracking = self.tracking
        # the last pose's marker anchors (and sole points), where this frame's should be near
        predicted = self._prediction() if tracking else None
        n_far = 0
        if tracking and p.marker_gate_m > 0 and frames_in_view >= p.marker_gate_in_view:
            present, n_far = drop_far_markers(positions, present, predicted[:N_PARTS],
                                              p.marker_gate_m, p.marker_gate_max)
        if int(present.sum()) < p.min_present:
            return self._lost(np.nan, {"knn": 0.0, "prior": 0.0, "solve": 0.0}, 0)
        n_side_fixes = 0
        mirrored = False
        if tracking and p.mirror_check:
            mirrored = labels_mirrored(positions, present, predicted[:N_PARTS])
            if mirrored:
                positions, present = positions[MIRRORED], present[MIRRORED]
        if tracking and p.side_check:
            present, n_side_fixes = drop_duplicate_sides(positions, present, predicted,
                                                         p.side_duplicate_m)
        smooth = tracking and len(self._history) >= 2
        prev1 = self._history[-1] if smooth else None
        prev2 = self._history[-2] if smooth else None
        seed = None
        if self._neighbours is not None:
            seed = np.concatenate([self._neighbours, np.minimum(self._neighbours + 1,
                                                                self.db.n_poses - 1)])

        predicted_heading = None
        if smooth and p.heading_continuity:  # 2 h_-1 - h_-2, the step taken across +-pi
            h2, h1 = self._headings
            predicted_heading = float(h1 + np.angle(np.exp(1j * (h1 - h2))))

        def search(markers, seed_rows):
            return knn_mod.knn_search(self.db, None, markers, present, prev1, prev2,
                                      self.k_search, seed=seed_rows, heading=predicted_heading,
                                      alpha=p.alpha, beta=p.beta if smooth else 0.0,
                                      sigma=p.sigma_m)

        t0 = time.perf_counter()
        found = search(positions, seed)
        legs_exchanged = False
        if (tracking and p.leg_swap_ratio > 0 and present[_LOWER_LEGS].all()
                and prior_mod.turned_more_than(self._headings[-1], p.leg_swap_turned_deg)):
            legs_exchanged = self._lower_legs_fit_better_exchanged(positions, present, found)
            if legs_exchanged:  # searched again: the neighbours of the exchanged set
                positions = positions[LOWER_LEGS_EXCHANGED]
                found = search(positions, found.indices)
        if not tracking and choose_mirror and p.init_mirror_ratio > 0:  # ask the database
            swapped = knn_mod.knn_search(self.db, None, positions[MIRRORED], present[MIRRORED],
                                         None, None, self.k_search, alpha=p.alpha, beta=0.0,
                                         sigma=p.sigma_m)
            if swapped.distances[0] < p.init_mirror_ratio * found.distances[0]:
                found, mirrored = swapped, True
                positions, present = positions[MIRRORED], present[MIRRORED]
        t1 = time.perf_counter()
        best = transform_root(self.db_poses[found.indices[0]], found.yaw[0],
                              found.translation[0], self.root_axis)
        yaw = float(heading(best, self.root_axis)[0])
        origin = np.array([best[0], 0.0, best[2]])
        # world -> local composed with each neighbour's alignment in one rigid motion:
        # Ry(-psi) (Ry(yaw_n) x + t_n - o) = Ry(yaw_n - psi) x + Ry(-psi) (t_n - o)
        c, s = np.cos(-yaw), np.sin(-yaw)
        shift = _turned(found.translation - origin, c, s)
        local = transform_root(self.db_poses[found.indices], found.yaw - yaw, shift,
                               self.root_axis)
        model = fit_local_model(local, p.k_grid, p.b_max, p.solver.translation_scale_m)
        t2 = time.perf_counter()
        if p.floor_contacts:  # the soles of standing feet join the markers (timed as solve)
            soles, on_floor = np.zeros((2, 3)), np.zeros(2, dtype=bool)
            if tracking and floor_points is not None:
                soles, on_floor = foot_contacts(floor_points, predicted[_SOLES],
                                                positions[_LOWER_LEGS], present[_LOWER_LEGS],
                                                p.contacts)
            positions = np.concatenate([positions, soles])
            present = np.concatenate([present, on_floor])
        observed = _turned(positions - origin, c, s)
        term = p.depth_term
        local_points = local_camera = None
        if term.enabled and depth_points is not None and len(depth_points.points):
            local_points = _turned(np.asarray(depth_points.points, dtype=np.float64) - origin,
                                   c, s)
            local_camera = _turned(np.asarray(depth_points.camera, dtype=np.float64) - origin,
                                   c, s)
        rounds = term.rounds if local_points is not None else 0
        prev_a = prev_b = None
        prior_on = p.solver.use_prior and p.solver.lambda_prior > 0
        if tracking:
            start = self._to_local(self._history[-1], yaw, origin)
            if smooth:
                prev_a, prev_b = self._to_local(np.stack([prev1, prev2]), yaw, origin)
            # the depth rounds move the pose on anyway: a markers' fit to convergence only
            # drifts towards the markers' biases first (`depth_term` module doc); without the
            # prior to hold it (the IK ablation) a single step is worse, so IK runs in full
            result = self.solver.solve(start, observed, present, model, prev_a, prev_b,
                                       max_iterations=term.markers_iterations
                                       if rounds and prior_on else None)
            n_iter = result.n_iterations
        else:
            result, n_iter = None, 0
            n_starts = p.init_candidates if init_candidates is None else int(init_candidates)
            for start in local[:max(1, n_starts)]:
                r = self.solver.solve(start, observed, present, model)
                n_iter += r.n_iterations
                if result is None or r.energy < result.energy:
                    result = r
        # the depth term after the markers' solve: matched at the last pose instead (one
        # solve fewer) its stale matches hold the body back (tuning, treadmill, weight 320:
        # 3.99 -> 4.77 deg, 20.0 -> 29.1 mm; `depth_term` module doc)
        nearest = np.full(len(local_points), -1, np.int32) if rounds else None
        for _round in range(rounds):  # match at the pose so far, solve, match again
            surface = self.surface.match(result.pose, local_points, nearest, local_camera)
            result = self.solver.solve(result.pose, observed, present, model, prev_a, prev_b,
                                       max_iterations=term.iterations, surface=surface)
            n_iter += result.n_iterations
            # settled: the next match would be the same. Not for IK (no prior): a round there
            # can settle and the next move on again (docs/eval, seed 0: 4.86 deg with every
            # round, 5.32 with the stop)
            if term.stop_converged and prior_on and result.converged \
                    and result.n_iterations == 1:
                break
        t3 = time.perf_counter()
        timings = {"knn": (t1 - t0) * 1e3, "prior": (t2 - t1) * 1e3, "solve": (t3 - t2) * 1e3}
        # over the 15 markers only: fitted floor-contact soles (`floor_contacts`) would keep the
        # median low through frames where the markers go wrong together, hiding a loss
        residual = float(np.nanmedian(result.marker_error[:N_PARTS]))
        self._neighbours = found.indices
        if not np.isfinite(residual) or residual > p.lost_residual_m:
            return self._lost(residual, timings, n_iter, model, found.indices)
        pose = transform_root(result.pose, yaw, origin, self.root_axis)
        self._history = (self._history + [pose])[-2:]
        self._headings = (self._headings + [float(heading(pose, self.root_axis)[0])])[-2:]
        self._predicted = None
        self._last_pose = pose
        return EstimateResult(pose.copy(), True, residual, timings, n_iter,
                              "ok" if tracking else "init", model.k, model.b, found.indices,
                              n_side_fixes, mirrored, n_far, legs_exchanged)

    def _lower_legs_fit_better_exchanged(self, positions, present, found) -> bool:
        """Do the markers with the two lower legs exchanged match the database better (the
        markers' term alone, best pose) than as labelled match this frame's neighbours, by
        `leg_swap_ratio`?"""
        p = self.params
        labelled = knn_mod.marker_distances(self.db, positions, present, found.indices,
                                            alpha=p.alpha, sigma=p.sigma_m).min()
        exchanged = knn_mod.knn_search(self.db, None, positions[LOWER_LEGS_EXCHANGED], present,
                                       k=1, seed=found.indices, alpha=p.alpha, beta=0.0,
                                       sigma=p.sigma_m).distances[0]
        return exchanged < p.leg_swap_ratio * labelled

    def _lost(self, residual, timings, n_iter, model=None, neighbours=None) -> EstimateResult:
        self._stop_tracking()
        return EstimateResult(self._last_pose.copy(), False, float(residual), timings, n_iter,
                              "lost", model.k if model else 0, model.b if model else 0,
                              neighbours)

    def warmup(self) -> None:
        """Compile every kernel (KNN, prior, solver, kinematics) on tiny inputs."""
        knn_mod.warmup(threaded=self.db.n_poses >= knn_mod.PARALLEL_MIN_POSES)
        prior_mod.warmup()
        self.solver.warmup()
        saved = (self._history, self._headings, self._neighbours, self._last_pose,
                 self._predicted)
        q = self.db_poses[0]
        pts = self.solver.positions(q)
        m = Markers(pts[:N_PARTS], np.ones(N_PARTS, dtype=bool), np.ones(N_PARTS))
        # floor points under the soles, enough of them for `foot_contacts` to run its full path
        floor = pts[N_PARTS:].repeat(self.params.contacts.min_points, axis=0)
        for _ in range(3):
            self.estimate(m, floor)
        (self._history, self._headings, self._neighbours, self._last_pose,
         self._predicted) = saved


__all__ = ["BODY_ANGLES", "EstimateResult", "EstimatorParams", "PoseEstimator"]
