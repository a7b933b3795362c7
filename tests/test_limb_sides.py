"""Left/right limb labels from the tracked pose (`edgemocap.limb_sides`)."""

import math

import numpy as np
import pytest

from edgemocap.forest.kernel import PartProbabilities
from edgemocap.frames import N_PARTS, PART_INDEX, CameraIntrinsics
from edgemocap.limb_sides import LIMBS, LimbSideParams, assign_limb_sides, turned_away

LEFT, RIGHT = PART_INDEX["l_lower_leg"], PART_INDEX["r_lower_leg"]
ARM_L, ARM_R = PART_INDEX["l_upper_arm"], PART_INDEX["r_upper_arm"]
THIGH_L, THIGH_R = PART_INDEX["l_upper_leg"], PART_INDEX["r_upper_leg"]
# 1 pixel = 2 cm at the 2 m depth of every pixel below; column 50 is x = 0
INTRINSICS = CameraIntrinsics(100, 100, 100.0, 100.0, 50.0, 50.0)
DEPTH = np.full((100, 100), 2.0, np.float32)


def _limbs(x_left, x_right):
    """Predicted limbs, camera frame (y down), each a vertical line: for the lower legs the
    upper-leg anchor, lower-leg anchor and sole; every other limb the same lines (only the
    sides matter here)."""
    side = np.array([[[x, -0.5, 2.0], [x, 0.0, 2.0], [x, 0.4, 2.0]] for x in (x_left, x_right)])
    return np.repeat(side[None], len(LIMBS), axis=0)


def _pixels(cols, row=50, p_left=0.3, p_right=0.5, parts=(LEFT, RIGHT)):
    cols = np.asarray(cols, np.int32)
    probs = np.zeros((len(cols), N_PARTS), np.float32)
    probs[:, parts[0]], probs[:, parts[1]] = p_left, p_right
    probs[:, PART_INDEX["torso"]] = 0.1
    return PartProbabilities(np.full(len(cols), row, np.int32), cols, probs, 4)


def test_a_pixel_on_one_predicted_leg_gets_that_sides_lower_leg_probability():
    # left leg at x = -0.2 m (column 40), right at +0.2 m (column 60)
    parts = _pixels([40, 60, 50, 49])
    moved = assign_limb_sides(parts, DEPTH, INTRINSICS, _limbs(-0.2, 0.2))
    p = parts.probs
    assert p[0, LEFT] == pytest.approx(0.8) and p[0, RIGHT] == 0.0  # on the left leg
    assert p[1, RIGHT] == pytest.approx(0.8) and p[1, LEFT] == 0.0  # on the right leg
    # midway (and 2 cm off midway: inside the 10 cm margin) the forest's labels stand
    np.testing.assert_allclose(p[2:, [LEFT, RIGHT]], [[0.3, 0.5], [0.3, 0.5]])
    np.testing.assert_allclose(p[:, PART_INDEX["torso"]], 0.1)  # other parts untouched
    assert moved == pytest.approx(0.5 + 0.3)


def test_legs_close_together_or_far_away_leave_the_labels_alone():
    # predicted legs 8 cm apart: no pixel is 10 cm nearer one than the other
    parts = _pixels([46, 48, 50, 52, 54])
    assert assign_limb_sides(parts, DEPTH, INTRINSICS, _limbs(-0.04, 0.04)) == 0.0
    # a pixel 40 cm beside the left leg (beyond reach 0.25 m) stays as it was
    parts = _pixels([10])
    assert assign_limb_sides(parts, DEPTH, INTRINSICS, _limbs(-0.4, 0.4)) == 0.0
    wide = LimbSideParams(margin_m=0.1, reach_m=0.5)
    assert assign_limb_sides(parts, DEPTH, INTRINSICS, _limbs(-0.4, 0.4), params=wide) > 0.0


def test_the_predicted_foot_segment_counts_too():
    # a pixel at the left sole (y = 0.4 m: row 70): 40 cm below the lower-leg anchor, out of
    # reach of the upper segment, on the lower one
    parts = _pixels([40], row=70)
    assign_limb_sides(parts, DEPTH, INTRINSICS, _limbs(-0.2, 0.2))
    assert parts.probs[0, LEFT] == pytest.approx(0.8)


def test_the_other_limbs_only_when_the_performer_is_turned_away():
    # an upper-arm pixel on the predicted left arm: left as the forest gave it while the
    # performer faces the camera, moved to the left when they are turned away
    parts = _pixels([40], parts=(ARM_L, ARM_R))
    assert assign_limb_sides(parts, DEPTH, INTRINSICS, _limbs(-0.2, 0.2)) == 0.0
    assert assign_limb_sides(parts, DEPTH, INTRINSICS, _limbs(-0.2, 0.2), all_limbs=True) > 0
    assert parts.probs[0, ARM_L] == pytest.approx(0.8) and parts.probs[0, ARM_R] == 0.0
    # turned away: beyond 60 deg from facing the camera, either way round
    assert not turned_away(0.0) and not turned_away(math.radians(55))
    assert turned_away(math.radians(65)) and turned_away(math.radians(-120))
    assert turned_away(math.pi)


def test_the_upper_legs_on_every_frame_too_with_the_legs_margin():
    # left leg at x = -0.2 m (column 40), right at +0.2 m (column 60); column 47 is 12 cm
    # nearer the left (beyond the 10 cm margin), column 48 8 cm (inside it)
    parts = _pixels([40, 60, 47, 48], parts=(THIGH_L, THIGH_R))
    assert assign_limb_sides(parts, DEPTH, INTRINSICS, _limbs(-0.2, 0.2)) > 0
    p = parts.probs
    assert p[0, THIGH_L] == pytest.approx(0.8) and p[0, THIGH_R] == 0.0
    assert p[1, THIGH_R] == pytest.approx(0.8) and p[1, THIGH_L] == 0.0
    assert p[2, THIGH_L] == pytest.approx(0.8)
    np.testing.assert_allclose(p[3, [THIGH_L, THIGH_R]], [0.3, 0.5])
    # turned away they take the other limbs' narrower margin (5 cm), the lower legs keep 10
    thighs = _pixels([48], parts=(THIGH_L, THIGH_R))
    assign_limb_sides(thighs, DEPTH, INTRINSICS, _limbs(-0.2, 0.2), all_limbs=True)
    assert thighs.probs[0, THIGH_L] == pytest.approx(0.8)
    shins = _pixels([48])
    assert assign_limb_sides(shins, DEPTH, INTRINSICS, _limbs(-0.2, 0.2), all_limbs=True) == 0.0


def test_bad_limb_points_are_refused():
    with pytest.raises(ValueError, match=r"\(6, 2, 3, 3\)"):
        assign_limb_sides(_pixels([40]), DEPTH, INTRINSICS, np.zeros((2, 3, 3)))
