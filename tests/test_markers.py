import numpy as np
import pytest
from reference_markers import markers as ref_markers
from reference_scenes import living_room
from sklearn.cluster import MeanShift

from edgemocap import markers as markers_mod
from edgemocap.errors import ConfigError
from edgemocap.frames import PART_INDEX, CameraIntrinsics, Markers
from edgemocap.markers import PUSH_BACK_M, MarkerParams, find_markers, markers_from_points

INTR = CameraIntrinsics(320, 240, 262.5, 262.5, 159.5, 119.5)


@pytest.fixture(scope="module")
def scene():
    markers_mod.warmup()
    sc = living_room(INTR, second_person=False, arm_abduction_deg=(50, 10), elbow_deg=(40, 0))
    depth, labels = sc.render(noise_m=0.003)
    labels[labels > 15] = 0
    return sc, depth, labels


def _soft_probs(labels, rows, cols, seed):
    """One-hot truth blurred with noise and some mass on a random wrong part."""
    rng = np.random.default_rng(seed)
    n = rows.size
    probs = rng.dirichlet(np.full(15, 0.3), n).astype(np.float32) * 0.4
    probs[np.arange(n), labels[rows, cols] - 1] += 0.6
    return probs


def _cloud(depth, rows, cols, stride=1):
    pts = INTR.back_project(rows, cols, depth[rows, cols])
    z = pts[:, 2]
    return pts, z * z * stride**2 / (INTR.fx * INTR.fy)


@pytest.mark.parametrize("push_back", [True, False])
def test_matches_numpy_reference(scene, push_back):
    _, depth, labels = scene
    rows, cols = np.nonzero(labels > 0)
    probs = _soft_probs(labels, rows, cols, 0)
    params = MarkerParams(push_back=push_back, n_seeds=2)
    got = find_markers(rows, cols, probs, depth, INTR, params=params)
    pts, area = _cloud(depth, rows, cols)
    pos, present, conf = ref_markers(pts, probs, area, params)
    np.testing.assert_array_equal(got.present, present)
    np.testing.assert_allclose(got.positions, pos, atol=1e-9)
    np.testing.assert_allclose(got.confidence, conf, rtol=1e-9)
    # tracking: seeded from the previous markers (moved a little)
    prev = Markers(got.positions + 0.02, got.present, got.confidence)
    got2 = find_markers(rows, cols, probs, depth, INTR, previous=prev, params=params)
    pos2, _present2, conf2 = ref_markers(pts, probs, area, params, previous=prev)
    np.testing.assert_allclose(got2.positions, pos2, atol=1e-9)
    np.testing.assert_allclose(got2.confidence, conf2, rtol=1e-9)


def test_markers_near_the_body_parts(scene):
    sc, depth, labels = scene
    rows, cols = np.nonzero(labels > 0)
    probs = np.zeros((rows.size, 15), np.float32)
    probs[np.arange(rows.size), labels[rows, cols] - 1] = 1.0
    mk = find_markers(rows[::2], cols[::2], probs[::2], depth, INTR, stride=1)
    assert mk.present.all() and np.all(mk.confidence > 0)
    cam_from_world = np.linalg.inv(sc.camera.world_from_camera())
    head_world = next(c for c, r, lab in sc.spheres if lab == PART_INDEX["head"] + 1)
    head = cam_from_world[:3, :3] @ head_world + cam_from_world[:3, 3]
    # the surface mode pushed back by ~the head radius lands near the sphere's centre
    assert np.linalg.norm(mk.positions[PART_INDEX["head"]] - head) < 0.03
    no_push = find_markers(rows[::2], cols[::2], probs[::2], depth, INTR,
                           params=MarkerParams(push_back=False))
    shift = mk.positions - no_push.positions
    np.testing.assert_allclose(np.linalg.norm(shift, axis=1), PUSH_BACK_M, rtol=1e-9)
    ray = no_push.positions / np.linalg.norm(no_push.positions, axis=1, keepdims=True)
    np.testing.assert_allclose(shift, ray * PUSH_BACK_M[:, None], atol=1e-12)  # along the ray


def test_missing_parts():
    rng = np.random.default_rng(3)
    pts = rng.normal([0.0, 0.0, 2.5], 0.03, (400, 3))
    probs = np.zeros((400, 15), np.float32)
    probs[:, 0] = 1.0  # head everywhere
    probs[:3, 1] = 1.0  # 3 neck pixels: fewer than min_points
    probs[:, 2] = 0.05  # below prob_threshold
    area = np.full(400, 1e-5)  # 400 px x 1e-5 m^2 = 0.004 m^2 of head
    mk = markers_from_points(pts, probs, area)
    assert mk.present[0] and not mk.present[1:].any()
    assert np.all(np.isnan(mk.positions[1:])) and np.all(mk.confidence[1:] == 0)
    tiny = markers_from_points(pts, probs, np.full(400, 1e-6))  # 0.0004 m^2: too little support
    assert not tiny.present[0]
    empty = markers_from_points(np.zeros((0, 3)), np.zeros((0, 15), np.float32), np.zeros(0))
    assert not empty.present.any() and empty.positions.shape == (15, 3)


def test_weak_lower_legs_are_dropped_only_without_a_floor_in_view():
    """A thin strip of 'lower leg' (a cut-off thigh's lower edge, as the forest labels it in a
    close-up) is reported missing when the frame shows no floor; a whole lower leg is not, and
    with the floor in view neither is dropped."""
    rng = np.random.default_rng(5)
    leg, strip = PART_INDEX["l_lower_leg"], PART_INDEX["r_lower_leg"]
    whole = rng.normal([0.1, 0.3, 2.5], [0.05, 0.15, 0.02], (600, 3))  # ~0.018 m^2 of shin
    thin = rng.normal([-0.1, 0.1, 2.5], [0.05, 0.01, 0.02], (100, 3))  # ~0.003 m^2
    pts = np.concatenate([whole, thin])
    probs = np.zeros((pts.shape[0], 15), np.float32)
    probs[:600, leg] = 1.0
    probs[600:, strip] = 1.0
    area = np.full(pts.shape[0], 3e-5)
    in_view = markers_from_points(pts, probs, area)
    assert in_view.present[leg] and in_view.present[strip]
    threshold = MarkerParams().no_floor_min_confidence_m2
    assert in_view.confidence[strip] < threshold[strip] < in_view.confidence[leg]
    no_floor = markers_from_points(pts, probs, area, floor_in_view=False)
    assert no_floor.present[leg] and not no_floor.present[strip]
    assert np.isnan(no_floor.positions[strip]).all() and no_floor.confidence[strip] == 0
    np.testing.assert_array_equal(no_floor.positions[leg], in_view.positions[leg])


def test_single_cluster_agrees_with_sklearn_meanshift():
    rng = np.random.default_rng(4)
    centre = np.array([0.1, -0.2, 2.6])
    main = rng.normal(centre, 0.025, (1500, 3))
    outliers = rng.normal(centre + [0.3, 0.0, 0.0], 0.02, (300, 3))  # a weaker second mode
    pts = np.concatenate([main, outliers])
    probs = np.zeros((pts.shape[0], 15), np.float32)
    probs[:, PART_INDEX["torso"]] = 1.0
    params = MarkerParams(push_back=False, max_iterations=100, tolerance_m=1e-6, n_seeds=3)
    mk = markers_from_points(pts, probs, np.full(pts.shape[0], 1e-4), params=params)
    ms = MeanShift(bandwidth=0.08).fit(pts)
    strongest = ms.cluster_centers_[0]  # sklearn sorts modes by population
    np.testing.assert_allclose(mk.positions[PART_INDEX["torso"]], strongest, atol=0.006)
    np.testing.assert_allclose(mk.positions[PART_INDEX["torso"]], centre, atol=0.006)


def test_params_and_inputs_are_checked(scene):
    with pytest.raises(ConfigError, match="bandwidth_m"):
        MarkerParams(bandwidth_m=(0.1,) * 3)
    with pytest.raises(ConfigError, match="prob_threshold"):
        MarkerParams(prob_threshold=-0.1)
    _, depth, _ = scene
    with pytest.raises(ValueError, match="outside"):
        find_markers(np.array([1000]), np.array([0]), np.zeros((1, 15), np.float32), depth, INTR)
    with pytest.raises(ValueError, match="points"):
        markers_from_points(np.zeros((2, 3)), np.zeros((3, 15), np.float32), np.zeros(2))


def test_votes_move_each_point_before_mean_shift(scene):
    """With votes, part k's mean-shift runs over each point plus its vote for k (pushed back
    along its ray where it has none) and the mode is not pushed back again: the reference on
    those moved points without push-back, part by part. Parts `params.votes` leaves out keep
    the surface mode and its push-back."""
    _, depth, labels = scene
    rows, cols = np.nonzero(labels > 0)
    probs = _soft_probs(labels, rows, cols, 3)
    rng = np.random.default_rng(4)
    votes = rng.uniform(-0.1, 0.1, (rows.size, 15, 3)).astype(np.float32)
    votes[rng.random((rows.size, 15)) < 0.3] = np.nan
    use = np.ones(15, bool)
    use[PART_INDEX["torso"]] = False
    params = MarkerParams(n_seeds=1, votes=tuple(use))
    pts, area = _cloud(depth, rows, cols)
    ray = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    plain = find_markers(rows, cols, probs, depth, INTR, params=params)
    got = find_markers(rows, cols, probs, depth, INTR, params=params, votes=votes)
    prev = Markers(got.positions + 0.02, got.present, got.confidence)
    got2 = find_markers(rows, cols, probs, depth, INTR, previous=prev, params=params, votes=votes)
    flat = MarkerParams(n_seeds=1, push_back=False)
    for k in range(15):
        if not use[k]:
            np.testing.assert_array_equal(got.positions[k], plain.positions[k])
            continue
        moved = pts + np.where(np.isnan(votes[:, k]), PUSH_BACK_M[k] * ray, votes[:, k])
        pos, present, conf = ref_markers(moved, probs, area, flat)
        assert got.present[k] == present[k]
        np.testing.assert_allclose(got.positions[k], pos[k], atol=1e-6)
        np.testing.assert_allclose(got.confidence[k], conf[k], rtol=1e-6)
        pos2, _, _ = ref_markers(moved, probs, area, flat, previous=prev)
        np.testing.assert_allclose(got2.positions[k], pos2[k], atol=1e-6)
    assert np.nanmax(np.abs(got.positions - plain.positions)) > 0.01  # the votes did move them
    with pytest.raises(ValueError, match="votes"):
        find_markers(rows, cols, probs, depth, INTR, votes=votes[:-1])
    with pytest.raises(ConfigError, match="votes"):
        MarkerParams(votes=(True,) * 14)
