"""Upper or lower limb part from the tracked pose (`edgemocap.limb_segments`)."""

import numpy as np
import pytest

from edgemocap.forest.kernel import PartProbabilities
from edgemocap.frames import N_PARTS, PART_INDEX, CameraIntrinsics
from edgemocap.limb_segments import CHAINS, LimbSegmentParams, assign_limb_segments

THIGH_L, SHIN_L = PART_INDEX["l_upper_leg"], PART_INDEX["l_lower_leg"]
THIGH_R, SHIN_R = PART_INDEX["r_upper_leg"], PART_INDEX["r_lower_leg"]
ARM_L, FOREARM_L = PART_INDEX["l_upper_arm"], PART_INDEX["l_lower_arm"]
# 1 pixel = 2 cm at the 2 m depth of every pixel below; row and column 50 are y = 0 and x = 0
INTRINSICS = CameraIntrinsics(100, 100, 100.0, 100.0, 50.0, 50.0)
DEPTH = np.full((100, 100), 2.0, np.float32)


def _joints(x_left=-0.2, x_right=0.2, arm_x=(-0.6, 0.6)):
    """Predicted joints, camera frame (y down): each leg a vertical line from the hip
    (y = -0.8 m) through the knee (-0.4) and ankle (0.0) to the toe end (0.1 m forward, towards
    the camera); each arm a horizontal line out from the shoulder."""
    legs = [[[x, -0.8, 2.0], [x, -0.4, 2.0], [x, 0.0, 2.0], [x, 0.0, 1.9]]
            for x in (x_left, x_right)]
    arms = [[[x0, -1.2, 2.0], [x0 + s * 0.3, -1.2, 2.0], [x0 + s * 0.55, -1.2, 2.0],
             [x0 + s * 0.65, -1.2, 2.0]] for x0, s in zip(arm_x, (-1, 1))]
    return np.array([legs, arms])


def _pixels(rows, cols, p_upper=0.3, p_lower=0.5, parts=(THIGH_L, SHIN_L)):
    rows, cols = np.broadcast_arrays(np.asarray(rows, np.int32), np.asarray(cols, np.int32))
    probs = np.zeros((rows.size, N_PARTS), np.float32)
    probs[:, parts[0]], probs[:, parts[1]] = p_upper, p_lower
    probs[:, PART_INDEX["torso"]] = 0.1
    return PartProbabilities(rows.copy(), cols.copy(), probs, 4)


def test_a_leg_pixel_clearly_on_the_thigh_or_shin_gets_that_part():
    # 8 cm beside the left leg's line (column 36, x = -0.28): mid-thigh (row 20, y = -0.6),
    # mid-shin (row 40), at the knee (row 30) and 2 cm above it (row 29: inside the 4 cm margin)
    parts = _pixels([20, 40, 30, 29], 36)
    moved = assign_limb_segments(parts, DEPTH, INTRINSICS, _joints())
    p = parts.probs
    assert p[0, THIGH_L] == pytest.approx(0.8) and p[0, SHIN_L] == 0.0
    assert p[1, SHIN_L] == pytest.approx(0.8) and p[1, THIGH_L] == 0.0
    np.testing.assert_allclose(p[2:, [THIGH_L, SHIN_L]], [[0.3, 0.5], [0.3, 0.5]])
    np.testing.assert_allclose(p[:, PART_INDEX["torso"]], 0.1)  # other parts untouched
    assert moved == pytest.approx(0.5 + 0.3)


def test_the_foot_counts_as_the_lower_leg_and_far_pixels_stay():
    # the toe end's pixel (row 50, y = 0) on the right leg; one 30 cm out (beyond reach 0.2 m)
    parts = _pixels([50], 60, parts=(THIGH_R, SHIN_R))
    assign_limb_segments(parts, DEPTH, INTRINSICS, _joints())
    assert parts.probs[0, SHIN_R] == pytest.approx(0.8)
    far = _pixels([20], 75, parts=(THIGH_R, SHIN_R))
    assert assign_limb_segments(far, DEPTH, INTRINSICS, _joints()) == 0.0
    wide = LimbSegmentParams(reach_m=0.5)
    assert assign_limb_segments(far, DEPTH, INTRINSICS, _joints(), params=wide) > 0.0


def test_the_arms_too_and_each_side_by_its_own_limb():
    # two left-arm pixels at y = -0.08 m (row 46): x = -0.76 (column 12) and x = -1.0
    # (column 0); the predicted arms are held at y = -1.2, out of reach
    parts = _pixels([46, 46], [12, 0], parts=(ARM_L, FOREARM_L))
    assert assign_limb_segments(parts, DEPTH, INTRINSICS, _joints()) == 0.0
    # the arms lowered to the pixels' height: the left shoulder at x = -0.6, elbow -0.9,
    # wrist -1.15
    joints = _joints()
    joints[1, :, :, 1] = -0.08
    assert assign_limb_segments(parts, DEPTH, INTRINSICS, joints) > 0.0
    assert parts.probs[0, ARM_L] == pytest.approx(0.8)  # on the upper arm
    assert parts.probs[1, FOREARM_L] == pytest.approx(0.8)  # on the forearm
    # a left-thigh pixel is judged by the left leg only: the right leg there changes nothing
    thigh = _pixels([20], 36)
    assign_limb_segments(thigh, DEPTH, INTRINSICS, _joints(x_right=-0.28))
    assert thigh.probs[0, THIGH_L] == pytest.approx(0.8)


def test_bad_joints_are_refused():
    with pytest.raises(ValueError, match=rf"\({len(CHAINS)}, 2, 4, 3\)"):
        assign_limb_segments(_pixels([20], 36), DEPTH, INTRINSICS, np.zeros((2, 2, 3, 3)))
