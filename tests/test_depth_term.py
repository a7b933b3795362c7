"""The depth term: the person's depth points, their match to the body surface, and a knee the
markers do not show found from the depth image. Uses only files inside the package."""

from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from edgemocap.body.model import BodyModel
from edgemocap.body.render import Renderer, Room
from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.depth_check import DepthCheckParams
from edgemocap.depth_term import DepthTermParams, SurfaceMatcher, person_points
from edgemocap.errors import ConfigError
from edgemocap.evaluation import frame_camera, run_motion
from edgemocap.frames import PART_INDEX, CameraIntrinsics, DepthFrame
from edgemocap.markerset import anchor_points
from edgemocap.skeleton.joints import transform_points
from edgemocap.skeleton.kinematics import PointKinematics, PointSet
from edgemocap.skeleton.pose import dof_index
from edgemocap.solver import PoseSolver, SolverParams
from edgemocap.tracker import Tracker, TrackerOptions

DATA = Path(str(resources.files("edgemocap") / "data"))
WALK, SUBJECT = DATA / "demo_walk.amc", DATA / "demo_subject.asf"


def test_person_points_spread_over_the_mask_and_back_project():
    intr = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 3.0, (48, 64)).astype(np.float32)
    mask = np.zeros((48, 64), bool)
    mask[10:30, 20:40] = True
    depth[15, 25] = 0.0  # a hole in the person: never a point
    pts = person_points(depth, mask, intr, 50)
    assert pts.shape == (50, 3)
    cols = np.rint(pts[:, 0] / pts[:, 2] * intr.fx + intr.cx).astype(int)
    rows = np.rint(pts[:, 1] / pts[:, 2] * intr.fy + intr.cy).astype(int)
    assert mask[rows, cols].all()
    np.testing.assert_allclose(pts[:, 2], depth[rows, cols], rtol=1e-6)
    assert rows.max() - rows.min() >= 15  # spread over the mask, not its first rows
    # the same points through the bounding box, and all of them when fewer than asked
    np.testing.assert_allclose(person_points(depth, mask, intr, 50, (10, 20, 30, 40)), pts)
    assert person_points(depth, mask, intr, 10_000).shape == (399, 3)


def test_params_are_checked():
    with pytest.raises(ConfigError, match="n_points"):
        DepthTermParams(n_points=0)
    with pytest.raises(ConfigError, match="sigma_m"):
        DepthTermParams(sigma_m=0.0)
    with pytest.raises(ConfigError, match="markers_iterations"):
        DepthTermParams(markers_iterations=0)
    with pytest.raises(ConfigError, match="ray_gate_m"):
        DepthTermParams(ray_gate_m=-0.01)


@pytest.fixture(scope="module")
def walk_frame():
    """Frame 10 of the bundled walk rendered with the default body: skeleton, pose, the
    person's points in the world frame and the camera's centre there."""
    scene = prepare_motion(WALK, SUBJECT, fps=30.0, max_frames=12)
    camera = frame_camera(scene)
    scene = replace(scene, camera=camera)
    pose = scene.poses[10]
    depth, labels = Renderer(camera, Room.empty()).render(BodyModel(scene.skeleton)
                                                          .primitives(pose))
    points = transform_points(camera.world_from_camera,
                              person_points(depth, labels > 0, camera.intrinsics, 400))
    return scene.skeleton, pose, points, camera.world_from_camera[:3, 3]


def test_rendered_points_match_the_surface_they_came_from(walk_frame):
    """At the pose a frame was rendered from, every person pixel lies on the model's surface:
    matched at distance ~0, and the matched points, posed on their bones, are the pixels."""
    skeleton, pose, points, _camera = walk_frame
    surface = SurfaceMatcher(skeleton).match(pose, points)
    assert len(surface.bone) == len(points)  # none far from the surface
    np.testing.assert_allclose(np.linalg.norm(surface.normal, axis=1), 1.0, atol=1e-9)
    posed = PointKinematics(skeleton, PointSet(surface.bone, surface.offset)).positions(pose)
    gap = np.linalg.norm(posed - surface.target, axis=1)
    assert np.median(gap) < 1e-3 and np.percentile(gap, 95) < 5e-3
    assert surface.weight == pytest.approx(DepthTermParams().weight / len(points))


def test_a_camera_ray_enters_a_primitive_where_a_march_along_it_does():
    """`_camera_ray_hit` on random scaled capsules against a fine march along the ray: the
    same first point inside the primitive (the march's step is 0.2 mm), the same misses."""
    from edgemocap.depth_term import _camera_in_primitives, _camera_ray_hit, _primitive_table

    rng = np.random.default_rng(7)
    hits = 0
    for _ in range(150):
        p0 = rng.normal(size=(1, 3))
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        length = rng.uniform(0.01, 0.4)
        ru, rv = rng.uniform(0.02, 0.08, 2)
        u = np.cross(w, rng.normal(size=3))
        u /= np.linalg.norm(u)
        axes = np.stack([u, np.cross(w, u), w])[None].copy()
        table = _primitive_table(p0, p0 + length * w, np.array([[ru, rv]]))
        middle = p0[0] + 0.5 * length * w
        camera = middle + rng.normal(size=3) * 3.0
        point = middle + rng.normal(size=3) * 0.04
        y0, y1, y2 = axes[0] @ (point - p0[0])
        lam, su, sv, sw = _camera_ray_hit(y0, y1, y2, _camera_in_primitives(camera, p0, axes),
                                          table, 0)
        steps = np.linspace(0.0, 1.5, 1 + int(1.5 * np.linalg.norm(point - camera) / 2e-4))
        ray = camera + steps[:, None] * (point - camera)
        local = (ray - p0[0]) @ axes[0].T
        along = np.clip(local[:, 2], 0.0, length)
        inside = np.flatnonzero(local[:, 0] ** 2 / ru ** 2 + local[:, 1] ** 2 / rv ** 2
                                + (local[:, 2] - along) ** 2 / min(ru, rv) ** 2 <= 1.0)
        if len(inside) == 0:
            assert lam == np.inf
            continue
        hits += 1
        entry = p0[0] + axes[0].T @ np.array([su, sv, sw])
        assert np.linalg.norm(entry - ray[inside[0]]) < 3e-4
        assert lam == pytest.approx(steps[inside[0]], abs=3e-4 / np.linalg.norm(point - camera))
    assert 40 < hits < 150  # both cases seen


def test_matched_along_the_camera_ray_sensor_noise_leaves_no_bias(walk_frame):
    """A depth camera's noise moves a point along its ray. Matched along the ray, the points
    moved 15 mm away and the same points moved 15 mm nearer land on the surface point they
    came from, their residuals opposite: no bias. Matched from the primitives' axes, on the
    curved surfaces the two do not cancel (the data look outside the body by millimetres on
    average), the bias that held the feet's pitch off by 1-2 degrees."""
    skeleton, pose, points, camera = walk_frame
    ray = (points - camera) / np.linalg.norm(points - camera, axis=1, keepdims=True)
    matcher = SurfaceMatcher(skeleton)

    def residuals(shift, seen_from):
        surface = matcher.match(pose, points + shift * ray, camera=seen_from)
        assert len(surface.bone) == len(points)
        posed = PointKinematics(skeleton, PointSet(surface.bone, surface.offset)).positions(pose)
        return np.einsum("ij,ij->i", surface.normal, posed - surface.target), posed

    away, posed_away = residuals(0.015, camera)
    near, posed_near = residuals(-0.015, camera)
    for posed in (posed_away, posed_near):
        assert np.percentile(np.linalg.norm(posed - points, axis=1), 99) < 1e-3
    np.testing.assert_allclose(away, -near, atol=1e-4)
    assert away.mean() > 0.005  # the points moved into the body: a pull outwards
    from_axes = residuals(0.015, None)[0] + residuals(-0.015, None)[0]
    assert from_axes.mean() < -0.002


def test_the_match_skips_far_primitives_without_changing_a_match(walk_frame):
    """`_match_surface` skips primitives whose bounding sphere is farther than the best match
    so far: every point's primitive must still be the nearest of all of them (by the same ray
    distance, each primitive tried), for points on, off and far from the body, and whichever
    primitive a point tries first (`nearest`, the round before's: here random ones)."""
    from edgemocap.depth_term import _primitive_table, _ray_distance

    skeleton, pose, points, _camera = walk_frame
    rng = np.random.default_rng(3)
    points = np.concatenate([points, points + rng.normal(scale=0.06, size=points.shape),
                             points[:50] + rng.normal(scale=0.4, size=(50, 3))])
    params = DepthTermParams()
    surface = SurfaceMatcher(skeleton, params).match(pose, points)
    prims = BodyModel(skeleton).primitives(pose)
    tried_first = rng.integers(0, len(prims.p0), len(points)).astype(np.int32)
    hinted = SurfaceMatcher(skeleton, params).match(pose, points, tried_first)
    bone_of = BodyModel(skeleton).templates.bone
    table = _primitive_table(prims.p0, prims.p1, prims.radii)
    nearest, kept = [], []
    for j in range(len(points)):
        dist = [_ray_distance(points, j, prims.p0, prims.axes, table, i)
                for i in range(len(prims.p0))]
        if min(dist) <= params.max_distance_m:
            kept.append(j)
            nearest.append(bone_of[int(np.argmin(dist))])
            assert tried_first[j] == np.argmin(dist)  # left the point's primitive
    for match in (surface, hinted):
        np.testing.assert_array_equal(match.target, points[kept])
        np.testing.assert_array_equal(match.bone, nearest)
    np.testing.assert_array_equal(hinted.offset, surface.offset)
    assert 0 < len(points) - len(kept) < 0.1 * len(points)  # some left out, most kept


def test_the_depth_term_finds_a_knee_the_markers_do_not_show(walk_frame):
    """Without the two lower-leg markers (and no prior) nothing tells the solver where the
    shins point: started with both knees bent 20 degrees more, the markers alone leave them
    there; the depth points bring them back (the feet, without a prior or markers, are free to
    turn about the shin, so only the knees are asserted)."""
    skeleton, pose, points, _camera = walk_frame
    solver = PoseSolver(skeleton, params=SolverParams(use_prior=False, use_smooth=False))
    kin = PointKinematics(skeleton, anchor_points(skeleton))
    observed = kin.positions(pose)
    present = np.ones(15, bool)
    present[[PART_INDEX["l_lower_leg"], PART_INDEX["r_lower_leg"]]] = False
    knees = [dof_index("ltibia", "rx"), dof_index("rtibia", "rx")]
    start = pose.copy()
    start[knees] += np.radians(20.0)
    alone = solver.solve(start, observed, present)
    matcher = SurfaceMatcher(skeleton)
    fitted = alone
    for _ in range(4):
        fitted = solver.solve(fitted.pose, observed, present, max_iterations=5,
                              surface=matcher.match(fitted.pose, points))
    err_alone = np.degrees(np.abs(alone.pose[knees] - pose[knees]))
    err_fitted = np.degrees(np.abs(fitted.pose[knees] - pose[knees]))
    assert err_alone.min() > 19.0
    assert err_fitted.max() < 1.0


def test_the_tracker_follows_the_walk_closer_with_the_depth_term():
    """The bundled walk (CMU 02_01, left out of the database) tracked with and without the
    depth term: with it the joint angles and positions are nearer the truth (measured: 4.38
    deg / 26.6 mm without, 2.65 / 12.7 with it)."""
    runs = {on: run_motion(WALK, SUBJECT, max_frames=40, seed=3, motion_name="02/02_01.amc",
                           depth_term=on).summary() for on in (False, True)}
    off, on = runs[False], runs[True]
    print(f"bundled walk, 40 frames: {off['angle_err_deg']:.2f} deg / {off['mpjpe_mm']:.1f} mm "
          f"without the depth term, {on['angle_err_deg']:.2f} / {on['mpjpe_mm']:.1f} with it")
    assert on["tracked_pct"] == off["tracked_pct"] == 100.0
    assert on["angle_err_deg"] < off["angle_err_deg"] - 0.3
    assert on["mpjpe_mm"] < off["mpjpe_mm"] - 3.0


@pytest.mark.parametrize("enabled, prior", [(True, True), (False, True), (True, False)])
def test_while_tracking_the_markers_solve_takes_one_step_before_the_depth_rounds(enabled, prior,
                                                                               monkeypatch):
    """Each frame's solves, in order, as (max_iterations, with depth points): the first frame
    initialises from database candidates solved to convergence, then the depth rounds; a
    tracked frame takes `markers_iterations` linearisations from the last pose, then the
    rounds. Without the depth term, or without the prior (the IK ablation), the markers'
    solve runs to convergence every frame. With the prior the rounds end at the first whose
    solve converged at its first linearisation (`stop_converged`), else after `rounds`; IK
    runs them all. The depth check is off: its restarts are solves of their own."""
    scene = prepare_motion(WALK, SUBJECT, fps=30.0, max_frames=4)
    scene = replace(scene, camera=frame_camera(scene))
    options = TrackerOptions(exclude_motions=("cmu/02/02_01.amc",), use_prior=prior,
                             depth_check=DepthCheckParams(enabled=False))
    options = replace(options, depth_term=replace(options.depth_term, enabled=enabled))
    tracker = Tracker.load(options=options, skeleton=scene.skeleton)
    solve, calls, settled = tracker.estimator.solver.solve, [], []

    def recorded(*args, max_iterations=None, surface=None, **kwargs):
        result = solve(*args, max_iterations=max_iterations, surface=surface, **kwargs)
        calls[-1].append((max_iterations, surface is not None))
        settled.append(result.converged and result.n_iterations == 1)
        return result

    monkeypatch.setattr(tracker.estimator.solver, "solve", recorded)
    intr = scene.camera.intrinsics
    states = []
    for i, (depth, _labels, _truth, t) in enumerate(render_scene(scene, "kinect", seed=2)):
        calls.append([])
        states.append(tracker.process(DepthFrame(depth, intr, i, t)).state)
    assert states == ["init", "ok", "ok", "ok"]
    term = options.depth_term
    n_candidates = tracker.estimator.params.init_candidates
    firsts = [[(None, False)] * n_candidates] + [
        [(term.markers_iterations if enabled and prior else None, False)]] * 3
    n_rounds, i = [], 0
    for frame, first in zip(calls, firsts):
        assert frame[:len(first)] == first
        rounds = frame[len(first):]
        stops = settled[i + len(first):i + len(frame)]
        i += len(frame)
        assert rounds == [(term.iterations, True)] * len(rounds)
        if enabled and prior:
            assert 1 <= len(rounds) <= term.rounds and not any(stops[:-1])
            assert stops[-1] or len(rounds) == term.rounds
        n_rounds.append(len(rounds))
    if enabled and prior:
        assert min(n_rounds) < term.rounds  # the stop fires on some frame
    else:
        assert n_rounds == [term.rounds if enabled else 0] * 4
