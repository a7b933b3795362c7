"""The depth check: a tracked pose rendered and compared with the depth image, and the
tracker's restart when the pose is turned round. Uses only files inside the package, but for
one case from a CMU motion, which skips without ../shared/mocap."""

from dataclasses import replace
from importlib import resources
from itertools import islice
from pathlib import Path

import numpy as np
import pytest
from early_depth_term import early_options, sparse_depth_term
from shared_data import CMU, require_shared

import edgemocap.tracker as tracker_module
from edgemocap.body.model import BodyModel
from edgemocap.body.render import Camera, Renderer, Room
from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.depth_check import DepthCheck, DepthCheckParams, disagreement, restart_markers
from edgemocap.errors import ConfigError
from edgemocap.evaluation import frame_camera, room_around, turning
from edgemocap.frames import PART_INDEX, DepthFrame, Markers
from edgemocap.markerset import LEGS_EXCHANGED
from edgemocap.prior import transform_root
from edgemocap.skeleton.joints import JOINT_NAMES, joint_positions
from edgemocap.tracker import Tracker, TrackerOptions

DATA = Path(str(resources.files("edgemocap") / "data"))
WALK, SUBJECT = DATA / "demo_walk.amc", DATA / "demo_subject.asf"


def naive_disagreement(depth, mask, model_depth, step, clip):
    seen = mask[::step, ::step][:model_depth.shape[0], :model_depth.shape[1]]
    z = depth[::step, ::step][:model_depth.shape[0], :model_depth.shape[1]]
    body = model_depth > 0
    cost = np.where(body & seen, np.minimum(np.abs(z - model_depth), clip),
                    np.where(body | seen, clip, 0.0))
    union = (body | seen).sum()
    return cost.sum() / union if union else clip


def test_disagreement_matches_a_numpy_reference():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 4.0, (48, 64)).astype(np.float32)
    mask = rng.random((48, 64)) < 0.4
    for step in (1, 3, 4):
        h, w = (48 + step - 1) // step, (64 + step - 1) // step
        model = np.where(rng.random((h, w)) < 0.5, rng.uniform(1.0, 4.0, (h, w)), 0.0)
        model = model.astype(np.float32)
        np.testing.assert_allclose(disagreement(depth, mask, model, step, 0.1),
                                   naive_disagreement(depth, mask, model, step, 0.1), rtol=1e-5)
    # nothing on either side: the cap, not a division by zero
    assert disagreement(depth, np.zeros_like(mask), np.zeros((12, 16), np.float32), 4,
                        0.1) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="reaches outside"):
        disagreement(depth, mask, np.zeros((20, 16), np.float32), 4, 0.1)


def test_params_are_checked():
    with pytest.raises(ConfigError, match="gain"):
        DepthCheckParams(gain=1.5)
    with pytest.raises(ConfigError, match="downscale"):
        DepthCheckParams(downscale=0)
    with pytest.raises(ConfigError, match="leg_swap_every"):
        DepthCheckParams(leg_swap_every=-1)
    with pytest.raises(ConfigError, match="leg_swap_gate"):
        DepthCheckParams(leg_swap_gate=-0.5)


@pytest.fixture(scope="module")
def walk_scene():
    scene = prepare_motion(WALK, SUBJECT, fps=30.0, max_frames=30)
    return replace(scene, camera=frame_camera(scene))


def turned_round(pose):
    """The pose turned 180 degrees about the vertical through its root."""
    root = np.array([pose[0], 0.0, pose[2]])
    return transform_root(pose, np.pi, root - np.array([-root[0], 0.0, -root[2]]))


def test_a_turned_round_pose_disagrees_with_the_depth_image(walk_scene):
    """The pose a frame was rendered from agrees with it (the same body model: under a cm, the
    silhouettes' sampled edges), the same pose turned round does not."""
    camera = walk_scene.camera
    body = BodyModel(walk_scene.skeleton)
    pose = walk_scene.poses[10]
    depth, labels = Renderer(camera, Room.empty()).render(body.primitives(pose))
    check = DepthCheck(walk_scene.skeleton, camera.intrinsics)
    right = check.score(pose, depth, labels > 0, camera.world_from_camera)
    wrong = check.score(turned_round(pose), depth, labels > 0, camera.world_from_camera)
    assert right < 0.01
    assert wrong > 0.04
    # the camera moved (another world frame): the same pose in it no longer fits
    moved = Camera(camera.intrinsics, camera.world_from_camera @ _shift(0.3))
    assert check.score(pose, depth, labels > 0, moved.world_from_camera) > 0.03


def _shift(dx):
    t = np.eye(4)
    t[0, 3] = dx
    return t


def _walk_tracker(walk_scene, **depth_check):
    """A tracker of the walk's skeleton, the walk left out, with these `DepthCheckParams`."""
    options = TrackerOptions(exclude_motions=("cmu/02/02_01.amc",),
                             depth_check=DepthCheckParams(**depth_check))
    return Tracker.load(options=options, skeleton=walk_scene.skeleton)


def test_a_pose_tracked_turned_round_is_restarted(walk_scene):
    """The estimator is put on a turned-round pose mid-stream (the failure of a walker who
    entered the view side-on): without the depth check the next frames stay turned round;
    with it the tracker restarts from the markers and follows the walk again (measured:
    223 mm median over the 18 frames after without the check, 11 mm with it, one restart;
    221 and 29 mm before the depth term, `edgemocap.depth_term`)."""
    frames = list(render_scene(walk_scene, "kinect", seed=5))
    intr = walk_scene.camera.intrinsics

    def run(check: bool):
        tracker = _walk_tracker(walk_scene, enabled=check)
        errors = []
        for i, (depth, _labels, truth, t) in enumerate(frames):
            if i == 12:  # two turned-round poses as the history: tracking goes on from them
                state = tracker.estimator.save_state()
                history = [turned_round(p) for p in state.history]
                headings = [float(np.angle(np.exp(1j * (h + np.pi)))) for h in state.headings]
                tracker.estimator.load_state(state._replace(
                    history=history, headings=headings, predicted=None, last_pose=history[-1]))
            result = tracker.process(DepthFrame(depth, intr, i, t))
            if i >= 12:
                errors.append(np.mean([np.linalg.norm(np.subtract(result.joints[n],
                                                                  truth["joints"][n]))
                                       for n in JOINT_NAMES]) if result.ok else np.nan)
        return np.array(errors), tracker.depth_restarts

    unchecked, restarts_off = run(False)
    checked, restarts_on = run(True)
    print(f"turned round at frame 12: {1000 * np.nanmedian(unchecked):.0f} mm without the "
          f"check, {1000 * np.nanmedian(checked):.0f} mm with it ({restarts_on} restarts)")
    assert restarts_off == 0 and restarts_on >= 1
    assert np.nanmedian(unchecked) > 0.15  # metres: turned round for good (tracked: 0.03)
    assert np.nanmedian(checked) < 0.08


def tracked_errors(tracker, frames, intrinsics, joints=JOINT_NAMES) -> np.ndarray:
    """Per rendered frame the mean error of `joints` as `tracker` tracks them (m, NaN lost)."""
    errors = []
    for i, (depth, _labels, truth, t) in enumerate(frames):
        result = tracker.process(DepthFrame(depth, intrinsics, i, t))
        errors.append(np.mean([np.linalg.norm(np.subtract(result.joints[n], truth["joints"][n]))
                               for n in joints]) if result.ok else np.nan)
    return np.array(errors)


def with_the_first_restarts_only(run, monkeypatch, n: int):
    """(error, restarts kept) of `run()` with every restart of `restart_markers`, then the
    error of `run()` again with only its first `n` (the tracker module's name patched)."""
    restarted, kept = run()
    monkeypatch.setattr(tracker_module, "restart_markers", lambda m: restart_markers(m)[:n])
    fewer, _ = run()
    return restarted, kept, fewer


class _LegsLabelledSwapped(Tracker):
    """A tracker whose markers have the two legs exchanged on the first `frames` frames: a
    forest giving a side-on performer's near leg the far leg's side, as on entering the view
    (held-out walk 02_01 crossing the room)."""

    frames = 12

    def _markers_of(self, labelled, timings):
        obs = super()._markers_of(labelled, timings)
        if labelled.frame.index < self.frames and obs.markers_world is not None:
            obs = replace(obs, markers_world=obs.markers_world.reordered(LEGS_EXCHANGED),
                          markers_camera=obs.markers_camera.reordered(LEGS_EXCHANGED))
        return obs


def test_legs_labelled_the_wrong_way_round_side_on_are_restarted(walk_scene, monkeypatch):
    """Side-on (the walk turned by -90 deg, `evaluation.turning`), the legs' markers exchanged for
    12 frames: the depth check's fourth restart, the legs exchanged back, follows the walk;
    with only the first three restarts the pose goes wrong for most of them (measured, frames
    1-11: 25 mm mean with it, 49 mm without; 16 and 57 before the depth points were matched
    along the camera's rays, 30 and 86 with the depth term's 240 points and 2 rounds; 89
    without it before the fifth restart)."""
    scene = turning(walk_scene, 0.0, -90.0)
    frames = list(render_scene(scene, "kinect", seed=5))[:12]
    intr = scene.camera.intrinsics
    options = TrackerOptions(exclude_motions=("cmu/02/02_01.amc",))

    def run():
        tracker = _LegsLabelledSwapped.load(options=options, skeleton=scene.skeleton)
        return tracked_errors(tracker, frames, intr)[1:], tracker.depth_restarts

    restarted, kept, three_only = with_the_first_restarts_only(run, monkeypatch, 3)
    print(f"legs exchanged: {1000 * np.nanmean(restarted):.0f} mm with the fourth restart "
          f"({kept} kept), {1000 * np.nanmean(three_only):.0f} mm without")
    assert kept >= 1
    assert np.nanmean(restarted) < 0.05
    assert np.nanmean(three_only) > 1.6 * np.nanmean(restarted)


def test_arms_labelled_wrong_side_on_are_restarted_without_their_markers(monkeypatch):
    """Tuning motion 127_31 (a run ducking under something) crossing the room, as `edgemocap
    eval --travel` renders it: side-on the forest puts the left forearm's marker on the right
    forearm and the right one's 33-48 cm off, next to where the last pose had it, for 30
    frames. The depth check's fifth restart, without the arm markers, brings the right hand
    back; with the first four it stays off (measured, frames 28-57: 98 mm mean with it, three
    restarts kept; 399 mm without, none). That was with the depth term's 240 points, 2 rounds
    and weight 320 and the solver weights smoothness 1, prior 20, markers 1.25
    (`early_depth_term`; 91 mm, 3 kept, against 393 now), kept here for the case (with
    smoothness 8 and that term: 68 against 80 mm, the case gone); the tracker shipped (960
    points, weight 1080, up to 10 rounds, smoothness 8, prior 10, markers 0.5) holds the arm by
    itself (with the first four restarts only 13 mm; 18 at depth weight 480 and markers 1.25,
    26 at prior 20 too, 30 at smoothness 1 too, 33 with 5 rounds of 3), which the last run
    checks. The early configuration runs without the limb segments (`edgemocap.limb_segments`),
    which also hold the arm: with them, 74 mm with the fifth restart, 70 without (without them
105 and 404 mm, four restarts kept); as shipped, with them, 16 mm (13 before them). The case
    needs the CMU motion (../shared/mocap)."""
    amc = require_shared(CMU / "127" / "127_31.amc")
    asf = require_shared(CMU / "127" / "127.asf")
    scene = prepare_motion(amc, asf, fps=30.0, max_frames=120)  # framed as eval frames it
    scene = replace(scene, camera=frame_camera(scene, min_depth=2.6))
    frames = list(islice(render_scene(scene, "kinect", room_around(scene), seed=0), 60))
    shipped = TrackerOptions(exclude_motions=("cmu/127/127_31.amc",))
    sparse = early_options(replace(shipped, depth_term=sparse_depth_term(240),
                                   limb_segments=False))

    def run(options=sparse):
        tracker = Tracker.load(options=options, skeleton=scene.skeleton)
        errors = tracked_errors(tracker, frames, scene.camera.intrinsics, ("rhand",))
        return np.nanmean(errors[28:58]), tracker.depth_restarts

    restarted, kept, four_only = with_the_first_restarts_only(run, monkeypatch, 4)
    dense_four_only, _ = run(shipped)  # restart_markers still patched to the first four
    print(f"127_31, 240 depth points: right hand {1000 * restarted:.0f} mm with the fifth "
          f"restart ({kept} kept), {1000 * four_only:.0f} mm without; as shipped, without it: "
          f"{1000 * dense_four_only:.0f} mm")
    assert kept >= 1
    assert restarted < 0.2 and four_only > 2 * restarted
    assert dense_four_only < 0.1


def test_the_restarts_are_the_markers_five_ways():
    rng = np.random.default_rng(1)
    markers = Markers(rng.normal(size=(15, 3)), np.ones(15, bool), np.ones(15))
    candidates = restart_markers(markers)
    assert [swapped for _, swapped in candidates] == [False, True, False, False, False]
    without_arms = candidates[4][0]
    arms = [PART_INDEX[s + p] for s in ("l_", "r_") for p in ("upper_arm", "lower_arm")]
    assert not without_arms.present[arms].any() and without_arms.present.sum() == 11
    np.testing.assert_array_equal(without_arms.positions, markers.positions)


def test_the_leg_swap_probe_runs_on_schedule_and_leaves_a_good_pose_alone(walk_scene):
    """Every `leg_swap_every` checked frames the tracker restarts from the frame's markers with
    the lower legs exchanged; on a walk tracked right that candidate fits the depth worse, is
    dropped, and the estimator goes on exactly as without the probe (its state restored).
    With the gate (`leg_swap_gate`) the candidate is made without the depth rounds and, not
    promising here, never redone with them; without it, with them at once. Then the depth
    rounds can bring the exchanged legs back themselves (up to ten rounds: measured, frame 19's
    candidate disagreed 20% less than the tracked pose and was kept, 1.7 and 1.3 deg from the
    poses without the probe on frames 19 and 20, mean over the DoFs, 2.08 -> 1.92 and 2.40 ->
    3.12 deg from the truth): a pose kept so must have each foot on its own side."""
    frames = list(render_scene(walk_scene, "kinect", seed=5))[:21]
    intr = walk_scene.camera.intrinsics

    def run(every: int, gate: float = DepthCheckParams().leg_swap_gate):
        tracker = _walk_tracker(walk_scene, leg_swap_every=every, leg_swap_gate=gate)
        restart = tracker.estimator.restart
        probes = []

        def recorded(markers, swapped=False, depth_points=None, init_candidates=None):
            probes.append((frame_index, np.asarray(markers.positions).copy(), swapped,
                           init_candidates, depth_points is not None))
            return restart(markers, swapped, depth_points, init_candidates)

        tracker.estimator.restart = recorded
        poses, observed = [], []
        for frame_index, (depth, _labels, _truth, t) in enumerate(frames):
            result = tracker.process(DepthFrame(depth, intr, frame_index, t))
            poses.append(result.pose)
            observed.append(tracker.last_observation.markers_world.positions.copy())
        return np.array(poses), probes, observed, tracker.depth_restarts

    plain, no_probes, _, _ = run(0)
    probed, probes, observed, kept = run(5)
    assert no_probes == []
    # frame 0 initialises; checks 5, 10, 15, 20 fall on frames 4, 9, 14, 19
    assert [p[0] for p in probes] == [4, 9, 14, 19]
    left, right = PART_INDEX["l_lower_leg"], PART_INDEX["r_lower_leg"]
    for frame, positions, swapped, starts, with_depth in probes:
        assert not swapped and starts == 1  # from the best database match alone
        assert not with_depth  # the gate's candidate, no depth rounds
        np.testing.assert_array_equal(positions[left], observed[frame][right])
        np.testing.assert_array_equal(positions[right], observed[frame][left])
        others = np.setdiff1d(np.arange(len(positions)), [left, right])
        np.testing.assert_array_equal(positions[others], observed[frame][others])
    assert kept == 0
    np.testing.assert_array_equal(probed, plain)
    ungated, ungated_probes, _, ungated_kept = run(5, gate=0.0)
    assert [(p[0], p[4]) for p in ungated_probes] == [(4, True), (9, True), (14, True),
                                                      (19, True)]
    assert ungated_kept <= 1
    if ungated_kept == 0:
        np.testing.assert_array_equal(ungated, plain)
    # each foot where the run without the probe has it, not where it has the other one
    feet = [JOINT_NAMES.index(f) for f in ("lfoot", "rfoot")]
    at = joint_positions(walk_scene.skeleton, ungated)[:, feet]
    plain_at = joint_positions(walk_scene.skeleton, plain)[:, feet]
    same = np.linalg.norm(at - plain_at, axis=2).max(axis=1)
    other = np.linalg.norm(at - plain_at[:, ::-1], axis=2).max(axis=1)
    assert (same < 0.5 * other).all()  # measured: at most 7.8 cm, the other foot 60 cm there
