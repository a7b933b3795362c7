"""Plain data passed between pipeline stages.

Conventions (see README "Outputs and conventions"):
- Camera frame: OpenCV, x right, y down, z forward, metres.
- World frame: right-handed, Y up, metres; the floor at y = 0 when a floor was found.
- Depth: metres along the optical axis (z, not ray length), float32, 0.0 = no measurement.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The 15 body parts; label k (1..15) in label images is BODY_PARTS[k - 1]. Left/right are the
# performer's. Order fixed by interfaces.md.
BODY_PARTS = (
    "head", "neck", "l_shoulder", "r_shoulder", "l_upper_arm", "r_upper_arm",
    "l_lower_arm", "r_lower_arm", "torso", "l_waist", "r_waist", "l_upper_leg",
    "r_upper_leg", "l_lower_leg", "r_lower_leg",
)
N_PARTS = len(BODY_PARTS)
PART_INDEX = {name: i for i, name in enumerate(BODY_PARTS)}

# Depth cameras by name (`render --camera`, `eval --camera`): width, height and focal length
# (px) of the depth image the tracker reads, the focal length from each sensor's published
# field of view (approximate: a real unit's calibration comes with its frames).
CAMERA_PRESETS = {
    "kinect": (640, 480, 525.0),  # Kinect v1 (57 deg wide); the forest's training camera
    "xtion": (640, 480, 570.0),  # Asus Xtion / PrimeSense Carmine (58 deg; OpenNI's 570)
    "oak-d": (640, 400, 441.0),  # OAK-D / Pro / S2 stereo depth at 640x400 (72 deg)
    "oak-d-lite": (640, 480, 432.0),  # OAK-D Lite stereo depth at 640x480 (73 deg)
}
# The sensor models synthetic renders take by name (`body.scene.render_scene`, `--noise`):
# Kinect-like, none, and an OAK's stereo depth (`SensorModel.stereo`) with DepthAI's subpixel
# disparity (1/8 px steps) or without it (whole pixels).
NOISE_MODELS = ("kinect", "none", "stereo", "stereo-integer")


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole camera without distortion. Pixel (u, v) of point (x, y, z): u = fx x/z + cx."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def kinect_default() -> CameraIntrinsics:
        return CameraIntrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)

    @staticmethod
    def preset(name: str) -> CameraIntrinsics:
        """A camera of `CAMERA_PRESETS`, the principal point at the image centre."""
        if name not in CAMERA_PRESETS:
            raise ValueError(f"unknown camera {name!r}; known: {', '.join(CAMERA_PRESETS)}")
        width, height, focal = CAMERA_PRESETS[name]
        return CameraIntrinsics(width, height, focal, focal, (width - 1) / 2, (height - 1) / 2)

    def project(self, points_camera) -> np.ndarray:
        """Pixel coordinates (N, 2) (u, v) of camera-frame points (N, 3), z > 0."""
        p = np.asarray(points_camera, float)
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx,
                         self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1)

    def back_project(self, rows, cols, z) -> np.ndarray:
        """Camera-frame points (N, 3) of pixels (rows, cols) at depths z (metres), the inverse
        of `project`. For host-side NumPy code; the kernels inline the same formula."""
        z = np.asarray(z, np.float64)
        return np.stack([(np.asarray(cols) - self.cx) * z / self.fx,
                         (np.asarray(rows) - self.cy) * z / self.fy, z], axis=1)

    def as_array(self) -> np.ndarray:
        """(fx, fy, cx, cy) as float64, the form kernels take."""
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)


@dataclass(frozen=True)
class DepthFrame:
    """One depth image from any source.

    depth: (height, width) float32 metres along the optical axis, 0.0 = missing.
    index: frame number from the source, counted from 0.
    timestamp_s: source time in seconds (monotonic within a stream).
    labels: optional (height, width) uint8 ground-truth part labels (synthetic recordings only).
    truth: optional dict with the truth.jsonl record of this frame (synthetic only).
    """

    depth: np.ndarray
    intrinsics: CameraIntrinsics
    index: int
    timestamp_s: float
    labels: np.ndarray | None = None
    truth: dict | None = None


@dataclass(frozen=True)
class Markers:
    """The 15 sparse 3D virtual markers of one frame, camera frame.

    positions: (15, 3) float64 metres; rows of missing parts are NaN.
    present: (15,) bool, False = part not seen this frame.
    confidence: (15,) float64 >= 0, the mode's weight (0 when missing).
    """

    positions: np.ndarray
    present: np.ndarray
    confidence: np.ndarray

    def reordered(self, order) -> Markers:
        """The markers with part i taken from part order[i] (e.g. `markerset.MIRRORED`: every
        left/right pair exchanged)."""
        return Markers(np.asarray(self.positions)[order], np.asarray(self.present)[order],
                       np.asarray(self.confidence)[order])


@dataclass(frozen=True)
class PoseResult:
    """The tracker's output for one input frame. Sinks turn it into JSONL, BVH, VMC, ...

    ok: False when no pose could be produced; pose/joints are then None.
    pose: (36,) float64, the pose vector of `edgemocap.skeleton.pose` (metres, radians).
    joints: {name: (3,) camera-frame metres} per interfaces.md (`root` and bone END points).
    angles_deg: {cmu bone name: [values in ASF dof order]} in degrees.
    world_from_camera: (4, 4) rigid transform, camera frame -> world frame (Y up).
    timings_ms: per-stage milliseconds: segment, forest, markers, knn, prior, solve, total.
    """

    frame: int
    t: float
    ok: bool
    pose: np.ndarray | None = None
    joints: dict | None = None
    angles_deg: dict | None = None
    markers: Markers | None = None
    world_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    timings_ms: dict = field(default_factory=dict)
    state: str = "ok"  # ok | lost | init | no_person
