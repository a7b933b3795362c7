import numpy as np
import pytest
from reference_scenes import SECOND_PERSON, Camera, Scene, living_room
from reference_segmentation import components, same_partition
from shared_data import require_shared

from edgemocap import segmentation as seg_mod
from edgemocap.errors import ConfigError
from edgemocap.frames import CameraIntrinsics
from edgemocap.segmentation import (
    SegmentationParams,
    segment_person,
    world_from_camera_transform,
)

INTR = CameraIntrinsics.kinect_default()


@pytest.fixture(scope="module")
def room():
    seg_mod.warmup()
    scene = living_room(INTR, arm_abduction_deg=(40, 15), elbow_deg=(60, 10))
    depth, labels = scene.render(noise_m=0.004, seed=3)
    return scene, depth, labels


def _person(labels):
    return (labels >= 1) & (labels <= 15)


def test_person_found_second_person_and_clutter_excluded(room):
    _scene, depth, labels = room
    seg = segment_person(depth, INTR)
    truth = _person(labels)
    iou = (seg.mask & truth).sum() / (seg.mask | truth).sum()
    assert iou > 0.98
    assert not (seg.mask & (labels == SECOND_PERSON)).any()
    assert seg.n_pixels == seg.mask.sum()
    rr, cc = np.nonzero(seg.mask)
    assert seg.bbox == (rr.min(), cc.min(), rr.max() + 1, cc.max() + 1)


def test_floor_plane_and_world_frame(room):
    scene, depth, _ = room
    seg = segment_person(depth, INTR)
    truth = scene.camera.floor_plane_camera()
    assert seg.floor_plane is not None
    angle = np.degrees(np.arccos(np.clip(seg.floor_plane[:3] @ truth[:3], -1, 1)))
    assert angle < 1.0
    assert abs(seg.floor_plane[3] - truth[3]) < 0.02
    assert abs(np.linalg.norm(seg.floor_plane[:3]) - 1) < 1e-9
    # the scene's own world frame follows the same convention (X = camera x on the floor)
    np.testing.assert_allclose(seg.world_from_camera, scene.camera.world_from_camera(), atol=0.02)
    r = seg.world_from_camera[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_previous_frame_reuse_and_camera_move(room):
    _scene, depth, _ = room
    first = segment_person(depth, INTR)
    again = segment_person(depth, INTR, previous=first)
    np.testing.assert_allclose(again.floor_plane, first.floor_plane, atol=1e-6)
    assert np.array_equal(again.mask, first.mask)
    # the camera tilts further down: the old plane no longer fits, a new one is found
    moved = living_room(INTR, pitch_deg=22.0, camera_height=1.0)
    d2, _ = moved.render(noise_m=0.004)
    seg2 = segment_person(d2, INTR, previous=first)
    truth = moved.camera.floor_plane_camera()
    assert np.degrees(np.arccos(seg2.floor_plane[:3] @ truth[:3])) < 1.0
    assert abs(seg2.floor_plane[3] - 1.0) < 0.02


def test_no_person_gives_empty_mask():
    scene = living_room(INTR, second_person=False)
    scene.spheres.clear()
    scene.capsules.clear()
    depth, _ = scene.render(noise_m=0.004)
    seg = segment_person(depth, INTR)
    assert seg.n_pixels == 0 and not seg.mask.any() and seg.bbox == (0, 0, 0, 0)
    assert seg.floor_plane is not None


def test_person_behind_is_not_picked_when_alone_front_is_picked():
    """Two people side by side in depth order: the one in front near the centre line wins."""
    scene = living_room(INTR, person_x=0.1, boxes=False, wall=0)
    depth, labels = scene.render()
    seg = segment_person(depth, INTR)
    assert (seg.mask & _person(labels)).sum() > 0.97 * _person(labels).sum()
    assert not (seg.mask & (labels == SECOND_PERSON)).any()


def test_without_floor():
    # a floor that returns no depth (black carpet, far out of range): no plane to find
    scene = Scene(Camera(INTR, height=1.2, pitch_deg=10.0)).add_back_wall(6.0)
    scene.add_person(z=-2.8)
    depth, labels = scene.render(max_range=5.5)
    seg = segment_person(depth, INTR)
    assert seg.floor_plane is None
    np.testing.assert_array_equal(seg.world_from_camera, np.diag([1.0, -1.0, -1.0, 1.0]))
    truth = labels > 0
    assert (seg.mask & truth).sum() > 0.97 * truth.sum()
    assert (seg.mask & ~truth).sum() < 0.01 * truth.sum()


def test_world_from_camera_transform_convention():
    n = np.array([0.0, -np.cos(0.3), -np.sin(0.3)])
    t = world_from_camera_transform(np.array([*n, 1.5]))
    foot = -1.5 * n
    np.testing.assert_allclose(t[:3, :3] @ foot + t[:3, 3], 0, atol=1e-12)  # origin
    np.testing.assert_allclose(t[:3, 3], [0, 1.5, 0], atol=1e-12)  # camera 1.5 m up
    np.testing.assert_allclose(t[1, :3], n)  # world Y = floor normal
    assert t[2, 2] < 0  # world Z points back towards the camera


@pytest.mark.parametrize("eight", [False, True])
def test_components_match_flood_fill(eight):
    rng = np.random.default_rng(5)
    z = rng.choice([0.0, 2.0, 2.03, 2.2, 3.0], size=(30, 41)).astype(np.float32)
    z += rng.normal(0, 0.004, z.shape).astype(np.float32) * (z > 0)
    comp = np.empty(z.shape, np.int32)
    parent = np.empty(z.size, np.int64)
    n = seg_mod._components(z, 0.05, 0.01, eight, parent, comp)
    ref = components(z, 0.05, 0.01, eight)
    assert n == ref.max() + 1
    assert same_partition(comp, ref)


def test_bad_inputs():
    with pytest.raises(ValueError, match="depth must be"):
        segment_person(np.zeros((10, 10), np.float32), INTR)
    with pytest.raises(ConfigError, match="floor_margin_m"):
        SegmentationParams(floor_margin_m=-1.0)
    with pytest.raises(ConfigError, match="min_height_m"):
        SegmentationParams(min_height_m=3.0)
    # an empty frame is not an error
    seg = segment_person(np.zeros((480, 640), np.float32), INTR)
    assert seg.n_pixels == 0 and seg.floor_plane is None


def test_person_split_by_a_kick_is_merged_back(shared_mocap):
    """CMU 135_07 (mawashigeri): at frame 7 the raised leg in front of the hips cuts the upper
    body off the legs (depth steps beyond the connectivity threshold); at frame 51 the person
    falls apart into parts each under the minimum height. Both must be one person again."""
    from dataclasses import replace

    from edgemocap.body.scene import prepare_motion, render_scene
    from edgemocap.evaluation import frame_camera, on_treadmill

    amc = require_shared(shared_mocap / "cmu/135/135_07.amc")
    asf = require_shared(amc.parent / "135.asf")
    # the camera placement depends on the whole clip: the 120 frames `edgemocap eval` renders
    scene = on_treadmill(prepare_motion(amc, asf, fps=30.0, max_frames=120))
    scene = replace(scene, camera=frame_camera(scene, min_depth=2.6))
    intr = scene.camera.intrinsics
    no_merge = SegmentationParams(merge_dz_m=0.0)
    prev = prev_plain = None
    for i, (depth, labels, _truth, _t) in enumerate(render_scene(scene, "kinect", seed=0)):
        seg = segment_person(depth, intr, prev)
        plain = segment_person(depth, intr, prev_plain, no_merge)
        prev, prev_plain = seg, plain
        if i > 51:
            break
        if i not in (7, 51):
            continue
        # off-floor person pixels (the floor margin takes the soles)
        truth = (labels > 0) & _above_floor(depth, intr, seg.floor_plane, 0.10)
        assert (seg.mask & truth).sum() > 0.92 * truth.sum(), i
        assert (plain.mask & truth).sum() < 0.6 * truth.sum(), i  # the failure this guards


def _above_floor(depth, intr, plane, margin):
    rows, cols = np.indices(depth.shape)
    x = (cols - intr.cx) / intr.fx * depth
    y = (rows - intr.cy) / intr.fy * depth
    return (plane[0] * x + plane[1] * y + plane[2] * depth + plane[3]) > margin


def test_a_t_pose_with_a_hand_near_a_wall_is_found():
    """An outstretched hand 4 cm from a side wall joins the performer to the wall at the normal
    connection step (one component, too big for a person); the tighter retry separates them."""
    from edgemocap.body.model import BodyModel
    from edgemocap.body.render import Camera as BodyCamera
    from edgemocap.body.render import Renderer, Room
    from edgemocap.body.scene import tpose_pose
    from edgemocap.skeleton.standard import standard_skeleton

    model = BodyModel(standard_skeleton())
    pose = tpose_pose(model.skeleton, 0.0)
    pose[1] -= model.primitives(pose).lowest_point()
    camera = BodyCamera.looking_at(3.0, 1.0, pitch_deg=5.0)
    prims = model.primitives(pose)
    depth, labels = Renderer(camera, Room(side_walls=None)).render(prims)
    rows, cols = np.nonzero(labels > 0)
    k = camera.intrinsics
    hand_x = float(np.max(np.abs((cols - k.cx) * depth[rows, cols] / k.fx)))
    depth, labels = Renderer(camera, Room(side_walls=hand_x + 0.04)).render(prims)
    person = labels > 0
    found = segment_person(depth, k)
    assert found.n_pixels > 0.9 * person.sum() and not found.mask[~person].any()
    no_retry = segment_person(depth, k, params=SegmentationParams(retry_connect_scale=1.0))
    assert no_retry.n_pixels == 0  # the case the retry is for


def test_a_performer_at_the_edge_of_the_view_is_found():
    """The bundled walk's first pose 3 m away with the camera aimed 1.7 m to its side: the
    body is cut by the image border (83% of it in view) and its centroid sits at 0.91 of the
    half-width. It is found; the earlier limit (0.85) lost it, as it lost performers walking
    into view in `eval --travel`."""
    from importlib import resources

    from edgemocap.body.render import Camera as BodyCamera
    from edgemocap.body.render import Renderer, Room
    from edgemocap.body.scene import prepare_motion, scene_body

    data = resources.files("edgemocap") / "data"
    scene = prepare_motion(data / "demo_walk.amc", data / "demo_subject.asf", max_frames=1)
    pose = scene.poses[0]
    camera = BodyCamera.looking_at(3.0, 1.0, 0.0, 0.0, target=(pose[0] + 1.7, 0.0, pose[2]))
    depth, labels = Renderer(camera, Room()).render(scene_body(scene).primitives(pose))
    person = labels > 0
    assert person[:, 0].any() or person[:, -1].any()  # cut by the border
    found = segment_person(depth, camera.intrinsics)
    assert found.n_pixels > 0.95 * person.sum() and not found.mask[~person].any()
    strict = segment_person(depth, camera.intrinsics,
                            params=SegmentationParams(max_center_offset=0.85))
    assert strict.n_pixels == 0
