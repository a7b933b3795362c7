"""The depth + label renderer: analytic depths, a NumPy reference, part placement, recordings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from reference_render import render_reference
from shared_data import CMU, needs_cmu

from edgemocap.body.model import BodyModel, BodyShape, Primitives
from edgemocap.body.render import Camera, Renderer, Room, render_depth, warmup
from edgemocap.frames import PART_INDEX, CameraIntrinsics
from edgemocap.skeleton.kinematics import forward_kinematics
from edgemocap.skeleton.pose import dof_index
from edgemocap.skeleton.skeleton import Skeleton

ASF = CMU / "02" / "02.asf"
AMC = CMU / "02" / "02_01.amc"
SMALL = CameraIntrinsics(96, 72, 78.75, 78.75, 47.5, 35.5)  # the Kinect's view, 1/6.67 size


def one_primitive(p0, p1, radii, u_axis, label=9):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    w = p1 - p0
    w = w / np.linalg.norm(w) if np.linalg.norm(w) > 0 else np.array([0.0, 1.0, 0.0])
    u = np.asarray(u_axis, float)
    u = u - (u @ w) * w
    u /= np.linalg.norm(u)
    axes = np.stack([u, np.cross(w, u), w])[None]
    return Primitives(p0[None], p1[None], np.array([radii], float), axes,
                      np.array([label], np.uint8), np.array([0], np.int32))


def test_warmup_runs():
    warmup()


def test_camera_looking_at_frame():
    cam = Camera.looking_at(2.5, 1.2, yaw_deg=0.0, pitch_deg=0.0)
    r = cam.world_from_camera[:3, :3]
    np.testing.assert_allclose(r[:, 0], [1, 0, 0], atol=1e-12)  # camera right = world X
    np.testing.assert_allclose(r[:, 1], [0, -1, 0], atol=1e-12)  # camera down = world -Y
    np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-12)  # looks towards -Z
    np.testing.assert_allclose(cam.position, [0, 1.2, 2.5])
    assert np.linalg.det(r) == pytest.approx(1.0)
    side = Camera.looking_at(2.0, 1.0, yaw_deg=90.0, pitch_deg=10.0, target=(1.0, 0.0, -1.0))
    np.testing.assert_allclose(side.position, [3.0, 1.0, -1.0], atol=1e-12)
    uv, _ = side.project(np.array([[1.0, 1.0 - 2.0 * math.tan(math.radians(10)), -1.0]]))
    np.testing.assert_allclose(uv[0], [319.5, 239.5], atol=1e-6)


def test_back_projected_pixels_project_to_themselves():
    rows, cols = np.array([0, 35, 71, 10]), np.array([0, 47, 95, 80])
    z = np.array([0.5, 2.0, 4.0, 3.3], np.float32)
    points = SMALL.back_project(rows, cols, z)
    np.testing.assert_allclose(points[:, 2], z)
    np.testing.assert_allclose(SMALL.project(points), np.stack([cols, rows], 1), atol=1e-9)
    # the principal point lies on the optical axis
    np.testing.assert_allclose(SMALL.back_project([35.5], [47.5], [2.0]), [[0.0, 0.0, 2.0]])


def test_capsule_depth_matches_the_circle_of_its_cross_section():
    cam = Camera.looking_at(3.0, 1.0, intrinsics=SMALL)
    r = 0.12
    prims = one_primitive([-0.5, 1.0, 0.0], [0.5, 1.0, 0.0], (r, r), [0, 1, 0])
    depth, labels = render_depth(cam, prims, Room.empty())
    col = 47  # the axis runs along x, so only the row's y_n and z matter
    for row in range(30, 42):
        yn = (row - SMALL.cy) / SMALL.fy
        a = 1 + yn**2
        disc = 9.0 - a * (9.0 - r * r)
        if disc < 0:
            assert depth[row, col] == 0 and labels[row, col] == 0
            continue
        expected = (3.0 - math.sqrt(disc)) / a
        assert depth[row, col] == pytest.approx(expected, abs=1e-5)
        assert labels[row, col] == 9


def test_elliptic_primitive_and_end_cap_depths():
    cam = Camera.looking_at(2.0, 1.0, intrinsics=SMALL)
    # Torso-like: vertical axis, half-width 0.15 along X, half-depth 0.10 along Z.
    prims = one_primitive([0.0, 0.6, 0.0], [0.0, 1.4, 0.0], (0.15, 0.10), [1, 0, 0])
    depth, _ = render_depth(cam, prims, Room.empty())
    centre = depth[int(SMALL.cy), int(SMALL.cx)]  # pixel (47, 35): ray nearly on the axis
    xn = (47 - SMALL.cx) / SMALL.fx
    yn = (35 - SMALL.cy) / SMALL.fy
    # (t xn / 0.15)^2 + ((2 - t) / 0.10)^2 = 1, nearest root; y is inside the segment.
    a = (xn / 0.15) ** 2 + 100.0
    b = -400.0
    c = 400.0 - 1.0
    expected = (-b - math.sqrt(b * b - 4 * a * c)) / (2 * a)
    assert abs(yn * expected) < 0.4
    assert centre == pytest.approx(expected, abs=1e-5)
    # A sphere (p0 == p1) seen head-on: D - r at the centre pixel of a camera with cx integer.
    intr = CameraIntrinsics(41, 41, 60.0, 60.0, 20.0, 20.0)
    cam = Camera.looking_at(2.5, 1.0, intrinsics=intr)
    ball = one_primitive([0.0, 1.0, 0.0], [0.0, 1.0, 0.0], (0.2, 0.2), [1, 0, 0], label=1)
    depth, labels = render_depth(cam, ball, Room.empty())
    assert depth[20, 20] == pytest.approx(2.3, abs=1e-6)
    assert labels[20, 20] == 1 and labels[0, 0] == 0 and depth[0, 0] == 0


def test_floor_wall_and_box_depths():
    intr = CameraIntrinsics(64, 48, 52.5, 52.5, 31.5, 23.5)
    for pitch in (0.0, 12.0):
        cam = Camera.looking_at(0.0, 1.1, pitch_deg=pitch, intrinsics=intr)
        room = Room(floor=True, back_wall=4.0, side_walls=None)
        depth, labels = render_depth(cam, None, room)
        assert not labels.any()
        r = cam.world_from_camera[:3, :3]
        for row in (30, 40, 47):
            d = r @ np.array([(10 - intr.cx) / intr.fx, (row - intr.cy) / intr.fy, 1.0])
            t_floor = 1.1 / -d[1] if d[1] < 0 else np.inf
            fwd = np.array([0.0, 0.0, -1.0])
            t_wall = 4.0 / (d @ fwd)
            assert depth[row, 10] == pytest.approx(min(t_floor, t_wall), rel=1e-6)
    cam = Camera.looking_at(0.0, 1.0, intrinsics=intr)
    box = Room(floor=False, back_wall=None, side_walls=None,
               boxes=((-0.5, 0.0, 2.0, 0.5, 2.0, 2.5),))
    depth, _ = render_depth(cam, None, box)
    assert depth[int(intr.cy), int(intr.cx)] == pytest.approx(2.0, abs=1e-6)
    assert depth[0, 0] == 0.0


@needs_cmu
def test_renderer_matches_numpy_reference():
    skeleton = Skeleton.from_asf(str(ASF))
    body = BodyModel(skeleton, BodyShape(girth=1.2))
    q = np.zeros(36)
    q[1] = 0.96
    q[dof_index("lhumerus", "rz")] = math.radians(-60)  # an arm across the body
    q[dof_index("lradius", "rx")] = math.radians(70)
    q[dof_index("rfemur", "rx")] = math.radians(-40)
    q[dof_index("root", "ry")] = math.radians(25)
    prims = body.primitives(q)
    cam = Camera.looking_at(2.6, 1.0, yaw_deg=20.0, pitch_deg=8.0, intrinsics=SMALL)
    room = Room(back_wall=3.8, side_walls=1.5)
    depth, labels = render_depth(cam, prims, room)
    ref_depth, ref_labels = render_reference(cam, prims, room)
    person = (labels > 0) | (ref_labels > 0)
    assert person.sum() > 300
    disagree = labels != ref_labels
    assert disagree.sum() <= max(3, 0.01 * person.sum())  # grazing silhouette samples only
    same = (~disagree) & (ref_depth > 0)
    np.testing.assert_allclose(depth[same], ref_depth[same], atol=2e-5)
    assert np.array_equal(depth > 0, ref_depth > 0)


def _midpoint_pixels(cam, fk, skeleton, bones):
    pts = []
    for bone_list in bones:
        idx = [skeleton.index(b) for b in bone_list]
        pts.append(0.5 * (fk.bone_start[idx[0]] + fk.bone_end[idx[-1]]))
    return cam.project(np.array(pts))[0]


PAIRS = {  # part -> bone chain whose midpoint its label centroid must sit near
    "upper_arm": ("humerus",), "lower_arm": ("radius", "wrist"), "upper_leg": ("femur",),
    "lower_leg": ("tibia",), "shoulder": ("clavicle",),
}


@needs_cmu
@pytest.mark.parametrize("yaw", [0.0, 180.0, 35.0])
def test_part_labels_sit_on_their_own_side(yaw):
    from edgemocap.skeleton.asf import read_amc
    from edgemocap.skeleton.pose import pose_from_amc

    skeleton = Skeleton.from_asf(str(ASF))
    motion = pose_from_amc(read_amc(str(AMC)), skeleton)
    arms_up = np.zeros(36)
    arms_up[dof_index("lhumerus", "rz")] = math.radians(40)
    arms_up[dof_index("rhumerus", "rz")] = math.radians(-40)
    arms_up[dof_index("lradius", "rx")] = math.radians(60)
    poses = [np.zeros(36), motion[0].copy(), motion[60].copy(), arms_up]
    body = BodyModel(skeleton)
    renderer = None
    for q in poses:
        q = q.copy()
        q[[0, 2]] = 0.0
        q[1] = 0.0
        q[1] -= body.primitives(q).lowest_point()
        fk = forward_kinematics(skeleton, q)
        heading = math.degrees(math.atan2(*(fk.bone_rotation[0] @ [0, 0, 1.0])[[0, 2]]))
        cam = Camera.looking_at(2.8, 1.0, heading + yaw, 0.0)
        if renderer is None:
            renderer = Renderer(cam)
        else:
            renderer.set_camera(cam)
        _, labels = renderer.render(body.primitives(q))
        for part, suffixes in PAIRS.items():
            for side, other in (("l", "r"), ("r", "l")):
                mask = labels == PART_INDEX[f"{side}_{part}"] + 1
                if mask.sum() < 40:  # hidden from this side
                    continue
                vs, us = np.nonzero(mask)
                centroid = np.array([us.mean(), vs.mean()])
                own, wrong = _midpoint_pixels(
                    cam, fk, skeleton, [[side + s for s in suffixes], [other + s for s in suffixes]])
                d_own = np.linalg.norm(centroid - own)
                d_wrong = np.linalg.norm(centroid - wrong)
                assert d_own < 20.0, (part, side, d_own)
                assert d_own < d_wrong, (part, side, d_own, d_wrong)


@needs_cmu
def test_render_record_round_trip(tmp_path):
    recording = pytest.importorskip("edgemocap.recording")
    from edgemocap.body.scene import render_motion

    frames = list(render_motion(str(AMC), str(ASF), fps=30, noise="kinect", tpose_frames=1,
                                max_frames=3, seed=4))
    intr = CameraIntrinsics.kinect_default()
    with recording.RecordingWriter(tmp_path / "rec", intr, fps=30.0, device="test") as writer:
        for depth, labels, truth, stamp in frames:
            writer.write(depth, labels, truth, stamp)
    reader = recording.RecordingReader(tmp_path / "rec")
    assert len(reader) == 3
    for i, (depth, labels, truth, stamp) in enumerate(frames):
        frame = reader.read(i)
        assert np.array_equal(reader.read_units(i), np.rint(depth * 1000).astype(np.uint16))
        np.testing.assert_allclose(frame.depth, depth, atol=1e-6)
        assert np.array_equal(frame.labels, labels)
        assert frame.truth["joints"] == truth["joints"]
        assert frame.timestamp_s == pytest.approx(stamp, abs=1e-6)
