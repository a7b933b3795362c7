"""Synthetic training views for the body-part forest: database poses rendered with variety.

Each view draws a pose from the pose database (or the T-pose, so one forest serves calibration
too), a performer (overall size 150-195 cm, bone proportions +-5%, girth thin to heavy), a
heading relative to the camera (mostly facing it), a camera (1.7-4.0 m away, 0.5-1.8 m high,
pitched towards the body), a random room with clutter, and the Kinect-like sensor model.
The same seed gives the same views.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from edgemocap.body.model import BodyModel, BodyShape
from edgemocap.body.render import Camera, Renderer, Room
from edgemocap.body.sensor import SensorModel
from edgemocap.calibration.fit import rest_height
from edgemocap.calibration.skeleton_prior import (
    SYMMETRIC_BONES,
    expand_lengths,
    symmetric_lengths,
)
from edgemocap.frames import CameraIntrinsics
from edgemocap.posedb import PoseDatabase, apply_heading
from edgemocap.skeleton.joints import transform_points
from edgemocap.skeleton.pose import N_DOF
from edgemocap.skeleton.skeleton import Skeleton


@dataclass(frozen=True)
class ViewRanges:
    height_m: tuple[float, float] = (1.50, 1.95)
    proportion_jitter: float = 0.05
    distance_m: tuple[float, float] = (1.7, 4.0)
    camera_height_m: tuple[float, float] = (0.5, 1.8)
    facing_fraction: float = 0.5  # views whose heading is within +-60 deg of the camera
    tpose_fraction: float = 0.06
    noise: bool = True
    # views with the performer at the image's left or right edge, partly outside it (someone
    # walking into view): the body's centre this far outside the edge at its distance, metres
    # (negative: inside). Drawn from a generator of their own, so the other views are those
    # the same seed gives without them. Not in the shipped forest: retrained with 0.1
    # (`train-forest --edge-fraction 0.1`, 27 min), it labelled performers cut by the edge
    # better (`tools/eval_forest.py --at-edge --frames 40`, held out: pixels 71.7 -> 73.7%,
    # marker p90 15.5 -> 14.2 cm, markers reported for parts out of view 41.8 -> 33.9%) and
    # whole ones a little worse (tuning, 40 frames: 77.5 -> 77.1%, p90 14.7 -> 15.3 cm), and
    # tracked the tuning motions worse in all four scenes, crossing the room too (one seed:
    # 17.2 / 31.0 / 25.7 / 27.3 -> 18.2 / 31.2 / 26.6 / 29.8 mm), as a first such retrain had
    # (docs/results.md, issue 4).
    edge_fraction: float = 0.0
    edge_offset_m: tuple[float, float] = (-0.3, 0.1)


def random_performer(base: Skeleton, rng: np.random.Generator, ranges: ViewRanges) -> Skeleton:
    """The base skeleton scaled to a random height with jittered bone proportions."""
    lengths = symmetric_lengths(base) * rng.uniform(1 - ranges.proportion_jitter,
                                                   1 + ranges.proportion_jitter,
                                                   len(SYMMETRIC_BONES))
    skel = base.with_lengths(expand_lengths(lengths))
    target = rng.uniform(*ranges.height_m)
    return skel.scaled(target / rest_height(skel))


def tpose(rng: np.random.Generator) -> np.ndarray:
    """A held T-pose: zero angles with small natural deviations of arms and legs."""
    q = np.zeros(N_DOF)
    q[6:] = rng.normal(0.0, math.radians(3.0), N_DOF - 6)
    return q


def training_views(db: PoseDatabase, base: Skeleton, n_views: int, seed: int = 0,
                   ranges: ViewRanges = ViewRanges(), exclude_motions: tuple[str, ...] = (),
                   intrinsics: CameraIntrinsics | None = None, part_centres: bool = False
                   ) -> Iterator[tuple]:
    """Yield (depth float32 metres, labels uint8, intrinsics, floor plane) for `n_views` random
    views; the floor plane (4,) is in the camera frame as `Segmentation.floor_plane`.
    part_centres: yield a fifth item too, each part's centre on the rendered body (15, 3),
    camera frame (`Primitives.part_centres`: what the forest's leaf offsets point to)."""
    rng = np.random.default_rng(seed)
    edge_rng = np.random.default_rng([seed, 1])
    intrinsics = intrinsics or CameraIntrinsics.kinect_default()
    allowed = np.flatnonzero(~np.isin(np.asarray(db.motions)[db.motion_id],
                                      np.asarray(exclude_motions, dtype=str)))
    sensor = SensorModel(noise=ranges.noise, edges=ranges.noise,
                         dropout=0.01 if ranges.noise else 0.0, seed=seed)
    renderer = None
    for _ in range(n_views):
        skeleton = random_performer(base, rng, ranges)
        model = BodyModel(skeleton, BodyShape.random(rng).__class__(
            height_scale=1.0, girth=float(rng.uniform(0.8, 1.4)),
            torso_depth=float(rng.uniform(0.85, 1.2)), limb_girth=float(rng.uniform(0.9, 1.12)),
            head_scale=float(rng.uniform(0.93, 1.07))))
        if rng.random() < ranges.tpose_fraction:
            pose = tpose(rng)
            heading = rng.uniform(-0.5, 0.5)
        else:
            pose = db.poses[rng.choice(allowed)].astype(np.float64)
            if rng.random() < ranges.facing_fraction:
                heading = rng.uniform(-math.pi / 3, math.pi / 3)
            else:
                heading = rng.uniform(-math.pi, math.pi)
        # database poses are canonical (facing +z = towards a yaw-0 camera); turn and place
        pose = apply_heading(pose, heading, np.zeros(2))[0]
        prims = model.primitives(pose)
        pose[1] -= prims.lowest_point()  # feet (or whatever is lowest) on the floor
        prims = model.primitives(pose)
        distance = rng.uniform(*ranges.distance_m)
        cam_height = rng.uniform(*ranges.camera_height_m)
        pitch = math.degrees(math.atan2(cam_height - 0.9 * skeleton_height(skeleton), distance))
        pitch += rng.normal(0, 4.0)
        aim_x = pose[0]
        if edge_rng.random() < ranges.edge_fraction:  # camera moved sideways, body at an edge
            half_width_m = distance * intrinsics.width / (2 * intrinsics.fx)
            aim_x += edge_rng.choice((-1.0, 1.0)) * (half_width_m
                                                     + edge_rng.uniform(*ranges.edge_offset_m))
        camera = Camera.looking_at(distance, cam_height, yaw_deg=0.0, pitch_deg=pitch,
                                   target=(aim_x, 0.0, pose[2]), intrinsics=intrinsics)
        room = Room.random(rng, clear_distance=distance)
        if renderer is None:
            renderer = Renderer(camera, room)
        else:
            renderer.set_camera(camera)
            renderer.set_room(room)
        depth, labels = renderer.render(prims)
        depth = sensor.apply(depth, rng)
        labels = np.where(depth > 0, labels, 0).astype(np.uint8)
        if part_centres:
            centres = transform_points(camera.camera_from_world, prims.part_centres())
            yield depth, labels, intrinsics, floor_plane_of(camera), centres
        else:
            yield depth, labels, intrinsics, floor_plane_of(camera)


def floor_plane_of(camera: Camera) -> np.ndarray:
    """The world floor y = 0 as a camera-frame plane (n, d), n . p + d = 0, n pointing up."""
    rot, centre = camera.world_from_camera[:3, :3], camera.world_from_camera[:3, 3]
    return np.array([rot[1, 0], rot[1, 1], rot[1, 2], centre[1]])


def skeleton_height(skeleton: Skeleton) -> float:
    return rest_height(skeleton)
