"""The tracked pose checked against the depth image, and a restart when another pose fits better.

The markers say where 15 body parts are; they do not say whether the body faces the camera or
away from it. A performer entering the view side-on can be initialised turned round, and the
labels then agree with that pose (left and right swapped, the knees' bend hardly visible in 15
part centres), so the marker residual stays low and tracking never recovers (held-out walk
02_01 crossing the room: 274 mm for all 120 frames, its markers fitted within 2-3 cm). The
depth image does see it: rendered with the body model, a turned-round or otherwise wrong pose
covers other pixels at other depths than the performer.

Each tracked frame the pose is rendered (`edgemocap.body.render`, the body model of
`edgemocap.body.model` on the tracker's skeleton, every `downscale`-th pixel: a 160x120 image
for a 640x480 camera) and compared with the person's pixels: per pixel of the union of the two
silhouettes, |z_observed - z_model| clipped at `clip_m`, and `clip_m` where only one of them
has the person; the mean is the pose's disagreement (metres). A well tracked pose scores
3-5 cm (the body model is not the performer's shape, and its edges never match), a pose
tracked turned round or lost 7-9 cm, the true pose 1.3-2.5 cm (tuning motions, rendered).
Above `threshold_m` the tracker restarts the pose from the same markers five times: as
labelled, with every left/right pair swapped (`PoseEstimator.restart`), as labelled
without the four leg markers (`LEG_PARTS`: the lower legs' pixels are the forest's most mixed,
between the two legs and the thighs, and a walk towards the camera can have both lower-leg
markers on the thighs, which folds the legs; without them the prior places the legs), with
the two legs exchanged, upper and lower (`LEGS_EXCHANGED`, below), and without the four arm
markers (`ARM_PARTS`, below). It keeps the candidate that scores lowest if it scores below
`gain` times the tracked pose's; else the tracked pose stays (and, with `cooldown_frames`, no
restart is tried for that many frames).

Chosen on the tuning motions (heldout.TUNING_MOTIONS + TUNING_MOTIONS_2, 14 x 120 frames, one
noise seed unless said, MPJPE mm; a scratch prototype first, reproduced by this code to the last
digit). With the first two restarts only: turning in place at 90 deg/s, where it mattered most
(56.29 without the check), threshold 0.04 / 0.05 / 0.06 m at gain 0.8: 53.72 / 53.99 / 55.40,
restarts tried on 54% / 25% / 12% of the frames and kept 19 / 10 / 4 times; gain 0.9 at 0.05:
54.41; a cooldown after a restart not kept of 2 / 5 / 10 frames: 54.84 / 55.15 / 55.41 (at 10:
62 restarts tried, 3 kept), so none by default; clip 0.2 m with threshold 0.08: 53.88, and
crossing the room 61.31 against 61.24. At 0.05 / 0.8 the other scenes: on a treadmill 36.86 ->
36.64 (restarts tried on 9% of frames), crossing the room 61.51 -> 61.24, starting back to the
camera 61.11 -> 61.11. The third restart, without the leg markers: crossing the room 61.24 ->
58.08, turning 53.99 -> 53.99. Three seeds (42 runs a scene; deg / mm / %), without the check
-> two restarts -> three (shipped): on a treadmill 6.26 / 36.68 / 94.49 -> 6.24 / 36.58 / 94.55
-> 6.24 / 36.56 / 94.55; turning 7.73 / 56.89 / 88.34 -> 7.61 / 55.23 / 88.86 -> 7.56 / 54.22 /
89.11; crossing the room 7.80 / 61.75 / 81.34 -> 7.77 / 61.57 / 81.46 -> 7.70 / 59.39 / 82.02;
back start 7.78 / 59.90 / 87.92 -> 7.77 / 59.77 / 87.98 -> 7.77 / 59.80 / 88.00.

Held out, three seeds per motion (`edgemocap eval --experiment crossval --frames 120 --seeds
3`, 21 runs a scene, without -> with the check): on a treadmill 5.33 / 32.3 / 95.8 -> 5.32 /
32.2 / 95.8; turning 6.45 / 48.8 / 91.0 -> 6.33 / 46.4 / 91.7; crossing the room 7.67 / 93.2 /
77.3 -> 6.80 / 56.4 / 87.3 (the walk 02_01, which entered the view side-on and stayed turned
round, 274 / 264 / 261 -> 55 / 63 / 55 mm; 16_16's turned-round seed 215 -> 71); back start
7.09 / 60.9 / 87.7 -> 7.05 / 60.2 / 87.9. (With two restarts: the same on a treadmill and
crossing the room, turning and back start unchanged from without.)

The fourth restart, the legs exchanged: a performer entering the view side-on can have the
near leg labelled with the far leg's side and the far leg with the near one's, thighs and
shins alike (held-out walk 02_01 crossing the room, noise seed 0: frames 0-6 tracked with the
feet 50-60 cm off, each on the other's place, the markers fitted; swapping every pair turns
the arms round too, and a pose with its legs alone the wrong way round is a fine stride to the
database). The case came from that held-out run; on the tuning motions it changes nothing
(one seed, all four scenes the same to the last digit; three seeds, crossing the room 5.08 /
30.9 / 88.4 -> 5.05 / 30.3 / 88.4, turning 27.2 mm both). Held out, three seeds: crossing the
room 4.71 / 30.3 / 94.3 -> 4.56 / 28.0 / 94.9 (deg / mm / %), turning 3.99 -> 3.98 deg, the
treadmill and the back start the same. `edgemocap bench --no-reference --turn 90`, alternated
with three restarts (two pairs): "solve" mean 1.49 / 1.39 -> 1.43 / 1.43 ms, within the noise.

`threshold_m` 0.04, not 0.05, re-chosen after the fourth restart and the far-marker gate's six
(`pose_estimator`): tuning, three seeds (deg / mm / %), 0.05 -> 0.04: treadmill 3.85 / 17.7 /
98.2 -> 3.82 / 17.4 / 98.3, crossing the room 5.05 / 30.3 / 88.5 -> 5.04 / 30.0 / 88.5, turning
4.65 / 26.0 / 96.1 -> 4.62 / 25.6 / 96.2, back start 5.02 / 28.0 / 95.7 -> 4.98 / 27.8 / 95.7.
Held out, three seeds: treadmill 3.60 / 17.7 / 98.3 -> 3.59 / 17.5 / 98.4, crossing the room
4.56 / 28.0 / 94.9 -> 4.54 / 27.8 / 95.0 (94.998), turning 3.98 / 20.7 / 97.4 -> 3.95 / 20.3 /
97.6, back start 3.89 / 20.8 / 98.0 -> 3.88 / 20.7 / 98.1. Cost: restarts are tried on more
frames (turning, measured when 0.05 was chosen: 54% of the frames at 0.04, 25% at 0.05);
`edgemocap bench --no-reference --turn 90`, alternated (two pairs, a slow stretch of the box):
"solve" mean 1.89 / 2.10 -> 2.13 / 2.37 ms. 0.06 and `gain` 0.9 (one seed) within 0.3 mm of
0.05.

The fifth restart, without the arm markers: side-on the forest can give the near forearm the
far one's side and put the far one's marker elsewhere (tuning 127_31, a run ducking under
something, crossing the room: for 30 frames the left forearm's marker on the right forearm,
the right one's 33-48 cm off but next to where the last pose had it, so the far-marker gate
kept it, and the right hand went 40-60 cm off); without the arm markers the database match,
the prior and the depth points place the arms. Tuning, three seeds (deg / mm / %), four
restarts -> five: treadmill 3.82 / 17.4 / 98.3 -> 3.82 / 17.3 / 98.3, crossing the
room 5.04 / 30.0 / 88.5 -> 4.95 / 28.9 / 88.8, turning 4.62 / 25.6 / 96.2 -> 4.57 / 24.8 /
96.3, back start 4.98 / 27.8 / 95.7 both; leaving out the lower arms only: 17.4 / 29.6 /
25.2 / 27.8 mm, less. Held out (no run has the case): the same to the digit but turning 3.95
-> 3.94 deg, crossing the room's mAP 94.998 -> 95.006%, perfect markers 3.10 / 12.4 -> 3.11 /
12.5. `edgemocap bench --no-reference --turn 90` alternated with four restarts (two pairs):
"solve" mean 1.98 / 2.25 -> 2.11 / 2.33 ms. A sixth, without the arm and the leg markers both
(one seed): crossing the room 29.3 -> 28.9 mm, the other scenes the same to the digit: not
worth a restart more.

Its gains are rare, large restarts (a run of frames tracked turned round or lost); most checks
change nothing. What it cannot fix: a restart starts from the same markers, so where the
markers themselves are wrong in more than the arms or the legs (a fast run seen from behind,
tuning 127_31: 8-9 cm for the tracked pose and the first restarts) nothing better is on
offer; and the 10 cm cap cannot tell a leg 20 cm off from one 70 cm off (tuning 02_02
crossing the room: the tracked pose 135-221 mm, restarts without the leg markers 62-110 mm,
scores alike).

The leg-swap probe (`leg_swap_every`). A pose can also be wrong in a way the threshold does
not see: held-out dance 05_02 (noise seed 0, 120 frames on a treadmill) starts with its left
lower leg nearly hidden, the forest gives 11 of the right lower leg's 16 sampled points to the
left, and the pose is initialised with its left lower leg on the right one; from then on the
limb sides (`edgemocap.limb_sides`) relabel the pixels to fit it, and it stays so for all 120
frames (83 mm) at a disagreement of 3 cm, under the threshold. A restart from the same markers
with the two lower legs exchanged scores 2 cm there (0.6 of the tracked pose's on 19 of 24
frames looked at), while on a walk tracked right it scores 1.3x worse. So every
`leg_swap_every` checked frames, whatever the disagreement, that restart is tried and kept on
the same gain; the idea came from that held-out failure, its period was chosen on the tuning
motions (14 x 120 frames, one noise seed, MPJPE mm; off / every 20 / 10 / 5 frames): on a
treadmill 18.35 / 18.35 / 18.24 / 17.72, turning at 90 deg/s 28.45 / 28.05 / 27.75 / 27.16,
starting back to the camera 24.54 / 24.54 / 24.50 / 24.43, crossing the room 31.33 and random
builds 30.47 in all four; in those runs only two motions changed at all (run 127_31 on a
treadmill 53.70 -> 44.76 at 5, 16_14 turning 23.73 -> 13.45), every other run the same to the
last digit: the swap is kept rarely, and only where it fits better. Starting back to the
camera and turning at 45 deg/s, off / 5: 30.77 -> 29.68. Held out, 05_02 seed 0: 83 -> 24 mm;
three seeds in docs/results.md. The probe's restart starts from the best database match alone
(`PoseEstimator.restart`'s init_candidates=1, against three for the check's restarts): the
tuning figures above (treadmill, turning, back start turning at 45 deg/s) the same to the last
digit, and the restart 4.09 -> 3.49 ms median (timed alternately on the bench walk's 51 probes).
Cost: one initialisation (KNN over the whole database, local model, solves, depth rounds) on
every 5th frame; with three starts, in
`edgemocap bench --no-reference` alternating with the code before it (two pairs, a fast
stretch of the box) "solve" 1.95 / 2.40 -> 3.13 / 3.56 ms mean (median 1.92 / 2.21 -> 2.05 /
2.62, p95 2.1 / 3.1 -> 7.3 / 8.5), total 8.33 / 9.88 -> 9.88 / 11.05 ms mean.
The probe's restart is first made without the depth rounds (`leg_swap_gate`): on the bench
walk 3.83 against 5.48 ms median (its 34 probes, the two timed in turn), and only one that
disagrees less than 1.25x the tracked pose is redone with them and judged on the gain. On the
bench walk none of its 17 probes passes. Gate 1.0 / 1.25 / none on the tuning motions: the
treadmill and the back start turning the same to the last digit, turning 27.21 / 27.16 /
27.16 mm (1.0 lost one probe's swap on 16_14: 13.45 -> 14.09); 05_02 held out 24 mm with it.
Held out, three seeds, gate 1.25 against none: treadmill 3.60 / 17.72 / 98.34 against 3.60 /
17.71 / 98.34 (one run of 21 moved, 135_04 seed 2: 27.58 -> 27.71 mm), back start turning
3.94 / 21.30 / 97.90 as before. `edgemocap bench --no-reference` alternating with the code
before (two pairs): "solve" 3.49 / 4.88 -> 2.66 / 4.11 ms mean.

Cost: a check renders the body model on the small image and compares (render.py's empty-room
path skips the room's ray cast): in `edgemocap bench` (bundled walk, no restart tried) solve
2.01 / 2.10 against 2.08 / 2.02 ms median for the code before it, alternating runs on a slow
stretch of the box (total 12.53 / 12.90 against 12.56 / 12.72 ms): within the noise. A restart
is four initialisations (KNN over the whole database, local model, three solves each; the costs
below were measured with three). Turning in place, restarts are tried on a quarter of the
frames: tuning 03_01 at 90 deg/s, two runs each, mean frame 18.9 / 18.6 -> 27.5 / 27.4 ms
(median 12.4 / 12.0 -> 13.7 / 14.7, 95th percentile 15.5 / 16.7 -> 36.5 / 38.5), 49_19 18.1 /
19.0 -> 23.4 / 22.5 ms (means include a first frame of 0.6-0.8 s); a 30 fps camera keeps up on
average, and `cooldown_frames` trades the accuracy above for less. All of it is counted in the
tracker's "solve" time.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from edgemocap._numba import jit
from edgemocap.body.model import BodyModel
from edgemocap.body.render import Camera, Renderer, Room
from edgemocap.errors import ConfigError
from edgemocap.frames import N_PARTS, PART_INDEX, Markers
from edgemocap.markerset import LEGS_EXCHANGED, LOWER_LEGS_EXCHANGED


def _both_sides(*parts: str) -> np.ndarray:
    """(15,) bool mask of the left and right `parts` (e.g. "upper_leg")."""
    mask = np.zeros(N_PARTS, dtype=bool)
    mask[[PART_INDEX[side + part] for side in ("l_", "r_") for part in parts]] = True
    return mask


# left out of the third restart: the forest's least reliable markers (module doc)
LEG_PARTS = _both_sides("upper_leg", "lower_leg")
# left out of the fifth: the arms, upper and lower (module doc)
ARM_PARTS = _both_sides("upper_arm", "lower_arm")


@dataclass(frozen=True)
class DepthCheckParams:
    """enabled: check every tracked frame; downscale: render every n-th pixel of the camera;
    clip_m: per-pixel depth difference cap (and the cost of a pixel only one silhouette has);
    threshold_m: a disagreement above this tries a restart; gain: a restarted pose replaces
    the tracked one when its disagreement is below gain times the tracked pose's;
    cooldown_frames: after a restart that did not replace the pose, try none for this many;
    leg_swap_every: every this many checked frames, whatever the disagreement, a restart with
    the lower-leg markers swapped (`lower_legs_swapped`) replaces the pose on the same gain
    (0: never); leg_swap_gate: that restart is first made without the depth rounds (1.65 ms
    cheaper) and redone with them only when it disagrees less than leg_swap_gate times the
    tracked pose's (0: always with them; module doc)."""

    enabled: bool = True
    downscale: int = 4
    clip_m: float = 0.10
    threshold_m: float = 0.04
    gain: float = 0.8
    cooldown_frames: int = 0
    leg_swap_every: int = 5
    leg_swap_gate: float = 1.25

    def __post_init__(self):
        if not 1 <= self.downscale <= 16:
            raise ConfigError("depth_check.downscale must be in 1..16")
        if not (self.clip_m > 0 and self.threshold_m > 0):
            raise ConfigError("depth_check.clip_m and threshold_m must be > 0")
        if not 0 < self.gain <= 1:
            raise ConfigError("depth_check.gain must be in (0, 1]")
        if self.cooldown_frames < 0:
            raise ConfigError("depth_check.cooldown_frames must be >= 0")
        if self.leg_swap_every < 0:
            raise ConfigError("depth_check.leg_swap_every must be >= 0")
        if self.leg_swap_gate < 0:
            raise ConfigError("depth_check.leg_swap_gate must be >= 0")


@jit
def _disagreement(depth, mask, model_depth, step, clip):
    total = 0.0
    n = 0
    for r in range(model_depth.shape[0]):
        for c in range(model_depth.shape[1]):
            z_model = model_depth[r, c]
            seen = mask[r * step, c * step]
            if z_model > 0.0 and seen:
                d = abs(depth[r * step, c * step] - z_model)
                total += d if d < clip else clip
                n += 1
            elif z_model > 0.0 or seen:
                total += clip
                n += 1
    return total / n if n > 0 else clip


def disagreement(depth: np.ndarray, mask: np.ndarray, model_depth: np.ndarray, step: int,
                 clip_m: float) -> float:
    """Mean clipped depth difference (metres) between the person's pixels (depth (H, W)
    float32 metres, mask (H, W) bool) and a rendered model depth (0 = no body) taken at every
    `step`-th pixel: model_depth[r, c] is pixel (r * step, c * step)."""
    if mask.shape != depth.shape:
        raise ValueError(f"mask {mask.shape} and depth {depth.shape} differ")
    h, w = model_depth.shape
    if (h - 1) * step >= depth.shape[0] or (w - 1) * step >= depth.shape[1]:
        raise ValueError(f"a {h}x{w} model image at step {step} reaches outside the "
                         f"{depth.shape[0]}x{depth.shape[1]} frame")
    return float(_disagreement(np.ascontiguousarray(depth, dtype=np.float32),
                               np.ascontiguousarray(mask, dtype=np.bool_),
                               np.ascontiguousarray(model_depth, dtype=np.float32),
                               int(step), float(clip_m)))


def restart_markers(markers: Markers) -> tuple[tuple[Markers, bool], ...]:
    """The restarts to try from a frame's markers, as (markers, swapped) for
    `PoseEstimator.restart`: as labelled, every left/right pair swapped, as labelled without
    the leg markers (`LEG_PARTS`), with the two legs exchanged (`LEGS_EXCHANGED`) and without
    the arm markers (`ARM_PARTS`; module doc)."""
    def without(parts):
        return Markers(markers.positions, markers.present & ~parts, markers.confidence)

    return ((markers, False), (markers, True), (without(LEG_PARTS), False),
            (markers.reordered(LEGS_EXCHANGED), False), (without(ARM_PARTS), False))


def lower_legs_swapped(markers: Markers) -> Markers:
    """The markers with the two lower-leg markers exchanged (the leg-swap probe, module doc)."""
    return markers.reordered(LOWER_LEGS_EXCHANGED)


class DepthCheck:
    """Scores poses of one skeleton against depth frames of one camera (`disagreement`)."""

    def __init__(self, skeleton, intrinsics, params: DepthCheckParams = DepthCheckParams(),
                 shape=None):
        """shape: the performer's build (`BodyShape`), as for `SurfaceMatcher`."""
        self.params = params
        self.intrinsics = intrinsics
        k = params.downscale
        # pixel (r, c) of the small camera is the ray of pixel (k r, k c) of the real one
        self._small = replace(intrinsics, width=(intrinsics.width + k - 1) // k,
                              height=(intrinsics.height + k - 1) // k, fx=intrinsics.fx / k,
                              fy=intrinsics.fy / k, cx=intrinsics.cx / k, cy=intrinsics.cy / k)
        self._body = BodyModel(skeleton, shape)
        self._renderer = Renderer(Camera(self._small, np.eye(4)), Room.empty())

    def score(self, pose: np.ndarray, depth: np.ndarray, mask: np.ndarray,
              world_from_camera: np.ndarray) -> float:
        """The disagreement (metres) of a world pose with the frame's person pixels."""
        self._renderer.set_camera(Camera(self._small, world_from_camera))
        model_depth, _ = self._renderer.render(self._body.primitives(pose))
        return disagreement(depth, mask, model_depth, self.params.downscale, self.params.clip_m)


def warmup() -> None:
    depth = np.ones((4, 4), np.float32)
    # the model image C-contiguous, as `DepthCheck.score` passes it (a slice would compile
    # another layout and leave this one to the first tracked frame)
    _disagreement(depth, depth > 0, np.ones((2, 2), np.float32), 2, 0.1)
