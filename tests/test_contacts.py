"""Floor contacts: the person's lowest points tell a standing foot from a raised one."""

import math

import numpy as np

from edgemocap.body.model import BodyModel
from edgemocap.body.render import Camera, Renderer, Room
from edgemocap.contacts import ContactParams, foot_contacts, low_points
from edgemocap.markerset import SOLE_DROP_M, sole_points
from edgemocap.segmentation import segment_person
from edgemocap.skeleton.kinematics import PointKinematics
from edgemocap.skeleton.pose import N_DOF, POSE_DOFS
from edgemocap.skeleton.standard import standard_skeleton


def _dof(bone, axis):
    return POSE_DOFS.index((bone, axis))


def _scene(pose):
    """Render the standard performer standing in `pose` (lowest point on the floor) 2.6 m in
    front of a camera 1 m up; returns (depth, intrinsics, camera, pose placed)."""
    skeleton = standard_skeleton()
    model = BodyModel(skeleton)
    pose = pose.copy()
    pose[1] -= model.primitives(pose).lowest_point()
    camera = Camera.looking_at(2.6, 1.0, pitch_deg=10.0, target=(pose[0], 0.0, pose[2]))
    depth, _labels = Renderer(camera, Room()).render(model.primitives(pose))
    return depth, camera.intrinsics, camera, pose, skeleton


def _soles_in(frame_from_world, points):
    return points @ frame_from_world[:3, :3].T + frame_from_world[:3, 3]


def test_standing_foot_found_raised_foot_not():
    pose = np.zeros(N_DOF)
    pose[_dof("lfemur", "rx")] = -1.1  # left thigh forward, knee bent: the left foot is up
    pose[_dof("ltibia", "rx")] = 1.4
    depth, intr, camera, pose, skeleton = _scene(pose)
    true_world = PointKinematics(skeleton, sole_points(skeleton)).positions(pose)
    # the scene is as meant: left foot up, right sole point at its rest place on the floor
    assert true_world[0, 1] > 0.15 and abs(true_world[1, 1] + SOLE_DROP_M) < 0.03

    seg = segment_person(depth, intr)
    points = low_points(depth, seg, intr)
    assert points.shape[0] >= ContactParams().min_points
    assert np.all(points[:, 1] <= ContactParams().max_height_m)
    # the seg world frame is the floor's: carry the true soles into it
    soles = _soles_in(seg.world_from_camera, _soles_in(camera.camera_from_world, true_world))
    assert abs(soles[1, 1] + SOLE_DROP_M) < 0.04  # the segmentation's floor is the render's
    legs_low = soles + np.array([0.0, 0.25, 0.0])  # lower-leg markers ~25 cm above the soles
    observed, present = foot_contacts(points, soles, legs_low, np.ones(2, bool))
    assert present.tolist() == [False, True]
    assert observed[1, 1] == 0.0
    assert math.dist(observed[1, [0, 2]], soles[1, [0, 2]]) < 0.08
    # the right lower-leg marker high (a kick, or a swapped label): no contact claimed
    legs_kick = legs_low.copy()
    legs_kick[1, 1] = 0.9
    assert not foot_contacts(points, soles, legs_kick, np.ones(2, bool))[1].any()


def test_both_feet_standing_and_no_floor():
    depth, intr, camera, pose, skeleton = _scene(np.zeros(N_DOF))
    seg = segment_person(depth, intr)
    soles = _soles_in(seg.world_from_camera, _soles_in(
        camera.camera_from_world, PointKinematics(skeleton, sole_points(skeleton)).positions(pose)))
    observed, present = foot_contacts(low_points(depth, seg, intr), soles)
    assert present.all()
    assert np.all(np.linalg.norm((observed - soles)[:, [0, 2]], axis=1) < 0.08)
    # a frame without a floor plane gives no low points (heights would be guesses)
    no_floor = type(seg)(seg.mask, None, seg.world_from_camera, seg.n_pixels, seg.bbox)
    assert low_points(depth, no_floor, intr).shape == (0, 3)
    assert not foot_contacts(np.zeros((0, 3)), soles)[1].any()
