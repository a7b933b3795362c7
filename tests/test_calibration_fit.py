import numpy as np
import pytest

from edgemocap.calibration.fit import Actor, fit_actor, load_actor, standing_height
from edgemocap.calibration.skeleton_prior import (
    SYMMETRIC_BONES,
    bundled_skeleton_prior,
    expand_lengths,
    symmetric_lengths,
)
from edgemocap.errors import BadFileError
from edgemocap.markerset import anchor_points
from edgemocap.skeleton.kinematics import PointKinematics
from edgemocap.skeleton.pose import N_DOF
from edgemocap.skeleton.standard import standard_skeleton


def performer(scale, proportions_seed):
    """A performer unlike the standard: scaled, with random proportions within +-6%."""
    std = standard_skeleton()
    rng = np.random.default_rng(proportions_seed)
    s = symmetric_lengths(std) * scale * rng.uniform(0.94, 1.06, len(SYMMETRIC_BONES))
    return std.with_lengths(expand_lengths(s))


def tpose_markers(skel, n_frames, noise, rng, heading=0.4, root=(0.3, 0.0, -2.5)):
    q = np.zeros(N_DOF)
    q[4] = heading
    q[:3] = root
    kin = PointKinematics(skel, anchor_points(skel))
    rest = kin.positions(np.zeros(N_DOF))
    # standing as calibration assumes: the ankles at ANKLE_HEIGHT_FRACTION of the height of
    # the head's top (head end + SCALP_M)
    from edgemocap.calibration.fit import ANKLE_HEIGHT_FRACTION, SCALP_M
    from edgemocap.skeleton.kinematics import forward_kinematics
    fk = forward_kinematics(skel, q)
    ankle = fk.bone_end[skel.index("ltibia"), 1]
    top = fk.bone_end[skel.index("head"), 1] + SCALP_M - ankle  # above the ankle
    standing = top / (1.0 - ANKLE_HEIGHT_FRACTION)
    q[1] = ANKLE_HEIGHT_FRACTION * standing - ankle
    clean = kin.positions(q)
    del rest
    markers = clean[None] + rng.normal(0, noise, (n_frames, 15, 3))
    return markers, np.ones((n_frames, 15), bool), standing


@pytest.mark.parametrize("scale, seed", [(0.9, 1), (1.0, 2), (1.15, 3), (1.25, 4)])
def test_fit_recovers_lengths_from_tpose_markers(scale, seed):
    truth = performer(scale, seed)
    rng = np.random.default_rng(seed)
    markers, present, standing = tpose_markers(truth, 10, 0.01, rng)
    height = standing_height(truth)
    assert height == pytest.approx(standing, abs=1e-9)  # the markers stand as the fit assumes
    fit = fit_actor(standard_skeleton(), bundled_skeleton_prior(), markers, present,
                    measured_height=standing + rng.normal(0, 0.005))
    err = np.abs(fit.skeleton.lengths - truth.lengths)
    main = [truth.index(b) for b in ("lfemur", "ltibia", "lhumerus", "lradius", "lclavicle",
                                     "upperback", "lhipjoint")]
    assert err[main].mean() < 0.02, err[main]
    assert err[main].max() < 0.04
    assert abs(fit.actor.height_m - height) < 0.02
    assert fit.marker_rms_m < 0.03
    assert abs(fit.heading - 0.4) < 0.05


def test_actor_file_round_trip_and_errors(tmp_path):
    truth = performer(1.1, 7)
    markers, present, _ = tpose_markers(truth, 10, 0.005, np.random.default_rng(0))
    fit = fit_actor(standard_skeleton(), bundled_skeleton_prior(), markers, present)
    path = tmp_path / "actor.json"
    fit.actor.save(path)
    back = load_actor(path)
    assert isinstance(back, Actor)
    assert back.bone_lengths["lfemur"] == pytest.approx(fit.actor.bone_lengths["lfemur"], abs=1e-5)
    np.testing.assert_allclose(back.marker_offsets, fit.actor.marker_offsets, atol=1e-5)
    assert back.body_shape(standard_skeleton()) is None  # no radii: the model's own build
    path.write_text('{"format": "something-else"}')
    with pytest.raises(BadFileError, match="edgemocap calibrate"):
        load_actor(path)
    with pytest.raises(BadFileError, match="not found"):
        load_actor(tmp_path / "missing.json")


def test_too_few_parts_is_an_error():
    truth = performer(1.0, 0)
    markers, present, _ = tpose_markers(truth, 10, 0.005, np.random.default_rng(0))
    present[:, :7] = False
    with pytest.raises(ValueError, match="body parts seen"):
        fit_actor(standard_skeleton(), bundled_skeleton_prior(), markers, present)


def test_tpose_detector_on_ideal_markers():
    from edgemocap.calibration.tpose import tpose_problem
    from edgemocap.frames import PART_INDEX, Markers

    skel = standard_skeleton()
    kin = PointKinematics(skel, anchor_points(skel))
    q = np.zeros(N_DOF)
    q[1] = 0.95
    tpose_pts = kin.positions(q)
    ones = np.ones(15, bool)
    assert tpose_problem(Markers(tpose_pts, ones, np.ones(15))) is None
    # arms down: humerus rotated by 80 degrees about the body's forward axis
    from edgemocap.skeleton.pose import dof_index
    arms_down = q.copy()
    arms_down[dof_index("lhumerus", "rz")] = np.radians(-80)
    arms_down[dof_index("rhumerus", "rz")] = np.radians(80)
    problem = tpose_problem(Markers(kin.positions(arms_down), ones, np.ones(15)))
    assert problem is not None and "arms" in problem
    # a forearm not seen is tolerated, a leg is not
    no_forearm = ones.copy()
    no_forearm[PART_INDEX["r_lower_arm"]] = False
    assert tpose_problem(Markers(tpose_pts, no_forearm, np.ones(15))) is None
    no_leg = ones.copy()
    no_leg[PART_INDEX["l_lower_leg"]] = False
    assert "cannot see l_lower_leg" in tpose_problem(Markers(tpose_pts, no_leg, np.ones(15)))


def test_label_boundary_is_a_stump_not_a_percentile():
    from edgemocap.calibration.capture import label_boundary

    rng = np.random.default_rng(0)
    below = rng.uniform(0.0, 0.5, 400)
    above = rng.uniform(0.5, 1.0, 400)
    assert label_boundary(below, above) == pytest.approx(0.5, abs=0.01)
    # 3% of the "above" label found far down the limb: the cut stays
    noisy = np.concatenate([above, rng.uniform(0.0, 0.1, 12)])
    assert label_boundary(below, noisy) == pytest.approx(0.5, abs=0.01)
    assert label_boundary(below, np.array([])) is None


def test_joint_boundaries_heights_and_arm_spans():
    from edgemocap.calibration.capture import BOUNDARY_KINDS, _median_boundaries, joint_boundaries
    from edgemocap.frames import BODY_PARTS

    rng = np.random.default_rng(1)

    def slab(y0, y1, x0=-0.1, x1=0.1, n=200):
        return np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(-0.05, 0.05, n)], 1)

    pts = {p: np.zeros((0, 3)) for p in BODY_PARTS}
    for s, sx in (("l", 1), ("r", -1)):
        pts[f"{s}_lower_leg"] = slab(0.05, 0.5)
        pts[f"{s}_upper_leg"] = slab(0.5, 0.9)
        pts[f"{s}_shoulder"] = slab(1.4, 1.5, *sorted((0.0 * sx, 0.2 * sx)))
        pts[f"{s}_upper_arm"] = slab(1.4, 1.5, *sorted((0.2 * sx, 0.5 * sx)))
        pts[f"{s}_lower_arm"] = slab(1.4, 1.5, *sorted((0.5 * sx, 0.8 * sx)))
    out = joint_boundaries(pts)
    assert out["lfemur"] == pytest.approx(0.5, abs=0.01) and out["rfemur"] == pytest.approx(0.5, abs=0.01)
    # spans count outwards on both sides (the arm axis is +x, towards the performer's left)
    assert out["lhumerus"] == pytest.approx(0.5, abs=0.01) and out["rhumerus"] == pytest.approx(0.5, abs=0.01)
    assert out["lclavicle"] == pytest.approx(0.2, abs=0.01)
    assert "lhipjoint" not in out and "thorax" not in out  # no waist / neck points
    heights, spans = _median_boundaries([out, out], {"femur": 0.02, "humerus": 0.01})
    assert heights["lfemur"] == pytest.approx(out["lfemur"] - 0.02)
    assert spans["lhumerus"] == pytest.approx(out["lhumerus"] - 0.01)
    assert spans["rhumerus"] == pytest.approx(-(out["rhumerus"] - 0.01))  # along +x
    assert set(heights) | set(spans) <= set(BOUNDARY_KINDS)


def _visible_half(rng, half_width, half_depth, length, n=1500, noise=0.003):
    """Points on the camera-facing half of a vertical elliptic cylinder at z = -2.5 m (the
    camera at the origin looks along -z): x across, y up."""
    theta = rng.uniform(-np.pi / 2, np.pi / 2, n)  # the front half (towards +z)
    y = rng.uniform(0.0, length, n)
    pts = np.stack([half_width * np.sin(theta), y, -2.5 + half_depth * np.cos(theta)], axis=1)
    return pts + rng.normal(0, noise, pts.shape)


def test_cylinder_fits_on_the_visible_half():
    from edgemocap.calibration.cylinders import fit_cylinder, fit_elliptic_cylinder

    rng = np.random.default_rng(3)
    limb = fit_cylinder(_visible_half(rng, 0.05, 0.05, 0.40), rng)
    assert limb.radius == pytest.approx(0.05, abs=0.006)
    assert abs(limb.direction[1]) > 0.99 and limb.length == pytest.approx(0.40, abs=0.03)
    torso = fit_elliptic_cylinder(_visible_half(rng, 0.16, 0.11, 0.50), view=np.array([0, 0, -1.0]))
    assert torso.half_width == pytest.approx(0.16, abs=0.01)
    assert torso.half_depth == pytest.approx(0.11, abs=0.03)  # only the front is seen
    assert torso.centre[2] == pytest.approx(-2.5, abs=0.03) and torso.length == pytest.approx(0.5, abs=0.04)
    assert fit_cylinder(np.zeros((5, 3)), rng) is None
    assert fit_elliptic_cylinder(np.zeros((5, 3)), np.array([0, 0, -1.0])) is None


def test_the_fast_torso_fit_finds_the_scipy_fit():
    """`fit_elliptic_cylinder(fast=True)` (the tracker's girth estimate) against scipy's
    least_squares on the visible front of an elliptic torso with noise and stray points."""
    from edgemocap.calibration.cylinders import fit_elliptic_cylinder

    rng = np.random.default_rng(5)
    for half_width, half_depth in ((0.14, 0.10), (0.19, 0.13)):
        angle = rng.uniform(-1.3, 1.3, 300)
        height = rng.uniform(-0.35, 0.35, 300)  # taller than wide: the axis is the long one
        points = np.stack([half_width * np.sin(angle), height,
                           3.0 - half_depth * np.cos(angle)], axis=1)
        points += rng.normal(0.0, 0.004, points.shape)
        points[:10] += rng.normal(0.0, 0.05, (10, 3))
        view = np.array([0.0, 0.0, 1.0])
        slow = fit_elliptic_cylinder(points, view)
        fast = fit_elliptic_cylinder(points, view, fast=True)
        assert abs(fast.half_width - slow.half_width) < 0.01 * slow.half_width
        assert abs(fast.half_width - half_width) < 0.01
        assert abs(fast.half_depth - slow.half_depth) < 0.05 * slow.half_depth
