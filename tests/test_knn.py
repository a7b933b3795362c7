"""KNN search against the full NumPy computation + sort of tests/reference_knn.py."""

import numpy as np
import pytest
from reference_knn import knn_reference

from edgemocap.knn import knn_search, marker_distances, prepare_database, with_markers
from edgemocap.markerset import anchor_points
from edgemocap.skeleton.kinematics import PointKinematics
from edgemocap.skeleton.pose import N_DOF
from edgemocap.skeleton.standard import standard_skeleton


def _ry(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@pytest.fixture(scope="module")
def database():
    """Markers of 1500 body poses (no heading) on the standard skeleton: 30 random poses and
    small variations of each, so that near neighbours exist as in a real database."""
    rng = np.random.default_rng(7)
    sk = standard_skeleton()
    base = np.zeros((30, N_DOF))
    base[:, 1] = 0.9 + rng.normal(scale=0.03, size=30)
    base[:, 3:6] = rng.normal(scale=0.1, size=(30, 3))
    base[:, 6:] = rng.normal(scale=0.35, size=(30, 30))
    poses = base[rng.integers(0, 30, size=1500)] + rng.normal(scale=0.04, size=(1500, N_DOF))
    markers = PointKinematics(sk, anchor_points(sk)).positions(poses)
    return markers.astype(np.float32), poses.astype(np.float32)


def _observe(markers, n, rng, yaw=2.4, shift=(1.5, 0.05, -3.0), noise=0.01):
    obs = markers[n].astype(np.float64) @ _ry(yaw).T + np.asarray(shift)
    return obs + rng.normal(scale=noise, size=obs.shape)


# the last case leaves fewer present markers than the scan's leading ones (knn.N_LEAD)
@pytest.mark.parametrize("missing", [(), (0, 6, 13), (1, 2, 3, 4, 5, 6, 7, 8), tuple(range(11))])
@pytest.mark.parametrize("smooth", [False, True, "heading"])
def test_topk_matches_full_sort(database, missing, smooth):
    markers, poses = database
    rng = np.random.default_rng(len(missing) + 10 * bool(smooth))
    obs = _observe(markers, 321, rng)
    present = np.ones(15, dtype=bool)
    present[list(missing)] = False
    obs[~present] = np.nan
    prev = (poses[320, 6:].astype(float), poses[319, 6:].astype(float)) if smooth else (None, None)
    # the observed yaw is 2.4 rad; a predicted heading 1 rad away reorders the near matches
    heading = 1.4 if smooth == "heading" else None
    ref_idx, ref_d, ref_yaw, ref_t = knn_reference(markers, poses[:, 6:], obs, present, *prev,
                                                   k=30, heading=heading)
    stats = {}
    got = knn_search(markers, poses, obs, present, *prev, k=30, stats=stats, heading=heading)
    np.testing.assert_array_equal(got.indices, ref_idx)
    np.testing.assert_allclose(got.distances, ref_d, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got.yaw, ref_yaw, atol=1e-5)
    np.testing.assert_allclose(got.translation, ref_t, atol=1e-5)
    assert np.all(np.diff(got.distances) >= 0)
    assert stats["n_exact"] <= markers.shape[0]


def test_heading_term_prefers_matches_turned_like_the_last_poses(database):
    """Two database poses that fit the markers equally, one turned 180 deg (a pose and its
    copy rotated by pi give the same markers under the other alignment): the predicted
    heading picks the one turned like the last poses."""
    markers, poses = database
    rng = np.random.default_rng(5)
    turned = (markers[100].astype(np.float64) @ _ry(np.pi).T).astype(np.float32)
    db_markers = np.concatenate([markers[:200], turned[None]])
    db_angles = np.concatenate([poses[:200], poses[100:101]])
    obs = _observe(db_markers, 100, rng, yaw=0.3, noise=0.0)
    present = np.ones(15, dtype=bool)
    prev = (poses[100, 6:].astype(float), poses[100, 6:].astype(float))
    for heading, winner in ((0.3, 100), (0.3 + np.pi, 200)):
        got = knn_search(db_markers, db_angles, obs, present, *prev, k=2, heading=heading)
        assert got.indices[0] == winner
        ref = knn_reference(db_markers, db_angles[:, 6:], obs, present, *prev, k=2,
                            heading=heading)
        np.testing.assert_array_equal(got.indices, ref[0])


def test_markers_placed_anew_give_the_database_built_from_them(database):
    """A build switch mid-stream (`PoseEstimator.set_build`) keeps the angle layouts and
    replaces the markers: the result must be the database `prepare_database` builds."""
    markers, poses = database
    db = prepare_database(markers, poses)
    moved = markers + np.random.default_rng(5).normal(scale=0.03, size=markers.shape)
    switched, fresh = with_markers(db, moved), prepare_database(moved, poses)
    for name in ("markers_soa", "markers_aos", "centroids", "angles", "angle_basis",
                 "angle_proj"):
        np.testing.assert_array_equal(getattr(switched, name), getattr(fresh, name), name)
    obs = _observe(moved, 42, np.random.default_rng(1))
    present = np.ones(15, dtype=bool)
    np.testing.assert_array_equal(knn_search(switched, None, obs, present, k=10).indices,
                                  knn_search(fresh, None, obs, present, k=10).indices)
    with pytest.raises(ValueError, match="1500 poses"):
        with_markers(db, moved[:100])
    with pytest.raises(ValueError, match="finite"):
        with_markers(db, np.where(np.arange(15)[None, :, None] == 3, np.nan, moved))


def test_marker_distances_are_the_search_s_markers_term(database):
    markers, poses = database
    db = prepare_database(markers, poses)
    obs = _observe(markers, 300, np.random.default_rng(2))
    present = np.ones(15, dtype=bool)
    present[[2, 9]] = False
    found = knn_search(db, None, obs, present, k=12, beta=0.0)
    rows = found.indices[::-1]
    np.testing.assert_allclose(marker_distances(db, obs, present, rows), found.distances[::-1],
                               rtol=1e-9)
    # the smoothness term is left out: the search with it ranks by more than the markers
    smooth = knn_search(db, None, obs, present, poses[10], poses[11], k=12)
    assert np.all(marker_distances(db, obs, present, smooth.indices)
                  <= smooth.distances + 1e-12)
    with pytest.raises(ValueError, match="2 present"):
        marker_distances(db, obs, np.eye(15, dtype=bool)[0], rows)


def test_seed_and_blocks_do_not_change_result(database):
    markers, poses = database
    rng = np.random.default_rng(3)
    obs = _observe(markers, 77, rng)
    present = np.ones(15, dtype=bool)
    db = prepare_database(markers, poses)
    base = knn_search(db, None, obs, present, k=20)
    off = knn_search(db, None, obs, present, k=20, seed=np.arange(0, 1500, 7))
    np.testing.assert_array_equal(off.indices, base.indices)
    stats = {}
    seeded = knn_search(db, None, obs, present, k=20, seed=base.indices[::-1], stats=stats)
    np.testing.assert_array_equal(seeded.indices, base.indices)
    # repeated seeds count once: five rows given 10 times each would otherwise make their
    # distances the 20th best of the sample and cut the threshold below the true 20th
    repeated = np.concatenate([np.repeat(base.indices[:5], 10), [-3, 10**6, 0, 0]])
    np.testing.assert_array_equal(knn_search(db, None, obs, present, k=20, seed=repeated).indices,
                                  base.indices)
    for blocks in (1, 3, 17):
        for parallel in (False, True):
            np.testing.assert_array_equal(knn_search(db, None, obs, present, k=20,
                                                     n_blocks=blocks, parallel=parallel).indices,
                                          base.indices)
    assert stats["n_exact"] < markers.shape[0] // 2  # the bound rejects most of the database


def test_alignment_recovers_rigid_motion(database):
    markers, poses = database
    obs = _observe(markers, 5, np.random.default_rng(0), yaw=-1.1, shift=(0.4, 0.2, 2.0),
                   noise=0.0)
    got = knn_search(markers, poses, obs, np.ones(15, dtype=bool), k=1)
    assert got.indices[0] == 5
    assert got.distances[0] < 1e-6
    assert abs(got.yaw[0] - (-1.1)) < 1e-5
    np.testing.assert_allclose(got.translation[0], [0.4, 0.2, 2.0], atol=1e-5)


def test_k_edge_cases(database):
    markers, poses = database
    small_m, small_q = markers[:40], poses[:40]
    obs = _observe(small_m, 3, np.random.default_rng(1))
    present = np.ones(15, dtype=bool)
    ref_idx = knn_reference(small_m, small_q[:, 6:], obs, present, k=40)[0]
    np.testing.assert_array_equal(knn_search(small_m, small_q, obs, present, k=40).indices,
                                  ref_idx)
    with pytest.raises(ValueError):
        knn_search(small_m, small_q, obs, present, k=41)
    present[:14] = False
    with pytest.raises(ValueError):
        knn_search(small_m, small_q, obs, present, k=3)


@pytest.mark.parametrize("noise", [0.0, 0.015, 0.06])
def test_real_motion_exact_and_pruned(noise):
    """Held-out CMU frames against a CMU database: the top-K equals the full sort, and the
    float32 Lorentzian bound leaves few exact evaluations even when the match is poor (large
    noise: the old subadditive bound log(1 + D / 2 sigma^2) rejected almost nothing there)."""
    from mocap_fixtures import HELD_OUT, motion, require_cmu, subject
    from mocap_fixtures import database as cmu_database

    require_cmu()
    _, sk = subject()
    poses, markers = cmu_database()
    db = prepare_database(markers, poses)
    truth = motion(HELD_OUT)
    anchors = PointKinematics(sk, anchor_points(sk)).positions(truth)
    rng = np.random.default_rng(11)
    counts = []
    for f in (5, 40, 90):
        obs = anchors[f] @ _ry(0.7).T + [0.3, 0.0, 2.0] + rng.normal(scale=noise, size=(15, 3))
        present = np.ones(15, dtype=bool)
        present[rng.choice(15, 2, replace=False)] = False
        obs[~present] = np.nan
        prev = (truth[f - 1, 6:], truth[f - 2, 6:])
        ref_idx, ref_d, _, _ = knn_reference(markers, poses[:, 6:], obs, present, *prev, k=30)
        stats = {}
        got = knn_search(db, None, obs, present, *prev, k=30, stats=stats)
        np.testing.assert_array_equal(got.indices, ref_idx)
        np.testing.assert_allclose(got.distances, ref_d, rtol=1e-6)
        counts.append(stats["n_exact"])
    assert max(counts) < markers.shape[0] // 4, counts
