"""`edgemocap bench`: runs end to end and its stock references compute the same thing.

No timed assertions: timings are only checked to be finite numbers.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from edgemocap.bench import PIPELINE_STAGES, numpy_knn, reference_prior
from edgemocap.cli import main


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_bench_cli_json_end_to_end(capsys):
    code = main(["bench", "--frames", "5", "--json", "--reference-views", "6",
                 "--reference-frames", "5"])
    assert code == 0
    out = capsys.readouterr().out
    result = json.loads(out)
    for stage in (*PIPELINE_STAGES, "total"):
        s = result["stages"][stage]
        assert _finite(s["median_ms"]) and _finite(s["p95_ms"]), stage
        assert s["median_ms"] >= 0 and s["p95_ms"] >= s["median_ms"] - 1e-9
    assert result["sequence"]["frames"] == 5
    assert _finite(result["fps"]["from_median_total"]) and _finite(result["fps"]["wall"])
    tp = result["throughput"]
    assert tp["supported"] and len(tp["runs_fps"]["pipelined"]) == tp["rounds"] == 3
    assert _finite(tp["one_thread_fps"]) and _finite(tp["pipelined_fps"]) and tp["ratio"] > 0
    assert result["memory"]["peak_rss_mb"] >= result["memory"]["rss_after_load_mb"] > 0
    assert result["numba"]["threads"] >= 1
    assert result["numba"]["threading_layer"] in ("omp", "tbb", "workqueue")
    assert result["machine"]["cores"] >= 1 and result["machine"]["cpu"]
    ref = result["reference"]
    for stage in PIPELINE_STAGES:
        s = ref["stages"][stage]
        assert _finite(s["ours"]["median_ms"]) and _finite(s["reference"]["median_ms"]), stage
        assert _finite(s["ratio"]) and s["ratio"] > 0, stage
        assert _finite(s["ratio_per_frame_median"]), stage
        assert s["reference_name"]
    a = ref["agreement"]
    # real checks of the references, not timings
    assert a["knn_topk_identical_share"] == 1.0
    assert a["prior_kb_equal_share"] == 1.0 and a["prior_cv_max_rel_diff"] < 1e-6
    assert a["forest_prob_max_abs_diff"] < 1e-3  # uint16 leaves vs sklearn's float64
    assert a["segment_mask_iou_mean"] > 0.5
    for key in ("markers_mean_distance_m", "solve_mean_abs_angle_diff_deg",
                "solve_median_residual_ours_m", "solve_median_residual_ref_m"):
        assert _finite(a[key]), key
    assert "scaling" not in result


def _database(n: int = 3000):
    from edgemocap.knn import prepare_database
    from edgemocap.markerset import anchor_points
    from edgemocap.posedb import load_pose_database
    from edgemocap.skeleton.kinematics import PointKinematics
    from edgemocap.skeleton.standard import standard_skeleton

    db = load_pose_database(None)
    rng = np.random.default_rng(3)
    poses = np.ascontiguousarray(db.poses[np.sort(rng.choice(db.poses.shape[0], n, replace=False))],
                                 dtype=np.float64)
    skeleton = standard_skeleton()
    markers = PointKinematics(skeleton, anchor_points(skeleton)).positions(poses)
    return poses, markers, prepare_database(markers, poses)


@pytest.mark.parametrize("smooth", [False, True, "heading"])
def test_numpy_knn_equals_knn_search(smooth):
    from edgemocap.knn import knn_search

    poses, markers, db = _database()
    rng = np.random.default_rng(7 + bool(smooth))
    target = 1234
    yaw = 0.7
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    observed = markers[target] @ rot.T + np.array([0.4, 0.02, -1.1])
    observed += rng.normal(0.0, 0.02, observed.shape)
    present = np.ones(observed.shape[0], bool)
    present[[2, 9]] = False
    observed[2] = np.nan
    prev1 = prev2 = None
    if smooth:
        prev1 = poses[target] + rng.normal(0, 0.02, poses.shape[1])
        prev2 = poses[target] + rng.normal(0, 0.02, poses.shape[1])
    k = 50
    heading = 1.5 if smooth == "heading" else None  # 0.8 rad off the observed yaw
    ours = knn_search(db, None, observed, present, prev1, prev2, k, heading=heading)
    idx, dist = numpy_knn(markers, poses[:, 6:], observed, present, prev1, prev2, k, chunk=700,
                          heading=heading)
    np.testing.assert_array_equal(ours.indices, idx)
    np.testing.assert_allclose(ours.distances, dist, rtol=1e-5, atol=1e-6)


def test_reference_prior_matches_fit_local_model():
    from edgemocap.prior import fit_local_model

    poses, _markers, _db = _database(200)
    neighbours = poses[:50] + np.random.default_rng(0).normal(0, 0.01, (50, poses.shape[1]))
    model = fit_local_model(neighbours)
    k, b, cv, _basis = reference_prior(neighbours, model.k_grid, model.cv_error.shape[1], 0.5)
    assert (model.k, model.b) == (k, b)
    finite = np.isfinite(cv)
    np.testing.assert_allclose(model.cv_error[finite], cv[finite], rtol=1e-6)


def test_knn_agreement_allows_only_near_ties_to_swap():
    from edgemocap.bench import _same_ranking

    idx = np.array([4, 9, 2, 7])
    d = np.array([1.0, 2.0, 2.0000001, 3.0])
    assert _same_ranking(idx, idx, d)
    assert _same_ranking(np.array([4, 2, 9, 7]), idx, d)  # 1e-7 apart: either order
    assert not _same_ranking(np.array([9, 4, 2, 7]), idx, d)  # 1.0 against 2.0: wrong order
    assert not _same_ranking(np.array([4, 9, 2, 5]), idx, d)  # another pose


def test_bench_turn_turns_the_walk_in_place_and_checks_its_rate():
    from edgemocap.bench import BenchOptions, bench_sequence
    from edgemocap.errors import ConfigError
    from edgemocap.posedb import canonicalise

    facing, facing_frames = bench_sequence(4, noise="none")
    turned, turned_frames = bench_sequence(4, noise="none", turn_deg_per_s=90.0)
    _, h_facing, xz_facing = canonicalise(facing.poses)
    _, h_turned, xz_turned = canonicalise(turned.poses)
    turn = np.degrees(np.angle(np.exp(1j * (h_turned - h_facing))))
    np.testing.assert_allclose(turn, 90.0 * np.arange(4) / 30.0, atol=1e-6)
    np.testing.assert_allclose(xz_turned, xz_facing)  # in place, under the same camera
    assert np.array_equal(turned.camera.camera_from_world, facing.camera.camera_from_world)
    assert np.array_equal(turned_frames[0][0], facing_frames[0][0])
    assert not np.array_equal(turned_frames[3][0], facing_frames[3][0])
    for bad in (float("nan"), 721.0, -1000.0):
        with pytest.raises(ConfigError, match="--turn"):
            BenchOptions(turn_deg_per_s=bad)
