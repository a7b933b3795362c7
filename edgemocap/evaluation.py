"""The paper's experiments (method.md, "results"): cross-validation and ablation on renders.

Cross-validation (Fig. 8): a held-out CMU motion drives the subject's body, is rendered with the
Kinect-like sensor model, tracked with that motion left out of the pose database, and compared
with the original. Ablation (Fig. 9): markers only (IK), markers + prior, all three terms.

Metrics per run: joint-angle error (degrees, mean over the 30 body DoFs and frames, and per
joint), MPJPE (mm, camera frame, no alignment), mAP@10cm (share of joints within 10 cm),
tracked share of frames, per-stage milliseconds.

Scenes: the motions' horizontal travel removed (`on_treadmill`, the default) or kept, and
optionally turned in place (`turning`: the forest's hard case, a performer's back).

Error split (`feed`): the same run with an image stage replaced by the truth, so a figure can be
put on the stages: "labels" feeds the rendered part labels (a perfect forest; segmentation and
mean-shift still run), "anchors" the solver's own marker points on the true pose (perfect
markers; what is left is the pose stages: KNN, prior, solve).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cache
from pathlib import Path

import numpy as np

from edgemocap.body.model import BodyShape
from edgemocap.body.render import Camera, Room, room_from_camera
from edgemocap.body.scene import MotionScene, prepare_motion, render_scene, tpose_pose
from edgemocap.frames import BODY_PARTS, CameraIntrinsics, DepthFrame, Markers
from edgemocap.heldout import BUILDS, FEEDS
from edgemocap.lookahead import lookahead_results
from edgemocap.markerset import anchor_points
from edgemocap.posedb import apply_heading, canonicalise
from edgemocap.skeleton.joints import JOINT_NAMES, transform_points
from edgemocap.skeleton.kinematics import PointKinematics
from edgemocap.skeleton.pose import BODY_ANGLES, POSE_DOFS
from edgemocap.tracker import STAGES, Tracker, TrackerOptions

ABLATIONS = {
    "markers only (IK)": dict(use_prior=False, use_smoothness=False),
    "markers + prior": dict(use_prior=True, use_smoothness=False),
    "all three terms": dict(use_prior=True, use_smoothness=True),
}

# each feed's words in the condition's name (in `heldout.FEEDS` order: one list of feeds)
FEED_SUFFIXES = dict(zip(FEEDS, ("", ", true labels", ", true markers"), strict=True))


class TruthFedTracker(Tracker):
    """The tracker with one image stage replaced by the truth (module doc, "error split").
    Diagnosis only: call `show` with the frame's truth before each `process`."""

    feed = "labels"
    _labels = _anchors_camera = None

    def show(self, labels: np.ndarray, anchors_camera: np.ndarray) -> None:
        """labels: (H, W) uint8 rendered part labels (0 = none, else BODY_PARTS index + 1);
        anchors_camera: (15, 3) the marker anchors on the true pose, camera frame."""
        self._labels, self._anchors_camera = labels, anchors_camera

    def _classify(self, frame, depth, seg, forest, stride, floor_plane):
        parts = super()._classify(frame, depth, seg, forest, stride, floor_plane)
        if self.feed == "labels":
            part = self._labels[parts.rows, parts.cols].astype(np.int64) - 1
            parts.probs[:] = 0.0  # the workspace's buffer: overwritten by the next frame anyway
            on_body = np.flatnonzero(part >= 0)
            parts.probs[on_body, part[on_body]] = 1.0
        return parts

    def _markers_from_parts(self, frame, depth, seg, *args, **kwargs):
        obs = super()._markers_from_parts(frame, depth, seg, *args, **kwargs)
        if self.feed != "anchors":
            return obs
        present = np.ones(len(BODY_PARTS), dtype=bool)
        confidence = np.ones(len(BODY_PARTS))
        cam = self._anchors_camera
        return replace(obs, markers_camera=Markers(cam, present, confidence),
                       markers_world=Markers(transform_points(seg.world_from_camera, cam),
                                             present, confidence))


def frame_camera(scene: MotionScene, min_depth: float = 2.0, max_depth: float = 4.2,
                 height: float = 1.0, intrinsics: CameraIntrinsics | None = None) -> Camera:
    """A camera that keeps the whole motion in view, the performer facing it as much as possible.

    Tries headings around the trajectory's centre with the nearest root at min_depth. A view is
    feasible when no root lies beyond max_depth (the sensor stops at 4.5 m) or outside the
    horizontal field of view (0.5 m margin for the arms); among feasible views the one the
    performer faces most wins, else the one overshooting least. A long walk is therefore seen
    at an angle rather than head-on.
    """
    intrinsics = intrinsics or CameraIntrinsics.kinect_default()
    half_fov = math.atan2(intrinsics.width / 2, intrinsics.fx)
    moving = scene.poses[~scene.tpose] if (~scene.tpose).any() else scene.poses
    xz = moving[:, [0, 2]]
    centre = 0.5 * (xz.min(axis=0) + xz.max(axis=0))
    from edgemocap.body.scene import heading_of

    step = max(1, len(scene) // 30)
    headings = np.array([heading_of(scene.skeleton, q) for q in scene.poses[::step]])
    face_dirs = np.stack([np.sin(headings), np.cos(headings)], axis=1)
    best, best_score = None, -np.inf
    for yaw in np.radians(np.arange(0, 360, 10)):
        back = np.array([math.sin(yaw), math.cos(yaw)])  # target -> camera
        right = np.array([math.cos(yaw), -math.sin(yaw)])
        rel = xz - centre
        along = rel @ -back
        distance = min_depth - along.min()
        depth = distance + along
        lateral = np.abs(rel @ right)
        overshoot = max(0.0, depth.max() - max_depth) + float(
            np.max(np.maximum(0.0, lateral + 0.5 - depth * math.tan(half_fov))))
        # feasible views (no overshoot) by facing; otherwise the least overshoot wins
        score = float(np.mean(face_dirs @ back)) if overshoot == 0 else -10.0 - overshoot
        if score > best_score:
            best, best_score = (math.degrees(yaw), distance), score
    yaw_deg, distance = best
    return Camera.looking_at(distance, height, yaw_deg, 0.0, target=(centre[0], 0.0, centre[1]),
                             intrinsics=intrinsics)


def room_around(scene: MotionScene, clearance_m: float = 1.0) -> Room:
    """The default room (`Room()`), its back and side walls moved out where the motion comes
    nearer to them than `clearance_m` from the root (the body and its reach): a walk framed
    by `frame_camera` may end 4.2 m away, where the default back wall stands, and a performer
    walking into a wall is a scene no camera sees (it merged with the wall and was lost)."""
    room = Room()
    axes, origin = room_from_camera(scene.camera)
    roots = transform_points(scene.camera.camera_from_world, scene.poses[:, :3]) @ axes.T + origin
    back = max(room.back_wall, float(roots[:, 2].max()) + clearance_m)
    side = max(room.side_walls, float(np.abs(roots[:, 0]).max()) + clearance_m)
    return replace(room, back_wall=back, side_walls=side)


def on_treadmill(scene: MotionScene, window_s: float = 1.0) -> MotionScene:
    """The motion with its horizontal travel removed, as on a treadmill: the root's x/z minus
    their moving average over `window_s` (sway and steps stay, the distance covered goes), so
    a static camera keeps a walk or run within the sensor's 4.5 m range and field of view."""
    poses = scene.poses.copy()
    n = len(poses)
    half = max(1, int(round(window_s * scene.fps / 2)))
    for axis in (0, 2):
        path = poses[:, axis]
        padded = np.concatenate([np.full(half, path[0]), path, np.full(half, path[-1])])
        kernel = np.ones(2 * half + 1) / (2 * half + 1)
        poses[:, axis] = path - np.convolve(padded, kernel, mode="valid")[:n] + path[0]
    return replace(scene, poses=poses)


def turning(scene: MotionScene, deg_per_s: float, start_deg: float = 0.0) -> MotionScene:
    """The motion turned in place about the vertical through its root, its heading growing by
    `deg_per_s` from `start_deg` at the first frame on (the camera is not moved: frame it
    before), so the performer shows the camera their side, then their back, then their front
    again; start_deg 180 starts with their back to the camera."""
    canonical, heading, root_xz = canonicalise(scene.poses)
    t = np.arange(len(scene.poses)) / scene.fps
    turn = math.radians(start_deg) + math.radians(deg_per_s) * t
    return replace(scene, poses=apply_heading(canonical, heading + turn, root_xz))


@dataclass
class RunResult:
    motion: str
    condition: str
    frames: int
    tracked: int
    angle_err_deg: np.ndarray  # (F, 30) abs error per body DoF, NaN when not tracked
    joint_err_m: np.ndarray  # (F, 23) 3D error, NaN when not tracked
    timings_ms: dict  # stage -> list of ms
    in_view: np.ndarray | None = None  # (F,) the true body wholly in the image (`wholly_in_view`)
    states: list | None = None  # (F,) the tracker's state per frame (`PoseResult.state`)

    def summary(self) -> dict:
        ok = np.isfinite(self.joint_err_m[:, 0])
        per_joint = self.per_joint_angle_error()
        hits = np.nan_to_num(self.joint_err_m, nan=1.0) < 0.10  # untracked frames count as misses
        in_view = (np.ones(len(hits), bool) if self.in_view is None
                   else np.asarray(self.in_view, bool))
        return {
            "motion": self.motion, "condition": self.condition, "frames": self.frames,
            "tracked_pct": 100.0 * self.tracked / max(1, self.frames),
            "angle_err_deg": float(np.nanmean(self.angle_err_deg)) if ok.any() else float("nan"),
            "worst_joint": max(per_joint, key=per_joint.get) if per_joint else "",
            "worst_joint_deg": max(per_joint.values()) if per_joint else float("nan"),
            "mpjpe_mm": 1000 * float(np.nanmean(self.joint_err_m)) if ok.any() else float("nan"),
            "map10_pct": 100.0 * float(np.mean(hits)),
            # the frames where no joint of the performer is outside the image, misses included
            "in_view_pct": 100.0 * float(np.mean(in_view)) if len(in_view) else float("nan"),
            "map10_in_view_pct": 100.0 * float(np.mean(hits[in_view])) if in_view.any()
            else float("nan"),
            "total_ms": float(np.median(self.timings_ms["total"])) if self.timings_ms["total"]
            else float("nan"),
            "joint_mpjpe_mm": self.per_joint_mpjpe_mm(),
            "dof_angle_err_deg": self.per_dof_angle_error(),
        }

    def per_dof_angle_error(self) -> dict:
        """Mean degrees per body DoF ("bone.rx", ...; tracked frames)."""
        if not np.isfinite(self.angle_err_deg).any():
            return {}
        means = np.nanmean(self.angle_err_deg, axis=0)
        return {f"{bone}.{dof}": round(float(m), 3)
                for (bone, dof), m in zip(POSE_DOFS[BODY_ANGLES], means)}

    def frame_records(self) -> list[dict]:
        """One dict per frame (`edgemocap eval --per-frame`): state, whole performer in view,
        MPJPE and the worst joint (mm), mean angle error (deg); errors None when not tracked."""
        out = []
        for i in range(len(self.joint_err_m)):
            err = self.joint_err_m[i]
            tracked = bool(np.isfinite(err).all())
            worst = int(np.argmax(err)) if tracked else None
            out.append({
                "motion": self.motion, "condition": self.condition, "frame": i,
                "state": self.states[i] if self.states is not None else None,
                "in_view": bool(self.in_view[i]) if self.in_view is not None else None,
                "mpjpe_mm": round(1000 * float(err.mean()), 1) if tracked else None,
                "worst_joint": JOINT_NAMES[worst] if tracked else None,
                "worst_joint_mm": round(1000 * float(err[worst]), 1) if tracked else None,
                "angle_err_deg": round(float(np.mean(self.angle_err_deg[i])), 2)
                if tracked else None})
        return out

    def per_joint_mpjpe_mm(self) -> dict:
        """Mean 3D error per joint (mm, tracked frames)."""
        if not np.isfinite(self.joint_err_m).any():
            return {}
        return {n: round(1000 * float(np.nanmean(self.joint_err_m[:, j])), 1)
                for j, n in enumerate(JOINT_NAMES)}

    def per_joint_angle_error(self) -> dict:
        """Mean degrees per bone (averaged over its DoFs and the tracked frames)."""
        bones: dict[str, list[int]] = {}
        for j, (bone, _) in enumerate(POSE_DOFS[BODY_ANGLES]):
            bones.setdefault(bone, []).append(j)
        if not np.isfinite(self.angle_err_deg).any():
            return {}
        return {b: float(np.nanmean(self.angle_err_deg[:, idx])) for b, idx in bones.items()}


def wholly_in_view(joints: dict, intrinsics: CameraIntrinsics) -> bool:
    """Do all the true joints (camera frame) lie in front of the camera and project inside the
    image? Frames where part of the performer is outside (walking in at the edge) are scored
    with the rest, and also apart (`RunResult.summary`'s map10_in_view_pct)."""
    xyz = np.array([joints[n] for n in JOINT_NAMES], dtype=np.float64)
    if not np.all(xyz[:, 2] > 0):
        return False
    u, v = intrinsics.project(xyz).T
    return bool(np.all((u >= 0) & (u <= intrinsics.width - 1) & (v >= 0)
                       & (v <= intrinsics.height - 1)))


def wrap_deg(delta: np.ndarray) -> np.ndarray:
    return (delta + 180.0) % 360.0 - 180.0


def tpose_facing_the_camera(scene: MotionScene) -> MotionScene:
    """The scene with its T-pose frames turned to face the camera, as a performer is asked to.
    The camera is placed for the motion: for the tuning kick 135_07 it stands 54 deg off the
    performer's start heading, and a T-pose held that way is refused by calibration (arms not
    spread) or, its back hand at the back wall, not segmented."""
    back = scene.camera.world_from_camera[:3, 3] - scene.poses[0, :3]  # performer -> camera
    facing = tpose_pose(scene.skeleton, math.atan2(back[0], back[2]))
    poses = scene.poses.copy()
    for i in np.flatnonzero(scene.tpose):
        poses[i, 3:] = facing[3:]  # same place and height, turned
    return replace(scene, poses=poses)


@cache
def _calibration_tracker() -> Tracker:
    """The tracker `edgemocap calibrate` uses (standard skeleton, bundled models), loaded once
    per process: `--build calibrated` calibrates every run's performer."""
    tracker = Tracker.load()
    tracker.warmup()
    return tracker


def calibrated_build(amc: Path, asf: Path, shape, noise: str = "kinect",
                     intrinsics: CameraIntrinsics | None = None, tracker: Tracker | None = None):
    """The build `edgemocap calibrate` finds for this performer (`shape` on the motion's
    skeleton): 12 T-pose frames rendered facing the camera 3 m away, calibrated, the body
    model's build from the radii (`calibration.build`); None when calibration fails."""
    from edgemocap.calibration.capture import CalibrationError, calibrate

    scene = prepare_motion(amc, asf, distance=3.0, fps=30.0, tpose_frames=12, max_frames=12,
                           shape=shape)
    scene = replace(scene, camera=frame_camera(scene, min_depth=2.6, intrinsics=intrinsics))
    scene = tpose_facing_the_camera(scene)
    intr = scene.camera.intrinsics
    frames = [DepthFrame(depth, intr, i, t)
              for i, (depth, _labels, _truth, t) in enumerate(render_scene(scene, noise, seed=11))]
    tracker = tracker or _calibration_tracker()
    tracker.reset()  # a new performer's stream
    try:
        fit = calibrate(frames, tracker, log=lambda _msg: None)
    except CalibrationError:
        return None
    return fit.actor.body_shape(fit.skeleton)


def run_motion(amc: Path, asf: Path, condition: str = "all three terms",
               tracker: Tracker | None = None, max_frames: int | None = 150, seed: int = 0,
               noise: str = "kinect", motion_name: str | None = None,
               skeleton_mode: str = "true", shape=None, progress=None,
               treadmill: bool = True, feed: str = "forest",
               turn_deg_per_s: float = 0.0, start_heading_deg: float = 0.0,
               intrinsics: CameraIntrinsics | None = None, depth_term: bool = True,
               build: str = "default", markers_weight: float | None = None,
               prior_weight: float | None = None, smoothness_weight: float | None = None,
               depth_weight: float | None = None, lookahead: int = 1) -> RunResult:
    """Render one motion and track it. skeleton_mode: "true" (the subject's own skeleton) or
    "standard" (uncalibrated). The motion is left out of the database (leave-one-out).
    treadmill: remove the horizontal travel (`on_treadmill`) so the camera keeps it in view.
    feed: "forest" (the product), or "labels" / "anchors" (`TruthFedTracker`; a new tracker).
    turn_deg_per_s: turn the performer in place at this rate (`turning`), the camera framed
    on the motion before the turn; start_heading_deg: the performer turned by this much at
    the first frame (180: back to the camera), with or without a turn. intrinsics: the depth
    camera's (default `CameraIntrinsics.kinect_default()`; `CameraIntrinsics.preset` names others).
    shape: the rendered performer's build (`BodyShape`; default: the body model's own, the
    one the tracker's depth term and depth check assume). depth_term: False tracks without
    the depth term (`edgemocap.depth_term`; the condition is then named so). build: the build
    the tracker's body model assumes (a new tracker): "default" its own, estimated while
    tracking as the product does (`edgemocap.build_estimate`), "fixed" its own kept (no
    estimate), "calibrated" what
    calibration finds on a T-pose of the performer (`calibrated_build`), "true" the rendered
    one. markers_weight / prior_weight / smoothness_weight / depth_weight: the weights of the
    solver's terms (`TrackerOptions`, `DepthTermParams.weight`; None: the shipped ones; a new
    tracker, the condition named so). lookahead: 1 scores the poses as the product writes
    them, each averaged with its neighbours a frame late (`edgemocap.lookahead`); 0 as tracked
    (the condition named so)."""
    if feed not in FEEDS:
        raise ValueError(f"feed must be one of {', '.join(FEEDS)}, got {feed!r}")
    if build not in BUILDS:
        raise ValueError(f"build must be one of {', '.join(BUILDS)}, got {build!r}")
    motion_name = motion_name or f"{Path(amc).parent.name}/{Path(amc).name}"
    scene = prepare_motion(amc, asf, fps=30.0, shape=shape, max_frames=max_frames)
    if treadmill:
        scene = on_treadmill(scene)
    scene = replace(scene, camera=frame_camera(scene, min_depth=2.6, intrinsics=intrinsics))
    if turn_deg_per_s or start_heading_deg:
        scene = turning(scene, turn_deg_per_s, start_heading_deg)
    body_shape = None
    if build == "calibrated":
        body_shape = calibrated_build(amc, asf, shape, noise, intrinsics)
    elif build == "true":
        body_shape = replace(shape or BodyShape(), height_scale=1.0)
    weights = {name: value for name, value in (("markers_weight", markers_weight),
                                                ("prior_weight", prior_weight),
                                                ("smoothness_weight", smoothness_weight),
                                                ("depth_weight", depth_weight))
               if value is not None}
    if tracker is None or feed != "forest" or build != "default" or weights:
        # the true labels as they are: the limb-side and limb-segment steps could only move
        # them off the truth
        options = TrackerOptions(exclude_motions=(f"cmu/{motion_name}",),
                                 limb_sides=feed == "forest", limb_segments=feed == "forest",
                                 **ABLATIONS[condition],
                                 **{k: v for k, v in weights.items() if k != "depth_weight"})
        options = replace(options, depth_term=replace(
            options.depth_term, enabled=depth_term,
            weight=weights.get("depth_weight", options.depth_term.weight)))
        if build == "fixed":
            options = options.with_build_kept()
        skeleton = scene.skeleton if skeleton_mode == "true" else None
        tracker = (Tracker if feed == "forest" else TruthFedTracker).load(
            options=options, skeleton=skeleton, body_shape=body_shape)
        tracker.feed = feed
        tracker.warmup()
    tracker.reset()
    if feed != "forest":  # the truth fed: its own anchor points (marker offsets) on the true body
        true_anchors = PointKinematics(scene.skeleton,
                                       anchor_points(scene.skeleton, tracker.marker_offsets))
    camera_from_world = scene.camera.camera_from_world
    intrinsics = scene.camera.intrinsics
    angle_err, joint_err, in_view, states = [], [], [], []
    timings = {k: [] for k in (*STAGES, "total")}
    tracked = 0
    truths = []  # by frame index: a result comes out a frame late through the look-ahead

    def results_as_tracked():
        for index, (depth, labels, truth, t) in enumerate(render_scene(
                scene, noise, room_around(scene), seed=seed)):
            truths.append(truth)
            if feed != "forest":
                anchors = true_anchors.positions(np.asarray(truth["pose"]))
                tracker.show(labels, transform_points(camera_from_world, anchors))
            yield tracker.process(DepthFrame(depth, intrinsics, index, t))

    for index, result in enumerate(lookahead_results(tracker, results_as_tracked(), lookahead)):
        truth = truths[result.frame]
        in_view.append(wholly_in_view(truth["joints"], intrinsics))
        states.append(result.state)
        for k in timings:
            timings[k].append(result.timings_ms.get(k, 0.0))
        if not result.ok:
            angle_err.append(np.full(30, np.nan))
            joint_err.append(np.full(len(JOINT_NAMES), np.nan))
            continue
        tracked += 1
        true_pose = np.asarray(truth["pose"])
        angle_err.append(np.abs(wrap_deg(np.degrees(result.pose[BODY_ANGLES]
                                                    - true_pose[BODY_ANGLES]))))
        joint_err.append(np.array([np.linalg.norm(np.subtract(result.joints[n],
                                                              truth["joints"][n]))
                                   for n in JOINT_NAMES]))
        if progress:
            progress(index, len(scene))
    suffix = FEED_SUFFIXES[feed] + ("" if depth_term else ", no depth term")
    suffix += "" if lookahead else ", no look-ahead"
    suffix += "" if build == "default" else f", {build} build"
    suffix += "".join(f", {name.replace('_', ' ')} {value:g}" for name, value in weights.items())
    if build == "calibrated" and body_shape is None:
        motion_name += " (calibration failed: default build)"
    return RunResult(motion_name, condition + suffix, len(scene), tracked,
                     np.array(angle_err), np.array(joint_err), timings, np.array(in_view, bool),
                     states)


def mean_rows(rows: list[dict]) -> list[dict]:
    """One row per condition (in order of first appearance): the runs' means of tracked %,
    angle error, MPJPE, mAP, ms/frame and the in-view share and mAP (errors over the runs that
    tracked a frame: mAP counts the others as misses); frames summed; `runs` counts them."""
    out = []
    for condition in dict.fromkeys(r["condition"] for r in rows):
        mine = [r for r in rows if r["condition"] == condition]
        mean = {}
        for k in ("tracked_pct", "angle_err_deg", "mpjpe_mm", "map10_pct", "total_ms",
                  "in_view_pct", "map10_in_view_pct"):
            values = np.array([r.get(k, np.nan) for r in mine], dtype=float)
            mean[k] = float(np.mean(values[np.isfinite(values)])) if np.isfinite(values).any() \
                else float("nan")
        out.append({"motion": f"mean of {len(mine)}", "condition": condition, "runs": len(mine),
                    "frames": sum(r["frames"] for r in mine), **mean})
    return out


def markdown_table(rows: list[dict]) -> str:
    """The runs, then each condition's mean over them (`mean_rows`); where some frames showed
    only part of the performer (`wholly_in_view`), a line per condition under the table gives
    the mAP over the other frames too."""
    head = ("| motion | condition | frames | tracked % | angle err (deg) | worst joint (deg) "
            "| MPJPE (mm) | mAP@10cm % | ms/frame |")
    lines = [head, "|" + "---|" * 9]
    means = mean_rows(rows)
    for r in rows:
        lines.append(f"| {r['motion']} | {r['condition']} | {r['frames']} | "
                     f"{r['tracked_pct']:.0f} | {r['angle_err_deg']:.2f} | "
                     f"{r['worst_joint']} {r['worst_joint_deg']:.1f} | {r['mpjpe_mm']:.0f} | "
                     f"{r['map10_pct']:.1f} | {r['total_ms']:.1f} |")
    for m in means:
        lines.append(f"| **{m['motion']}** | {m['condition']} | {m['frames']} | "
                     f"{m['tracked_pct']:.0f} | **{m['angle_err_deg']:.2f}** | | "
                     f"**{m['mpjpe_mm']:.1f}** | **{m['map10_pct']:.1f}** | "
                     f"{m['total_ms']:.1f} |")
    for m in means:
        if m["in_view_pct"] < 100.0:
            lines.append(f"\n{m['condition']}: the performer wholly in the image on "
                         f"{m['in_view_pct']:.1f}% of the frames (runs' mean); mAP@10cm over "
                         f"those frames {m['map10_in_view_pct']:.1f}%, over all frames "
                         f"{m['map10_pct']:.1f}% (the table's)")
    return "\n".join(lines)


def save_plots(results: list[RunResult], out_dir: Path) -> list[Path]:
    """Per-joint angle error (bars) and error over time (lines) as PNG, if matplotlib exists."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    full = [r for r in results if r.condition == "all three terms"] or results
    fig, ax = plt.subplots(figsize=(10, 4))
    width = 0.8 / max(1, len(full))
    for i, r in enumerate(full):
        per = r.per_joint_angle_error()
        ax.bar(np.arange(len(per)) + i * width, list(per.values()), width, label=r.motion)
        ax.set_xticks(np.arange(len(per)) + 0.4 - width / 2, list(per), rotation=60,
                      fontsize=7)
    ax.axhline(2.5, color="k", ls="--", lw=0.8, label="paper: 2.5 deg")
    ax.set_ylabel("mean angle error (deg)")
    ax.legend(fontsize=7)
    paths.append(_save(plt, fig, out_dir / "per_joint_angle_error.png"))
    fig, ax = plt.subplots(figsize=(10, 4))
    for r in results:
        # untracked frames (all NaN) leave a gap in the line, without nanmean's warning
        seen = np.isfinite(r.angle_err_deg).sum(axis=1)
        per_frame = np.where(seen > 0, np.nansum(r.angle_err_deg, axis=1) / np.maximum(seen, 1),
                             np.nan)
        ax.plot(per_frame, lw=0.9, label=f"{r.motion} / {r.condition}")
    ax.set_xlabel("frame")
    ax.set_ylabel("mean angle error (deg)")
    ax.legend(fontsize=6)
    paths.append(_save(plt, fig, out_dir / "angle_error_over_time.png"))
    return paths


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
