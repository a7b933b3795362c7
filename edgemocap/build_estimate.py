"""The performer's girth estimated while tracking, for a tracker that was given no build.

Calibration measures the build on a T-pose (`edgemocap.calibration.build`); a performer who
skipped it is tracked with the body model's default build, and on heavier performers the depth
term's surface and the markers then sit wrong (`markerset.default_marker_offsets`). While
tracking, the torso's front faces the camera often enough to measure it the way calibration
does: on frames whose tracked pose faces the camera (within `facing_deg`), every `every`-th
one, an elliptic cylinder is fitted to the torso's points (`fit_elliptic_cylinder`, its fast
solver: ~2.7 ms against scipy's ~6, half-widths the same within 0.01% on 240 tuning frames);
after `samples` fits the median half-width over the size of the tracker's skeleton gives the
girth, once per stream, and again for a person who comes back after `new_performer_after_s`
out of view (performers taking turns while the camera streams).

Measured on the tuning motions with random builds (treadmill, tracked with the default build,
the true skeleton; 14 runs): the estimate follows the rendered girth (correlation 0.88, mean
absolute error 0.086 with 12 fits on every third facing frame, 0.084 with every facing frame
of 120), reading 3% wide in the median (arms beside the torso): `TORSO_HALF_WIDTH_IN_MOTION`
is calibration's constant times 1.03. Two runs of the fourteen read 0.3 high (a kick, and a
run the tracker lost). With each run's estimate given from the first frame (girth only),
tuning MPJPE 30.47 -> 23.34 mm, against 21.76 with the calibrated build (girth, torso depth,
limb girth); estimated while tracking (decided after ~34 facing frames), two seeds 27.63 ->
24.28 mm (with scipy's fit; the fast solver's half-widths are the same within 0.01%); held out
(3 seeds) 27.0 -> 25.5 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap.body.model import REFERENCE_HEIGHT_M
from edgemocap.calibration.build import GIRTH_RANGE, TORSO_HALF_WIDTH_PER_SIZE
from edgemocap.errors import ConfigError

TORSO_HALF_WIDTH_IN_MOTION = 1.03 * TORSO_HALF_WIDTH_PER_SIZE  # m at girth 1, size 1


@dataclass(frozen=True)
class BuildEstimateParams:
    """enabled: estimate the girth when the tracker has no build (no calibrated actor, no
    `body_shape`). every / samples: fit the torso on every n-th facing frame, decide after
    this many fits. facing_deg: the tracked pose's heading within this of the direction to the
    camera. min_change: an estimate closer than this to the default build (1) keeps it.
    new_performer_after_s: a person who comes back after this long out of view (no person in
    the frames) may be another performer: the build is estimated again (0: only per stream)."""

    enabled: bool = True
    every: int = 3
    samples: int = 12
    facing_deg: float = 35.0
    # the estimate's own scatter (mean absolute error 0.086 on tuning): a smaller change is
    # not trusted. Tuning, MPJPE, renders of the default build (14 runs) / random builds (28,
    # two seeds): kept 17.72 / 27.63 mm; 0.04: 18.36 / 24.33; 0.08: 18.22 / 24.20; 0.12:
    # 17.72 / 24.28 (the first from the same runs: every estimate read within 0.11 of 1)
    min_change: float = 0.12
    min_points: int = 80  # torso points a fit needs (stride-4 grid: ~400 at 3 m)
    max_points: int = 200  # every n-th point beyond (the fit's time goes with the points)
    # performers taking turns in front of a camera that keeps streaming (a booth, a stage)
    new_performer_after_s: float = 2.0

    def __post_init__(self):
        if (int(self.every) < 1 or int(self.samples) < 1 or int(self.min_points) < 50
                or int(self.max_points) < int(self.min_points)):
            raise ConfigError("build_estimate: every and samples must be >= 1, "
                              "min_points >= 50, max_points >= min_points")
        if not (0.0 < self.facing_deg <= 90.0) or not (0.0 <= self.min_change < 1.0):
            raise ConfigError("build_estimate: facing_deg in (0, 90], min_change in [0, 1)")
        if not (self.new_performer_after_s >= 0.0):
            raise ConfigError("build_estimate: new_performer_after_s must be >= 0 seconds")


class GirthEstimator:
    """Collects torso fits over a stream and gives the girth once (`offer`)."""

    def __init__(self, skeleton, params: BuildEstimateParams = BuildEstimateParams()):
        self.params = params
        self.size = skeleton.height_estimate() / REFERENCE_HEIGHT_M
        self.reset()

    def reset(self) -> None:
        self.half_widths: list[float] = []
        self.facing_frames = 0
        self.girth: float | None = None  # the estimate, once made

    @property
    def done(self) -> bool:
        return self.girth is not None

    def offer(self, obs, frame, pose: np.ndarray, heading: float) -> float | None:
        """One tracked frame: its observation (`Tracker.last_observation`), the frame, the world
        pose and its heading (radians about +Y, 0 facing +Z, the camera's side). Returns the
        girth on the frame that decides it, else None."""
        if self.done or obs.parts is None:
            return None
        # the camera sits at the world's origin (`segmentation.world_from_camera`)
        to_camera = -np.asarray(pose[[0, 2]], dtype=np.float64)
        forward = np.array([np.sin(heading), np.cos(heading)])
        cos = forward @ to_camera / max(float(np.linalg.norm(to_camera)), 1e-9)
        if cos < np.cos(np.radians(self.params.facing_deg)):
            return None
        self.facing_frames += 1
        if (self.facing_frames - 1) % self.params.every:
            return None
        fit = torso_fit(obs, frame, self.params.min_points, self.params.max_points)
        if fit is None:
            return None
        self.half_widths.append(fit.half_width)
        if len(self.half_widths) < self.params.samples:
            return None
        girth = float(np.median(self.half_widths)) / (TORSO_HALF_WIDTH_IN_MOTION * self.size)
        self.girth = float(np.clip(girth, *GIRTH_RANGE))
        return self.girth


def torso_fit(obs, frame, min_points: int = 80, max_points: int = 200):
    """The elliptic cylinder through the torso's points of one observation (world frame, as
    calibration takes them: `capture.part_points`; every n-th of them beyond max_points), or
    None with too few."""
    from edgemocap.calibration.capture import part_points
    from edgemocap.calibration.cylinders import fit_elliptic_cylinder

    world = obs.segmentation.world_from_camera
    points = part_points(obs, frame, world)["torso"]
    if points.shape[0] < min_points:
        return None
    points = points[::max(1, -(-points.shape[0] // max_points))]
    return fit_elliptic_cylinder(points, points.mean(axis=0) - world[:3, 3], fast=True)


def warmup() -> None:
    """Import the fit's modules (scipy.optimize: ~0.3 s) and run it once on a synthetic torso,
    so the stream's first fits cost only their own time."""
    from edgemocap.calibration.cylinders import fit_elliptic_cylinder

    angle = np.linspace(-1.2, 1.2, 12)
    height = np.linspace(-0.3, 0.3, 10)
    a, h = np.meshgrid(angle, height)
    points = np.stack([0.15 * np.sin(a).ravel(), h.ravel(), 3.0 - 0.1 * np.cos(a).ravel()], 1)
    fit_elliptic_cylinder(points, np.array([0.0, 0.0, 1.0]), fast=True)
