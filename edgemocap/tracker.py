"""The tracker: one depth frame in, one pose out. Wires the stages; does no I/O.

    segment_person -> classify_pixels (forest) -> [smooth_probabilities, assign_limb_sides,
    assign_limb_segments]
    -> find_markers (mean-shift) -> camera-to-world
    -> PoseEstimator (KNN + local PCA prior + LM) -> [depth check: the pose rendered against
    the depth image, restarted when it disagrees] -> PoseResult (joints in the camera frame)

Owns the per-stream state (previous segmentation, markers, pose history, buffers), so use one
Tracker per camera stream. `process` is `track_labelled(label_pixels(frame))`: the first half
(segmentation, forest) keeps its own state apart from the second's, so the two may run on
two threads one frame apart (`edgemocap.pipeline`), each half from one thread. Models are
loaded once by `Tracker.load`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from edgemocap.build_estimate import BuildEstimateParams, GirthEstimator
from edgemocap.contacts import low_points
from edgemocap.depth_check import DepthCheckParams, lower_legs_swapped, restart_markers
from edgemocap.depth_term import DepthPoints, DepthTermParams, person_points
from edgemocap.errors import BadFileError, TrackingError
from edgemocap.frames import DepthFrame, Markers, PoseResult
from edgemocap.skeleton.joints import camera_joints, joint_indices, transform_points
from edgemocap.skeleton.kinematics import KinematicModel
from edgemocap.skeleton.pose import angle_layout, angles_by_bone
from edgemocap.skeleton.skeleton import Skeleton
from edgemocap.solver import LAMBDA_MARKERS, LAMBDA_PRIOR, LAMBDA_SMOOTH

if TYPE_CHECKING:  # the stages are imported where used
    from edgemocap.forest.kernel import PartProbabilities

STAGES = ("segment", "forest", "markers", "knn", "prior", "solve")
# a person mask reaching within this many pixels of the image's left or right edge is partly
# out of view (`Tracker.frames_in_view`)
EDGE_MARGIN_PX = 3


def default_forest_path() -> Path:
    return Path(str(resources.files("edgemocap") / "data" / "forest.npz"))


def default_tpose_forest_path() -> Path:
    """The T-pose forest calibration labels its frames with (`edgemocap train-forest --tpose`)."""
    return Path(str(resources.files("edgemocap") / "data" / "forest_tpose.npz"))


@dataclass(frozen=True)
class TrackerOptions:
    """stride: forest pixel grid (4 = every 4th row and column; coarser on a camera of a much
    longer focal length, `Tracker.stream_stride`). With the 3-tree forest, 3
    took half the forest time of 2 at the same marker accuracy (tools/bench_stage1.py,
    tools/eval_forest.py); the 4-tree forest at 4 costs 0.7-0.8x the forest time of the
    3-tree one at 3 and tracks as well (held-out eval: 6.79 vs 6.87 deg, 46.0 vs 46.1 mm; at
    stride 3 it gives 6.54 deg, 45.1 mm for 1.25x the forest time). exclude_motions: database
    motions to leave out (evaluation: leave-one-out). use_prior / use_smoothness: the ablation
    switches of the method's energy; markers_weight / prior_weight / smoothness_weight: its
    weights (`solver.LAMBDA_MARKERS`, `LAMBDA_PRIOR`, `LAMBDA_SMOOTH`, where each was chosen;
    the depth term's is `depth_term.weight`). min_person_pixels: smaller masks are "no
    person".
    smooth_labels: average each pixel's part probabilities with its grid neighbours at the same
    depth before mean-shift (`smooth_probabilities`). limb_sides: while tracking, give leg pixels
    (and every left/right part's, when the performer is turned away from the camera)
    to the side the previous pose puts them on (`edgemocap.limb_sides`). limb_segments: then
    give a leg or arm pixel clearly nearer one of the previous pose's two segments of that
    limb (upper, lower) to that segment's part (`edgemocap.limb_segments`). depth_check: check
    each tracked pose against the depth image (`edgemocap.depth_check`). depth_term: fit the
    person's depth points to the body surface in the solve (`edgemocap.depth_term`).
    build_estimate: a tracker given no build estimates the performer's girth from the first
    second or so of frames facing the camera and takes it (`edgemocap.build_estimate`)."""

    stride: int = 4
    exclude_motions: tuple[str, ...] = ()
    use_prior: bool = True
    use_smoothness: bool = True
    markers_weight: float = LAMBDA_MARKERS
    prior_weight: float = LAMBDA_PRIOR
    smoothness_weight: float = LAMBDA_SMOOTH
    min_person_pixels: int = 1500
    smooth_labels: bool = True
    limb_sides: bool = True
    limb_segments: bool = True
    # every tracked pose rendered and compared with the depth image; restarted when it
    # disagrees and a restart agrees better (`edgemocap.depth_check`)
    depth_check: DepthCheckParams = DepthCheckParams()
    # the person's depth points fitted to the body surface after the markers (`depth_term`)
    depth_term: DepthTermParams = DepthTermParams()
    # without a build (calibration's or given), the girth measured while tracking
    build_estimate: BuildEstimateParams = BuildEstimateParams()

    def with_build_kept(self) -> TrackerOptions:
        """These options with no build estimated while tracking: the body model keeps the
        build it is given, or its default (tools measuring the default build's tracking)."""
        return replace(self, build_estimate=replace(self.build_estimate, enabled=False))


@dataclass(frozen=True)
class Observation:
    """What the image stages saw in one frame (see `Tracker.observe`).

    depth: the cleaned depth (float32 metres, 0 = missing). parts: forest output or None.
    markers_camera / markers_world: the 15 markers in the camera / world frame, or None when
    no person was found.
    """

    depth: np.ndarray
    segmentation: object
    parts: object
    markers_camera: Markers | None
    markers_world: Markers | None


@dataclass(frozen=True)
class LabelledFrame:
    """A frame after `Tracker.label_pixels`: the cleaned depth, its segmentation, the forest's
    (smoothed) part probabilities (None: no person), the frames in view counted up to it, the
    stage timings so far and the ms they took in all."""

    frame: DepthFrame
    depth: np.ndarray
    segmentation: object
    parts: PartProbabilities | None
    frames_in_view: int
    timings: dict
    ms: float


def invert_rigid(transform: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    r = transform[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ transform[:3, 3]
    return out


class Tracker:
    """Depth frames in, `PoseResult`s out, with per-stage timings."""

    def __init__(self, skeleton: Skeleton, forest, database, marker_offsets=None,
                 options: TrackerOptions = TrackerOptions(), actor=None, body_shape=None):
        """body_shape: the performer's build for the depth term and the depth check
        (`BodyShape`; default: from the actor's calibration if it has one, else the body
        model's own)."""
        from edgemocap.pose_estimator import EstimatorParams, PoseEstimator

        self.skeleton = skeleton
        self._kinematics = KinematicModel.of(skeleton)  # for the output joints, per frame
        self._joint_bones = joint_indices(skeleton)
        self._angle_layout = angle_layout(skeleton)  # for the output angles, per frame
        self.forest = forest
        self.options = options
        self.actor = actor
        self.marker_offsets = marker_offsets
        poses = database.poses
        if options.exclude_motions:
            names = np.asarray(database.motions)
            keep = ~np.isin(names[database.motion_id], np.asarray(options.exclude_motions))
            poses = poses[keep]
        self.n_database_poses = int(poses.shape[0])
        params = EstimatorParams(depth_term=options.depth_term)
        solver = replace(params.solver, use_prior=options.use_prior,
                         use_smooth=options.use_smoothness,
                         lambda_markers=options.markers_weight,
                         lambda_prior=options.prior_weight,
                         lambda_smooth=options.smoothness_weight)
        if body_shape is None and actor is not None:
            body_shape = actor.body_shape(skeleton)
        self.body_shape = body_shape
        self.estimator = PoseEstimator(skeleton, poses, marker_offsets,
                                       replace(params, solver=solver), body_shape)
        self._workspace = None
        self._tpose_forest = None
        self._depth_check = None  # built for the first frame's camera (`_check_against_depth`)
        self.depth_restarts = 0  # poses the depth check replaced, since the tracker was built
        # no build known: the girth is estimated while tracking, per stream (`build_estimate`)
        self._given_build = (marker_offsets, body_shape)
        self._girth_estimator = (GirthEstimator(skeleton, options.build_estimate)
                                 if options.build_estimate.enabled and body_shape is None
                                 else None)
        self.log = None  # told when the build is estimated (`Tracker.load`'s log)
        self.reset()

    @property
    def tpose_forest(self):
        """The bundled T-pose forest (loaded on first use), or None when it is not installed."""
        if self._tpose_forest is None:
            from edgemocap.forest.model import load_forest

            path = default_tpose_forest_path()
            self._tpose_forest = load_forest(path) if path.exists() else False
        return self._tpose_forest or None

    @classmethod
    def load(cls, actor_path=None, forest_path=None, database_path=None,
             options: TrackerOptions = TrackerOptions(), skeleton: Skeleton | None = None,
             log=None, body_shape=None) -> Tracker:
        """Build a tracker from model files (defaults: the bundled forest and database).

        actor_path: an actor.json from `edgemocap calibrate`; without it the standard skeleton
        is used (and `log`, if given, is told so). skeleton: use this skeleton instead (tests).
        body_shape: the performer's build (default: from the actor file, see `__init__`);
        without an actor file it also picks the marker offsets for that girth
        (`markerset.default_marker_offsets`).
        """
        from edgemocap.forest.model import load_forest
        from edgemocap.posedb import load_pose_database
        from edgemocap.skeleton.standard import standard_skeleton

        forest_path = Path(forest_path) if forest_path else default_forest_path()
        if not forest_path.exists():
            raise TrackingError(f"{forest_path}: forest file not found "
                                "(retrain with `edgemocap train-forest`)")
        forest = load_forest(forest_path)
        database = load_pose_database(database_path)
        from edgemocap.markerset import default_marker_offsets

        actor = None
        # the typical offsets for the build when one is given (calibration stores its own)
        offsets = default_marker_offsets(girth=None if body_shape is None else body_shape.girth)
        if actor_path:
            from edgemocap.calibration.fit import load_actor

            actor = load_actor(actor_path)
            skeleton = actor.skeleton(standard_skeleton())
            offsets = actor.marker_offsets
        elif skeleton is None:
            skeleton = standard_skeleton()
            if log:
                log("no actor file: tracking with the standard skeleton "
                    f"({skeleton_height(skeleton):.2f} m); run `edgemocap calibrate` for a "
                    "performer's own bone lengths")
        tracker = cls(skeleton, forest, database, offsets, options, actor, body_shape)
        tracker.log = log
        if actor is not None and log:
            build = tracker.body_shape
            log(f"actor {actor_path}: {actor.height_m:.2f} m, "
                + ("the body model's default build" if build is None else
                   f"build girth {build.girth:.2f}, torso depth {build.torso_depth:.2f}, "
                   f"limbs {build.limb_girth:.2f}"))
        return tracker

    def reset(self) -> None:
        """Forget the stream: the next frame initialises from the database."""
        self._segmentation = None
        self._markers: Markers | None = None
        self._last_floor = None  # the stream's last floor plane (see _parts_and_markers)
        # frames in a row with the person clear of the image's left and right edges (the
        # estimator's far-marker gate waits for some: `EstimatorParams.marker_gate_in_view`)
        self._frames_in_view = 0
        self._restart_cooldown = 0  # frames before the depth check may try restarts again
        # checked frames since the estimator last initialised on its own (not counting the
        # check's restarts): the leg-swap probe runs when it is a multiple of leg_swap_every
        self._checks_since_init = 0
        self.last_observation: Observation | None = None  # of the last `process`
        self.estimator.reset()
        self._person_seen_s: float | None = None  # the last frame's time with a person in it
        self._restart_build_estimate()  # a new stream may be a new performer

    def _restart_build_estimate(self) -> None:
        """Estimate the build anew (a new stream, or a person back after an absence): the
        given build restored if an estimate had replaced it."""
        if self._girth_estimator is None:
            return
        if self._girth_estimator.done and self.body_shape is not None:
            self._set_build(*self._given_build)
        self._girth_estimator.reset()

    def _note_person(self, timestamp_s: float) -> None:
        """A frame with a person: after `new_performer_after_s` without one, they may be
        another performer than the one whose build was estimated."""
        wait = self.options.build_estimate.new_performer_after_s
        seen, self._person_seen_s = self._person_seen_s, float(timestamp_s)
        if (self._girth_estimator is None or seen is None or not wait
                or not timestamp_s - seen >= wait):  # NaN times (no clock): never
            return
        if self.log and self._girth_estimator.done and self.body_shape is not None:
            self.log(f"a person again after {timestamp_s - seen:.1f} s out of view: the "
                     "estimated build is dropped and estimated anew")
        self._restart_build_estimate()

    def _set_build(self, marker_offsets, body_shape) -> None:
        self.marker_offsets, self.body_shape = marker_offsets, body_shape
        self.estimator.set_build(marker_offsets, body_shape)
        self._depth_check = None  # rendered with the build: made again for the next frame

    def _estimate_build(self, obs: Observation, frame: DepthFrame, pose) -> None:
        """Offer a tracked frame to the girth estimate; take the build once it is made."""
        from edgemocap.body.model import BodyShape
        from edgemocap.markerset import default_marker_offsets

        heading = self.estimator.predicted_heading()
        if heading is None:  # not tracking (the pose came from no history)
            return
        girth = self._girth_estimator.offer(obs, frame, pose, heading)
        if girth is None or abs(girth - 1.0) < self.options.build_estimate.min_change:
            return
        given = self._given_build[0]
        # the girth's shift of the typical offsets, on whatever offsets the tracker was given
        shift = default_marker_offsets(girth=girth) - default_marker_offsets()
        offsets = shift if given is None else np.asarray(given, dtype=np.float64) + shift
        self._set_build(offsets, BodyShape(girth=girth))
        if self.log:
            self.log(f"build estimated while tracking: girth {girth:.2f} (the torso's width on "
                     f"{len(self._girth_estimator.half_widths)} frames facing the camera); "
                     "`edgemocap calibrate` measures it on a T-pose")

    def warmup(self) -> None:
        """Compile every kernel before a camera opens (numba caches it on disk)."""
        from edgemocap import (
            contacts,
            depth_check,
            depth_term,
            limb_segments,
            limb_sides,
            markers,
            segmentation,
        )
        from edgemocap import forest as forest_pkg
        from edgemocap.body import render
        from edgemocap.skeleton import kinematics

        kinematics.warmup()
        render.warmup()
        depth_check.warmup()
        depth_term.warmup()
        contacts.warmup()
        limb_sides.warmup()
        limb_segments.warmup()
        segmentation.warmup()
        # the loaded forests' leaf dtype only (the others would cost seconds of a first run)
        tpose = self._tpose_forest or None
        forest_pkg.warmup({f.leaves.dtype.type for f in (self.forest, tpose) if f is not None})
        _ = self.forest.compact  # the kernel's layout, else built on the first frame (0.6 s here)
        markers.warmup()
        self.estimator.warmup()
        if self._girth_estimator is not None:
            from edgemocap import build_estimate

            build_estimate.warmup()

    @property
    def frames_in_view(self) -> int:
        """Frames in a row, the last one included, with the person clear of the image's left
        and right edges (by more than EDGE_MARGIN_PX). Counted by `label_pixels`: in a
        pipeline, up to the frame labelled last."""
        return self._frames_in_view

    def stream_stride(self, intrinsics) -> int:
        """The forest's pixel grid on a camera: `options.stride`, or coarser on a camera whose
        focal length is enough longer than the forest's training camera's (`Forest.focal_px`)
        that the body covers many more pixels, so the grid's spacing on the body and the
        forest's work stay about as on the training camera. An OAK-D at its full 1280x800
        (882 px) gets stride 7: 14.5 against 20.1 ms per frame at stride 4, 31.5 against 31.7 mm
        on the bundled walk (docs/results.md, "Other depth cameras"); 640x480 and 640x400
        cameras keep 4."""
        return max(self.options.stride,
                   round(self.options.stride * float(intrinsics.fx) / self.forest.focal_px[0]))

    def _workspace_for(self, height: int, width: int, stride: int):
        from edgemocap.forest.kernel import ForestWorkspace

        ws = self._workspace
        if ws is None or (ws.height, ws.width, ws.stride) != (height, width, stride):
            ws = self._workspace = ForestWorkspace(height, width, stride)
        return ws

    def observe(self, frame: DepthFrame, timings: dict | None = None) -> Observation:
        """The image stages: segmentation, forest, mean-shift markers (camera and world frame).

        Updates the per-stream state (previous mask and markers). While the estimator tracks
        (`process`), the limb labels also get their side from its last pose
        (`edgemocap.limb_sides`). `timings` gets the stage ms.
        """
        timings = {} if timings is None else timings
        return self._markers_of(self.label_pixels(frame), timings)

    def label_pixels(self, frame: DepthFrame, own_buffers: bool = False) -> LabelledFrame:
        """The first half of `process`: segmentation and the forest's part probabilities,
        which do not depend on the pose (`process` = `track_labelled(label_pixels(frame))`).

        Reads and updates only the segmentation's stream state (the previous mask, the floor,
        the frames in view), so `edgemocap.pipeline.track_frames` runs it for the next frame
        on another thread while `track_labelled` poses this one. own_buffers: copy the
        forest's output out of the workspace (which the next call overwrites)."""
        from edgemocap.segmentation import segment_person

        t_start = time.perf_counter()
        timings = {}
        depth = frame.depth
        if depth.ndim != 2 or depth.shape != (frame.intrinsics.height, frame.intrinsics.width):
            raise BadFileError(f"frame {frame.index}: depth shape {depth.shape} does not match "
                               f"the camera ({frame.intrinsics.height}x{frame.intrinsics.width})")
        if depth.dtype != np.float32 or not np.all(np.isfinite(depth)):
            depth = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0, posinf=0.0,
                                  neginf=0.0)
            depth[depth < 0] = 0.0
        t0 = time.perf_counter()
        seg = segment_person(depth, frame.intrinsics, self._segmentation)
        t1 = time.perf_counter()
        timings["segment"] = (t1 - t0) * 1e3
        self._segmentation = seg
        left, right = seg.bbox[1], seg.bbox[3]
        clear = (seg.n_pixels > 0 and left > EDGE_MARGIN_PX
                 and right < depth.shape[1] - EDGE_MARGIN_PX)
        self._frames_in_view = self._frames_in_view + 1 if clear else 0
        if seg.n_pixels < self.options.min_person_pixels:
            return LabelledFrame(frame, depth, seg, None, self._frames_in_view, timings,
                                 (time.perf_counter() - t_start) * 1e3)
        # the forest's height feature needs the floor; a frame that does not show it (the
        # performer close to the camera, legs out of view) uses the stream's last one: the
        # camera rarely moves, and the fallback, the person's lowest point as the floor, is
        # wrong when the legs are cut off (held-out frames cut at mid-thigh, no floor ever
        # seen: 69.8% of pixels right, against 86.6% on whole frames)
        if seg.floor_plane is not None:
            self._last_floor = seg.floor_plane
        floor = seg.floor_plane if seg.floor_plane is not None else self._last_floor
        parts = self._classify(frame, depth, seg, self.forest, None, floor)
        if own_buffers:
            parts = parts.copy()
        t2 = time.perf_counter()
        timings["forest"] = (t2 - t1) * 1e3
        return LabelledFrame(frame, depth, seg, parts, self._frames_in_view, timings,
                             (t2 - t_start) * 1e3)

    def _markers_of(self, labelled: LabelledFrame, timings: dict) -> Observation:
        """The rest of `observe`: limb sides from the estimator's last pose, mean-shift
        markers; updates the previous markers."""
        timings.update(labelled.timings)
        seg = labelled.segmentation
        if labelled.parts is None:
            self._markers = None
            return Observation(labelled.depth, seg, None, None, None)
        limbs = self.estimator.predicted_limbs() if self.options.limb_sides else None
        joints = self.estimator.predicted_segments() if self.options.limb_segments else None
        all_limbs = False
        camera_from_world = invert_rigid(seg.world_from_camera)
        if limbs is not None:  # world -> this frame's camera
            from edgemocap.limb_sides import turned_away

            limbs = transform_points(camera_from_world, limbs)
            all_limbs = turned_away(self.estimator.predicted_heading())
        if joints is not None:
            joints = transform_points(camera_from_world, joints)
        obs = self._markers_from_parts(labelled.frame, labelled.depth, seg, labelled.parts,
                                       self._markers, timings, predicted_limbs=limbs,
                                       all_limbs=all_limbs, predicted_joints=joints)
        self._markers = obs.markers_camera
        return obs

    def relabel(self, frame: DepthFrame, obs: Observation, forest, stride: int | None = None
                ) -> Observation:
        """`obs` (from `observe`) with parts and markers from another forest and/or a finer
        pixel stride (calibration: the T-pose forest at stride 2), on the same segmentation;
        no stream state is read or changed."""
        if obs.parts is None:
            return obs
        return self._parts_and_markers(frame, obs.depth, obs.segmentation, forest, None, {},
                                       stride, obs.segmentation.floor_plane)

    def _classify(self, frame, depth, seg, forest, stride, floor_plane) -> PartProbabilities:
        from edgemocap.forest.kernel import ForestWorkspace, classify_pixels, smooth_probabilities

        if stride is None or stride == self.options.stride:
            ws = self._workspace_for(*depth.shape, self.stream_stride(frame.intrinsics))
        else:  # a one-off (calibration): not kept
            ws = ForestWorkspace(depth.shape[0], depth.shape[1], stride)
        parts = classify_pixels(forest, depth, seg.mask, ws, seg.bbox, frame.intrinsics,
                                floor_plane)
        if self.options.smooth_labels:
            parts = smooth_probabilities(parts, ws)
        return parts

    def _parts_and_markers(self, frame, depth, seg, forest, previous, timings,
                           stride: int | None = None, floor_plane=None) -> Observation:
        t1 = time.perf_counter()
        parts = self._classify(frame, depth, seg, forest, stride, floor_plane)
        timings["forest"] = (time.perf_counter() - t1) * 1e3
        return self._markers_from_parts(frame, depth, seg, parts, previous, timings)

    def _markers_from_parts(self, frame, depth, seg, parts, previous, timings,
                            predicted_limbs=None, all_limbs: bool = False,
                            predicted_joints=None) -> Observation:
        """predicted_limbs: (6, 2, 3, 3) camera-frame limb points of the previous pose, or None;
        all_limbs: relabel every left/right part, not only the legs (`edgemocap.limb_sides`,
        `EVERY_FRAME`); predicted_joints: (2, 2, 4, 3) camera-frame joints along the legs and
        arms of the previous pose, or None (`edgemocap.limb_segments`, after the sides). Both
        count as forest time."""
        from edgemocap.limb_segments import assign_limb_segments
        from edgemocap.limb_sides import assign_limb_sides
        from edgemocap.markers import find_markers

        t1 = time.perf_counter()
        if predicted_limbs is not None:
            assign_limb_sides(parts, depth, frame.intrinsics, predicted_limbs, all_limbs)
        if predicted_joints is not None:
            assign_limb_segments(parts, depth, frame.intrinsics, predicted_joints)
        t2 = time.perf_counter()
        timings["forest"] = timings.get("forest", 0.0) + (t2 - t1) * 1e3
        # without a floor in view the legs are often cut off: weak lower-leg modes are dropped
        markers_cam = find_markers(parts.rows, parts.cols, parts.probs, depth, frame.intrinsics,
                                   parts.stride, previous,
                                   floor_in_view=seg.floor_plane is not None, votes=parts.votes)
        timings["markers"] = (time.perf_counter() - t2) * 1e3
        markers_world = Markers(transform_points(seg.world_from_camera, markers_cam.positions),
                                markers_cam.present, markers_cam.confidence)
        return Observation(depth, seg, parts, markers_cam, markers_world)

    def depth_check_for(self, intrinsics):
        """The `DepthCheck` of this tracker's skeleton on a camera (kept for the stream). A
        camera with a much longer focal length renders at the forest's coarser grid
        (`stream_stride`), so the check costs about as much on every camera."""
        from edgemocap.depth_check import DepthCheck

        check = self._depth_check
        if check is None or check.intrinsics != intrinsics:
            params = self.options.depth_check
            downscale = min(16, max(params.downscale, self.stream_stride(intrinsics)))
            check = self._depth_check = DepthCheck(self.skeleton, intrinsics,
                                                   replace(params, downscale=downscale),
                                                   self.body_shape)
        return check

    def _check_against_depth(self, frame: DepthFrame, obs: Observation, estimate,
                             depth_points=None):
        """`estimate`, or a restart from this frame's markers that agrees better with the depth
        image (`edgemocap.depth_check`); the estimator then tracks on from the restart. A
        restart is fitted to the frame's depth points too, as the tracked pose was."""
        params = self.options.depth_check
        check = self.depth_check_for(frame.intrinsics)
        seg = obs.segmentation

        def disagreement(pose):
            return check.score(pose, obs.depth, seg.mask, seg.world_from_camera)

        if estimate.state == "init":
            self._checks_since_init = 0
        self._checks_since_init += 1
        if self._restart_cooldown > 0:
            self._restart_cooldown -= 1
            return estimate
        tracked = disagreement(estimate.pose)
        if tracked <= params.threshold_m:
            if params.leg_swap_every and self._checks_since_init % params.leg_swap_every == 0:
                # the leg-swap probe: a pose initialised with one lower leg on the other (the
                # forest gave a hidden leg's side to the visible one) stays so, the limb sides
                # relabelling the pixels to fit it, under the threshold (`depth_check` module
                # doc). From the best database match only: on the tuning motions the same
                # figures to the last digit as from three, two solves fewer per probe.
                swapped = ((lower_legs_swapped(obs.markers_world), False),)
                if params.leg_swap_gate:  # first without the depth rounds (cheaper): promising?
                    score, _, _ = self._best_restart(swapped, None, disagreement, 1)
                    if score is None or score >= params.leg_swap_gate * tracked:
                        return estimate
                restarted = self._restart(swapped, tracked, depth_points, disagreement, 1)
                return estimate if restarted is None else restarted
            return estimate
        restarted = self._restart(restart_markers(obs.markers_world), tracked, depth_points,
                                  disagreement)
        if restarted is None:
            self._restart_cooldown = params.cooldown_frames
            return estimate
        return restarted

    def _best_restart(self, candidates, depth_points, disagreement,
                      init_candidates: int | None = None):
        """(score, estimate, estimator state to track on from) of the candidate restart
        ((markers, swapped) pairs for `PoseEstimator.restart`) that disagrees least with the
        depth image, (None, None, None) when none succeeds; the estimator is left as it was."""
        before = self.estimator.save_state()
        best = (None, None, None)
        for markers, swapped in candidates:
            candidate = self.estimator.restart(markers, swapped, depth_points, init_candidates)
            if candidate.ok:
                score = disagreement(candidate.pose)
                if best[0] is None or score < best[0]:
                    best = (score, candidate, self.estimator.save_state())
        self.estimator.load_state(before)
        return best

    def _restart(self, candidates, tracked: float, depth_points, disagreement,
                 init_candidates: int | None = None):
        """The best candidate restart (`_best_restart`) when it disagrees less than the
        check's gain times the tracked pose's `tracked`: the estimator then tracks on from it.
        Else None, with the estimator as it was."""
        score, candidate, state = self._best_restart(candidates, depth_points, disagreement,
                                                     init_candidates)
        if score is None or score >= self.options.depth_check.gain * tracked:
            return None
        self.estimator.load_state(state)
        self.depth_restarts += 1
        return candidate

    def process(self, frame: DepthFrame) -> PoseResult:
        """Track one frame. Returns ok=False (never raises) for frames without a person."""
        return self.track_labelled(self.label_pixels(frame))

    def track_labelled(self, labelled: LabelledFrame) -> PoseResult:
        """The second half of `process`: markers, pose, depth check. Frames must come in
        order, each labelled by this tracker's `label_pixels`."""
        t_start = time.perf_counter()
        frame = labelled.frame
        timings = dict.fromkeys(STAGES, 0.0)
        obs = self._markers_of(labelled, timings)
        self.last_observation = obs  # for tools that look inside a tracked frame
        world_from_camera = obs.segmentation.world_from_camera
        if obs.markers_world is None:
            self.estimator.reset()
            timings["total"] = labelled.ms + (time.perf_counter() - t_start) * 1e3
            return PoseResult(frame.index, frame.timestamp_s, False,
                              world_from_camera=world_from_camera, timings_ms=timings,
                              state="no_person")
        self._note_person(frame.timestamp_s)
        floor_points = None
        if self.estimator.params.floor_contacts:
            floor_points = low_points(obs.depth, obs.segmentation, frame.intrinsics,
                                      self.estimator.params.contacts)
        t_points = time.perf_counter()
        depth_points = None
        if self.estimator.params.depth_term.enabled:  # for the depth term (`depth_term`)
            seg = obs.segmentation
            depth_points = DepthPoints(transform_points(world_from_camera, person_points(
                obs.depth, seg.mask, frame.intrinsics, self.estimator.params.depth_term.n_points,
                seg.bbox)), world_from_camera[:3, 3].copy())
        t_points = (time.perf_counter() - t_points) * 1e3
        estimate = self.estimator.estimate(obs.markers_world, floor_points,
                                           labelled.frames_in_view, depth_points=depth_points)
        for key in ("knn", "prior", "solve"):
            timings[key] = float(estimate.timings_ms.get(key, 0.0))
        timings["solve"] += t_points
        if estimate.ok and self.options.depth_check.enabled:
            t_check = time.perf_counter()
            estimate = self._check_against_depth(frame, obs, estimate, depth_points)
            # the check (and any restart's KNN, prior and solves) is counted as solve time
            timings["solve"] += (time.perf_counter() - t_check) * 1e3
        if estimate.ok and self._girth_estimator is not None and not self._girth_estimator.done:
            t_build = time.perf_counter()  # counted as solve time too (a few fits per stream)
            self._estimate_build(obs, frame, estimate.pose)
            timings["solve"] += (time.perf_counter() - t_build) * 1e3
        timings["total"] = labelled.ms + (time.perf_counter() - t_start) * 1e3
        if not estimate.ok:
            return PoseResult(frame.index, frame.timestamp_s, False, markers=obs.markers_camera,
                              world_from_camera=world_from_camera, timings_ms=timings,
                              state=estimate.state)
        return self.with_pose(PoseResult(frame.index, frame.timestamp_s, True,
                                         markers=obs.markers_camera,
                                         world_from_camera=world_from_camera,
                                         timings_ms=timings, state=estimate.state),
                              estimate.pose)

    def with_pose(self, result: PoseResult, pose: np.ndarray) -> PoseResult:
        """`result` with `pose` and the joints and angles worked out from it; the frame,
        markers, camera, timings and state kept (each tracked result is made this way, and
        `edgemocap.lookahead` gives its averaged poses back through it)."""
        joints = camera_joints(self._kinematics, pose, invert_rigid(result.world_from_camera),
                               self._joint_bones)
        return replace(result, pose=pose, joints=joints,
                       angles_deg=angles_by_bone(pose, self.skeleton, self._angle_layout))


def skeleton_height(skeleton: Skeleton) -> float:
    from edgemocap.calibration.fit import standing_height

    return standing_height(skeleton)
