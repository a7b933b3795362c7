"""Tracking a held-out CMU motion through KNN + local prior + LM (noisy, partly missing markers)."""

import numpy as np
import pytest
from mocap_fixtures import HELD_OUT, database, motion, require_cmu, subject

from edgemocap.frames import PART_INDEX, Markers
from edgemocap.markerset import anchor_points, sole_points
from edgemocap.pose_estimator import EstimatorParams, PoseEstimator
from edgemocap.skeleton.kinematics import PointKinematics
from edgemocap.solver import SolverParams


@pytest.fixture(scope="module")
def setup():
    require_cmu()
    _, sk = subject()
    db_poses, _ = database(step=2)
    truth = motion(HELD_OUT, 4)[:60]
    anchors = PointKinematics(sk, anchor_points(sk)).positions(truth)
    return sk, db_poses, truth, anchors


def _frames(anchors, seed, noise=0.015, n_missing=2):
    rng = np.random.default_rng(seed)
    for a in anchors:
        pos = a + rng.normal(scale=noise, size=a.shape)
        present = np.ones(15, dtype=bool)
        present[rng.choice(15, n_missing, replace=False)] = False
        pos[~present] = np.nan
        yield Markers(pos, present, present.astype(float))


def _track(est, anchors, truth, seed=0):
    kin = PointKinematics(est.skeleton, anchor_points(est.skeleton))
    angle_err, marker_err, iters, states = [], [], [], []
    for f, m in enumerate(_frames(anchors, seed)):
        r = est.estimate(m)
        states.append(r.state)
        iters.append(r.n_iterations)
        assert set(r.timings_ms) == {"knn", "prior", "solve"}
        if r.ok:
            angle_err.append(np.degrees(np.abs(r.pose[6:] - truth[f, 6:])).mean())
            marker_err.append(np.linalg.norm(kin.positions(r.pose) - anchors[f], axis=1).mean())
    return np.mean(angle_err), np.mean(marker_err), np.mean(iters[1:]), states


def test_tracks_held_out_motion(setup):
    sk, db_poses, truth, anchors = setup
    est = PoseEstimator(sk, db_poses)
    est.warmup()
    angle, marker, iters, states = _track(est, anchors, truth)
    assert states[0] == "init" and states.count("ok") == len(states) - 1
    assert angle < 6.0, angle  # degrees, mean over the 30 body angles (4.2 measured)
    assert marker < 0.03, marker  # metres, mean anchor error against the true anchors
    assert iters <= 6.0, iters
    ik = PoseEstimator(sk, db_poses, params=EstimatorParams(
        solver=SolverParams(use_prior=False, use_smooth=False)))
    ik_angle, _, _, _ = _track(ik, anchors, truth)
    assert angle < ik_angle  # the prior and smoothness terms help (paper, Fig. 9)



def test_floor_contacts_stay_an_option(setup):
    """Off by default (`EstimatorParams.floor_contacts`); switched on, the solver fits the two
    sole points after the 15 anchors, and a stream tracks as before (no floor points given:
    no foot is in contact, so the soles are left out frame by frame)."""
    sk, db_poses, truth, anchors = setup
    assert not EstimatorParams().floor_contacts
    assert PoseEstimator(sk, db_poses).solver.points.bone.shape[0] == 15
    est = PoseEstimator(sk, db_poses, params=EstimatorParams(floor_contacts=True))
    assert est.solver.points.bone.shape[0] == 17
    angle, marker, _, states = _track(est, anchors, truth)
    assert states.count("ok") == len(states) - 1
    assert angle < 6.0 and marker < 0.03, (angle, marker)


def test_loss_test_reads_the_markers_not_the_soles(setup):
    """With the floor contacts on, two well-fitted sole points must not hide a loss: the
    median residual is over the 15 markers. Eight of them thrown 0.3-0.6 m off, both feet
    over floor points: the 15 markers' median is 0.41 m here, the 17 fitted points' 0.08."""
    sk, db_poses, truth, anchors = setup
    est = PoseEstimator(sk, db_poses, params=EstimatorParams(floor_contacts=True))
    soles = PointKinematics(sk, sole_points(sk))
    rng = np.random.default_rng(3)
    for f in range(3):
        noisy = Markers(anchors[f] + rng.normal(scale=0.015, size=(15, 3)), np.ones(15, bool),
                        np.ones(15))
        floor = soles.positions(truth[f]).repeat(est.params.contacts.min_points, axis=0)
        assert est.estimate(noisy, floor).ok
    rng = np.random.default_rng(0)
    thrown = anchors[3] + rng.normal(scale=0.015, size=(15, 3))
    bad = rng.choice(15, 8, replace=False)
    away = rng.normal(size=(8, 3))
    thrown[bad] += away / np.linalg.norm(away, axis=1, keepdims=True) * rng.uniform(0.3, 0.6,
                                                                                    (8, 1))
    floor = soles.positions(truth[3]).repeat(est.params.contacts.min_points, axis=0)
    r = est.estimate(Markers(thrown, np.ones(15, bool), np.ones(15)), floor)
    assert r.state == "lost" and r.residual_m > est.params.lost_residual_m, r.residual_m


def test_lost_and_recovery(setup):
    sk, db_poses, _, anchors = setup
    est = PoseEstimator(sk, db_poses)
    frames = list(_frames(anchors[:6], 1))
    assert est.estimate(frames[0]).state == "init"
    assert est.estimate(frames[1]).state == "ok"
    few = Markers(frames[2].positions, np.arange(15) < 5, frames[2].confidence)
    lost = est.estimate(few)
    assert not lost.ok and lost.state == "lost"
    assert np.isfinite(lost.pose).all()  # the last good pose is reported
    scatter = anchors[3].mean(axis=0) + np.random.default_rng(2).uniform(-1, 1, size=(15, 3))
    far = Markers(scatter, np.ones(15, bool), np.ones(15))  # no body looks like this
    assert est.estimate(far).state == "lost"
    again = est.estimate(frames[4])
    assert again.ok and again.state == "init"
    est.reset()
    assert est.estimate(frames[5]).state == "init"


def _dispatchers():
    import numba

    from edgemocap import knn, prior, solver
    from edgemocap.skeleton import kinematics

    out = {}
    for mod in (knn, prior, solver, kinematics):
        for name, obj in vars(mod).items():
            if isinstance(obj, numba.core.registry.CPUDispatcher):
                out[f"{mod.__name__}.{name}"] = obj
    return out


def test_warmup_compiles_every_kernel(setup):
    """After warmup(), tracking (init, ok with smoothness, lost, re-init) compiles nothing."""
    sk, db_poses, _, anchors = setup
    est = PoseEstimator(sk, db_poses)
    est.warmup()
    before = {name: len(d.signatures) for name, d in _dispatchers().items()}
    frames = list(_frames(anchors[:5], 3))
    states = [est.estimate(m).state for m in frames[:4]]
    few = Markers(frames[4].positions, np.arange(15) < 5, frames[4].confidence)
    states.append(est.estimate(few).state)
    states.append(est.estimate(frames[4]).state)
    assert states == ["init", "ok", "ok", "ok", "lost", "init"]
    after = {name: len(d.signatures) for name, d in _dispatchers().items()}
    assert after == before


def test_one_blob_labelled_both_sides_keeps_the_side_the_pose_predicts():
    from edgemocap.frames import BODY_PARTS
    from edgemocap.pose_estimator import LATERAL_PAIRS, drop_duplicate_sides

    assert len(LATERAL_PAIRS) == 6
    rng = np.random.default_rng(0)
    predicted = rng.normal(size=(15, 3))
    positions = predicted + 0.01
    present = np.ones(15, bool)
    l_leg, r_leg = BODY_PARTS.index("l_lower_leg"), BODY_PARTS.index("r_lower_leg")
    # both lower-leg markers on the right leg's blob, 3 cm apart
    positions[l_leg] = predicted[r_leg] + [0.03, 0, 0]
    positions[r_leg] = predicted[r_leg]
    ok, dropped = drop_duplicate_sides(positions, present, predicted, duplicate_m=0.06)
    assert dropped == 1 and not ok[l_leg] and ok[r_leg] and ok.sum() == 14
    assert present.all()  # the input is not modified
    # 10 cm apart: two limbs, both kept
    positions[l_leg] = predicted[r_leg] + [0.10, 0, 0]
    ok, dropped = drop_duplicate_sides(positions, present, predicted, duplicate_m=0.06)
    assert dropped == 0 and ok.all()


def test_labels_mirrored_when_the_other_side_fits_the_last_pose():
    from edgemocap.pose_estimator import MIRRORED, labels_mirrored

    rng = np.random.default_rng(1)
    predicted = rng.normal(scale=0.3, size=(15, 3))
    present = np.ones(15, bool)
    noisy = predicted + rng.normal(scale=0.02, size=(15, 3))
    assert not labels_mirrored(noisy, present, predicted)
    assert labels_mirrored(noisy[MIRRORED], present, predicted)
    # only central parts seen: nothing to decide on
    central = MIRRORED == np.arange(15)
    assert not labels_mirrored(noisy[MIRRORED], central, predicted)


def test_a_performer_turning_their_back_is_followed_through_mirrored_labels(setup):
    """The held-out walk turned in place at 90 deg/s; while the back faces the camera (+Z),
    the markers come mirrored, left labelled right, as the forest gives them (front and back
    look alike in depth). The mirror check follows the turn; without it the tracker takes the
    mirrored markers at their word and turns the body the wrong way, and loses frames (the
    markers it believes fit no pose near the last one: 1 frame of 60 at the smoothness weight
    8, 5 since the markers' weight 0.5), each new start swapped by the first-frame check
    (`init_mirror_ratio`) alone: without the mirror check a frame is swapped only there."""
    from edgemocap.pose_estimator import MIRRORED
    from edgemocap.posedb import apply_heading, canonicalise
    from edgemocap.prior import heading

    sk, db_poses, truth, _ = setup
    canonical, head, root_xz = canonicalise(truth)
    t = np.arange(len(truth)) / 30.0
    turned = apply_heading(canonical, np.radians(90.0) * t, root_xz)
    anchors = PointKinematics(sk, anchor_points(sk)).positions(turned)
    facing_away = np.cos(heading(turned)) < 0
    assert 15 < facing_away.sum() < len(truth) - 15

    def joint_error(check):
        est = PoseEstimator(sk, db_poses, params=EstimatorParams(mirror_check=check))
        rng = np.random.default_rng(2)
        errors, swaps, restarts, lost = [], 0, 0, True
        for f, a in enumerate(anchors):
            pos = a + rng.normal(scale=0.01, size=a.shape)
            if facing_away[f]:
                pos = pos[MIRRORED]
            r = est.estimate(Markers(pos, np.ones(15, bool), np.ones(15)))
            assert r.ok or not check
            restarts += lost and r.ok  # the first frame, or the first after a lost one
            lost = not r.ok
            if not r.ok:
                continue
            swaps += r.mirrored
            errors.append(np.linalg.norm(est.solver.positions(r.pose)[:15] - a, axis=1).mean())
        return np.mean(errors), swaps, restarts

    checked, swaps, _ = joint_error(True)
    unchecked, no_swaps, starts = joint_error(False)
    print(f"marker error {1000 * checked:.0f} mm with the mirror check ({swaps} frames swapped), "
          f"{1000 * unchecked:.0f} mm without ({no_swaps} swapped, {starts} starts)")
    assert no_swaps <= starts and swaps >= 0.8 * facing_away.sum()
    assert checked < 0.04 and checked < 0.5 * unchecked


def test_a_first_frame_seen_from_behind_is_initialised_facing_away(setup):
    """At the first frame there is no last pose to un-mirror by: the held-out walk turned 180
    deg with its markers mirrored (a back labelled as a front) starts from the swapped set's
    database match, turned away; the same walk facing the camera, labelled right, is not
    swapped. Every frame of the walk is a first frame here (the estimator is reset)."""
    from edgemocap.pose_estimator import MIRRORED
    from edgemocap.posedb import apply_heading, canonicalise
    from edgemocap.prior import heading

    sk, db_poses, truth, anchors = setup
    canonical, head, root_xz = canonicalise(truth)
    away = apply_heading(canonical, head + np.pi, root_xz)
    away_anchors = PointKinematics(sk, anchor_points(sk)).positions(away)
    est = PoseEstimator(sk, db_poses)
    rng = np.random.default_rng(3)
    frames = range(0, len(truth), 6)

    def first_frame(a):
        est.reset()
        return est.estimate(Markers(a + rng.normal(scale=0.01, size=a.shape),
                                    np.ones(15, bool), np.ones(15)))

    facing_away = [first_frame(away_anchors[f][MIRRORED]) for f in frames]
    facing = [first_frame(anchors[f]) for f in frames]
    turned = np.array([np.cos(heading(r.pose) - heading(away[f]))
                       for r, f in zip(facing_away, frames)]).ravel()
    assert all(r.ok and r.state == "init" for r in facing_away + facing)
    assert sum(r.mirrored for r in facing_away) >= 0.8 * len(frames)
    assert np.mean(turned > 0.7) >= 0.8  # the estimate faces the way the performer does
    assert not any(r.mirrored for r in facing)


def test_predicted_limbs_run_through_the_solver_points_of_the_last_pose(setup):
    """`predicted_limbs`: the lower leg from the upper-leg anchor through the lower-leg anchor
    to the sole; the lower arm ends at the hand (the hand bone's far end)."""
    from edgemocap.limb_sides import LIMBS
    from edgemocap.skeleton.kinematics import forward_kinematics

    sk, db_poses, truth, anchors = setup
    est = PoseEstimator(sk, db_poses)
    assert est.predicted_limbs() is None and est.predicted_heading() is None
    for a in anchors[:3]:
        est.estimate(Markers(a, np.ones(15, bool), np.ones(15)))
    limbs = est.predicted_limbs()
    assert limbs.shape == (len(LIMBS), 2, 3, 3)
    pose = est._history[-1]
    # the 15 anchors, then the 2 soles (posed apart: the solver fits them only with the floor
    # contacts, off by default)
    points = np.concatenate([est.solver.positions(pose),
                             PointKinematics(sk, sole_points(sk)).positions(pose)])
    lower_leg = limbs[LIMBS.index("lower_leg")]
    np.testing.assert_allclose(lower_leg[0], points[[PART_INDEX["l_upper_leg"],
                                                     PART_INDEX["l_lower_leg"], 15]], atol=1e-9)
    np.testing.assert_allclose(lower_leg[1], points[[PART_INDEX["r_upper_leg"],
                                                     PART_INDEX["r_lower_leg"], 16]], atol=1e-9)
    hand_ends = forward_kinematics(sk, pose).bone_end.reshape(-1, 3)[
        [sk.index("lhand"), sk.index("rhand")]]
    arm = limbs[LIMBS.index("lower_arm")]
    np.testing.assert_allclose(arm[:, 1], points[[PART_INDEX["l_lower_arm"],
                                                  PART_INDEX["r_lower_arm"]]], atol=1e-9)
    np.testing.assert_allclose(arm[:, 2], hand_ends, atol=1e-9)
    assert np.isfinite(est.predicted_heading())


def test_predicted_segments_run_through_the_limbs_joints_of_the_last_pose(setup):
    """`predicted_segments`: per leg hip, knee, ankle and the toes' end; per arm shoulder,
    elbow, wrist and the hand point of `predicted_limbs`."""
    from edgemocap.limb_segments import CHAINS
    from edgemocap.limb_sides import LIMBS
    from edgemocap.skeleton.kinematics import forward_kinematics

    sk, db_poses, truth, anchors = setup
    est = PoseEstimator(sk, db_poses)
    assert est.predicted_segments() is None
    for a in anchors[:3]:
        est.estimate(Markers(a, np.ones(15, bool), np.ones(15)))
    joints = est.predicted_segments()
    assert joints.shape == (len(CHAINS), 2, 4, 3)
    fk = forward_kinematics(sk, est._history[-1])
    start, end = fk.bone_start.reshape(-1, 3), fk.bone_end.reshape(-1, 3)
    for s, side in enumerate("lr"):
        leg = [start[sk.index(side + b)] for b in ("femur", "tibia", "foot")]
        np.testing.assert_allclose(joints[0, s], leg + [end[sk.index(side + "toes")]],
                                   atol=1e-9)
        arm = [start[sk.index(side + b)] for b in ("humerus", "radius", "wrist")]
        np.testing.assert_allclose(joints[1, s, :3], arm, atol=1e-9)
    hands = est.predicted_limbs()[LIMBS.index("lower_arm"), :, 2]
    np.testing.assert_allclose(joints[1, :, 3], hands, atol=1e-9)


def test_far_markers_are_left_out_only_when_few():
    from edgemocap.pose_estimator import drop_far_markers

    rng = np.random.default_rng(3)
    predicted = rng.normal(scale=0.3, size=(15, 3))
    positions = predicted + rng.normal(scale=0.01, size=(15, 3))
    present = np.ones(15, bool)
    present[0] = False
    positions[[3, 13]] += [0.6, 0.0, 0.0]
    ok, n = drop_far_markers(positions, present, predicted, 0.25, max_far=4)
    assert n == 2 and not ok[3] and not ok[13] and ok.sum() == 12
    assert present.sum() == 14  # the input is not modified
    positions[[4, 5, 6, 7]] += 0.5  # six far: the last pose is what is off, all kept
    ok, n = drop_far_markers(positions, present, predicted, 0.25, max_far=4)
    assert n == 0 and np.array_equal(ok, present)


def test_far_leg_markers_are_left_out_once_the_performer_is_in_view(setup):
    """The forest's worst mistake (a kick's shin labelled as other parts): both lower-leg
    markers 60 cm in front of the body for 8 frames. With the performer in view the gate
    leaves them out; with the performer just walking in (frames_in_view below
    `marker_gate_in_view`) they are used, and skew the KNN's rigid alignment. Measured: mean
    anchor error over those frames 17 mm gated, 48 mm not (60 cm sideways or up: 17 / 20 mm,
    the solver's Lorentzian ignores them either way); with the smoothness weight 8 (1 then),
    whose constant-velocity pull resists the far markers by itself in part, 16 / 33 mm."""
    sk, db_poses, truth, anchors = setup
    kin = PointKinematics(sk, anchor_points(sk))
    legs = [13, 14]

    def run(frames_in_view):
        est = PoseEstimator(sk, db_poses)
        errors, far = [], []
        for f, m in enumerate(_frames(anchors[:28], 4, n_missing=0)):
            if f >= 20:
                pos = m.positions.copy()
                pos[legs] += [0.0, 0.0, 0.6]  # forward (+z: the database's facing)
                m = Markers(pos, m.present, m.confidence)
            r = est.estimate(m, frames_in_view=frames_in_view)
            if f >= 20:
                assert r.ok
                errors.append(np.linalg.norm(kin.positions(r.pose) - anchors[f], axis=1).mean())
                far.append(r.far_markers)
        return float(np.mean(errors)), far

    gated, far = run(frames_in_view=100)
    used, none = run(frames_in_view=EstimatorParams().marker_gate_in_view - 1)
    print(f"anchor error over the 8 frames: gated {1000 * gated:.0f} mm, used {1000 * used:.0f} mm")
    assert far == [2] * 8 and none == [0] * 8
    assert gated < 0.02 and gated < 0.6 * used


def test_five_far_markers_at_once_are_still_left_out(setup):
    """A spinning kick's raised leg labelled arm and shoulder: five markers 60 cm off at once
    for 8 frames. Up to `marker_gate_max` (6) far markers are left out, so the pose stays on
    the walk; with the first choice of 4 all five are kept and pull it off (measured: mean
    anchor error 20 mm gated, 81 mm kept; with the prior's weight 10, 20 and 115 mm: kept, the
    five pull the pose so far in four frames that only three are far from it after, and those
    three are left out)."""
    sk, db_poses, truth, anchors = setup
    kin = PointKinematics(sk, anchor_points(sk))
    wrong = [PART_INDEX[p] for p in ("l_shoulder", "l_upper_arm", "l_lower_arm",
                                     "l_lower_leg", "r_lower_leg")]

    def run(params):
        est = PoseEstimator(sk, db_poses, params=params)
        errors, far = [], []
        for f, m in enumerate(_frames(anchors[:28], 4, n_missing=0)):
            if f >= 20:
                pos = m.positions.copy()
                pos[wrong] += [0.0, 0.3, 0.52]  # up and forward, 60 cm
                m = Markers(pos, m.present, m.confidence)
            r = est.estimate(m, frames_in_view=100)
            if f >= 20:
                errors.append(np.linalg.norm(kin.positions(r.pose) - anchors[f], axis=1).mean()
                              if r.ok else np.inf)
                far.append(r.far_markers)
        return float(np.mean(errors)), far

    gated, far = run(EstimatorParams())
    kept, none = run(EstimatorParams(marker_gate_max=4))
    print(f"five far markers: anchor error {1000 * gated:.0f} mm gated, {1000 * kept:.0f} mm kept"
          f" (far markers left out with 4: {none})")
    assert far == [5] * 8 and none[:4] == [0] * 4
    assert gated < 0.025 and gated < 0.5 * kept


def test_lower_legs_labelled_the_other_way_round_are_exchanged_back():
    """Seen side-on the two lower legs look alike: where they pass each other their labels can
    flip, the tracked pose follows, and the limb sides (`edgemocap.limb_sides`) then label the
    pixels by that pose, so the flip stays as the legs part (a held-out walk crossing the
    room: 15 frames up to 17 cm off). The bundled walk turned side-on: its lower-leg markers
    flipped on the frame the legs pass, then given the sides the last pose predicts. The
    pose follows one flipped frame at the solver weights of that time (smoothness 1, prior
    20: `early_depth_term`); at the shipped smoothness 8 it does not (13 mm at most off over
    the next five frames), so the case is made at the early weights and the shipped ones are
    checked to leave the legs where they are."""
    from importlib import resources

    from early_depth_term import early_params

    from edgemocap.body.scene import prepare_motion
    from edgemocap.frames import PART_INDEX
    from edgemocap.posedb import load_pose_database

    data = resources.files("edgemocap") / "data"
    scene = prepare_motion(data / "demo_walk.amc", data / "demo_subject.asf", fps=30.0,
                           max_frames=60)
    sk, walk = scene.skeleton, scene.poses[~scene.tpose]
    db = load_pose_database()
    db_poses = db.poses[np.asarray(db.motions)[db.motion_id] != "cmu/02/02_01.amc"]
    side_on = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # 90 deg about y
    kin = PointKinematics(sk, anchor_points(sk))
    anchors = kin.positions(walk) @ side_on.T
    legs = [PART_INDEX["l_lower_leg"], PART_INDEX["r_lower_leg"]]
    apart = np.linalg.norm(anchors[:, legs[0]] - anchors[:, legs[1]], axis=1)
    cross = 12 + int(np.argmin(apart[12:40]))  # the legs pass each other
    assert apart[cross] < 0.15 and apart[cross + 6] > 0.3

    def track(ratio, params=early_params):
        est = PoseEstimator(sk, db_poses, params=params(EstimatorParams(leg_swap_ratio=ratio)))
        rng = np.random.default_rng(3)
        errors, exchanged, pose = [], [], None
        for f in range(cross + 14):
            pos = anchors[f] + rng.normal(scale=0.01, size=(15, 3))
            if f == cross:
                pos[legs] = pos[legs[::-1]]
            elif f > cross:  # the sides the last pose predicts
                predicted = kin.positions(pose)[legs]
                if (np.linalg.norm(pos[legs[::-1]] - predicted, axis=1).sum()
                        < np.linalg.norm(pos[legs] - predicted, axis=1).sum()):
                    pos[legs] = pos[legs[::-1]]
            r = est.estimate(Markers(pos, np.ones(15, bool), np.ones(15)), frames_in_view=f + 1)
            assert r.ok
            pose = r.pose
            exchanged.append(r.legs_exchanged)
            errors.append(np.linalg.norm(kin.positions(pose)[legs] - anchors[f, legs],
                                         axis=1).mean())
        return np.array(errors), np.array(exchanged)

    off_errors, off_exchanged = track(0.0)
    assert not off_exchanged.any() and off_errors[cross:cross + 5].min() > 0.08  # followed
    errors, exchanged = track(EstimatorParams().leg_swap_ratio)
    assert exchanged[cross] and exchanged.sum() <= 2
    assert errors.max() < 0.05, errors.round(3)
    errors, _ = track(EstimatorParams().leg_swap_ratio, lambda p: p)  # as shipped
    assert errors.max() < 0.05, errors.round(3)
