from dataclasses import replace

import numpy as np
import pytest
from reference_forest import features as ref_features
from reference_forest import forest_proba
from reference_scenes import living_room
from sklearn.ensemble import ExtraTreesClassifier, RandomForestClassifier

from edgemocap import forest as forest_mod
from edgemocap.errors import BadFileError
from edgemocap.forest import (
    BACKGROUND_DEPTH_M,
    FEATURE_CLIP_M,
    ForestWorkspace,
    classify_pixels,
    export_sklearn_forest,
    feature_matrix,
    load_forest,
    make_feature_table,
    probe_image,
    save_forest,
)
from edgemocap.forest.kernel import camera_offsets, predict_from_features
from edgemocap.forest.model import FORMAT, VERSION
from edgemocap.forest.train import sample_pixels, train_forest
from edgemocap.frames import CameraIntrinsics

# small images keep rendering and training fast; offsets are px*m so they scale with fx
INTR = CameraIntrinsics(160, 120, 131.25, 131.25, 79.5, 59.5)
TABLE = make_feature_table(120, 70.0, seed=3)


def _pose(rng):
    return {"arm_abduction_deg": tuple(rng.uniform(0, 90, 2)),
                "arm_flexion_deg": tuple(rng.uniform(-20, 60, 2)),
                "elbow_deg": tuple(rng.uniform(0, 90, 2)), "knee_deg": tuple(rng.uniform(0, 40, 2)),
                "yaw_deg": rng.uniform(-30, 30)}


def _scenes_at(intr, n, seed):
    """n living-room scenes with the poses of `seed`, rendered with the camera `intr`."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        sc = living_room(intr, person_z=-rng.uniform(2.2, 3.2), person_x=rng.uniform(-0.3, 0.3),
                         second_person=False, boxes=False, **_pose(rng))
        d, lab = sc.render(noise_m=0.003, seed=i)
        lab[lab > 15] = 0
        out.append((d, lab))
    return out


@pytest.fixture(scope="module")
def scenes():
    forest_mod.warmup()
    return [(d, lab, INTR) for d, lab in _scenes_at(INTR, 14, 0)]


@pytest.fixture(scope="module")
def fitted(scenes):
    """An ExtraTrees forest fitted here on features of the first 10 scenes."""
    rng = np.random.default_rng(1)
    xs, ys = [], []
    for d, lab, _ in scenes[:10]:
        rows, cols = sample_pixels(lab, 600, rng, d)
        xs.append(feature_matrix(probe_image(d, lab > 0), rows, cols, TABLE))
        ys.append(lab[rows, cols])
    clf = ExtraTreesClassifier(n_estimators=3, max_depth=20, min_samples_leaf=2, n_jobs=2,
                               random_state=0).fit(np.concatenate(xs), np.concatenate(ys))
    return clf


def test_feature_table_is_seeded_and_has_unary_features():
    a, b = make_feature_table(200, 100.0, 7), make_feature_table(200, 100.0, 7)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.v, b.v)
    unary = np.all(a.v == 0, axis=1)
    assert 0.15 < unary.mean() < 0.35
    assert np.abs(a.u).max() <= 100.0 and a.u.dtype == np.float32
    assert not np.array_equal(make_feature_table(200, 100.0, 8).u, a.u)


def test_features_match_reference(scenes):
    d, lab, _ = scenes[0]
    mask = lab > 0
    rows, cols = np.nonzero(mask)
    sel = np.random.default_rng(2).choice(rows.size, 300, replace=False)
    rows, cols = rows[sel], cols[sel]
    table = make_feature_table(60, 250.0, 4)  # long offsets: many probes off the image
    got = feature_matrix(probe_image(d, mask), rows, cols, table)
    want = ref_features(d, mask, rows, cols, table.u, table.v, BACKGROUND_DEPTH_M, FEATURE_CLIP_M)
    np.testing.assert_array_equal(got, want)
    assert np.any(got == FEATURE_CLIP_M)  # probes on background happen


def test_feature_matrix_checks_inputs(scenes):
    d, lab, _ = scenes[0]
    img = probe_image(d, lab > 0)
    with pytest.raises(ValueError, match="foreground"):
        feature_matrix(img, np.array([0]), np.array([0]), TABLE)
    with pytest.raises(ValueError, match="outside"):
        feature_matrix(img, np.array([500]), np.array([0]), TABLE)


@pytest.mark.parametrize("algorithm", [ExtraTreesClassifier, RandomForestClassifier])
def test_kernel_matches_sklearn_predict_proba(scenes, fitted, algorithm):
    clf = fitted
    if algorithm is RandomForestClassifier:
        rng = np.random.default_rng(4)
        d, lab, _ = scenes[0]
        rows, cols = sample_pixels(lab, 1500, rng, d)
        clf = RandomForestClassifier(n_estimators=2, max_depth=12, n_jobs=2, random_state=0).fit(
            feature_matrix(probe_image(d, lab > 0), rows, cols, TABLE), lab[rows, cols])
    forest = export_sklearn_forest(clf, TABLE, leaf_dtype="float32")
    ws = ForestWorkspace(INTR.height, INTR.width, stride=1)
    for d, lab, _ in scenes[10:12]:
        mask = lab > 0
        out = classify_pixels(forest, d, mask, ws)
        x = feature_matrix(probe_image(d, mask), out.rows, out.cols, TABLE)
        want = np.zeros((out.n, 15))
        want[:, clf.classes_.astype(int) - 1] = clf.predict_proba(x)
        np.testing.assert_allclose(out.probs, want, atol=2e-6)
        np.testing.assert_allclose(predict_from_features(forest, x, forest.feature_index), want,
                                   atol=2e-6)
        top2 = np.sort(want, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-6
        np.testing.assert_array_equal(out.probs.argmax(1)[clear], want.argmax(1)[clear])
    np.testing.assert_allclose(forest_proba(forest, x[:200]), want[:200], atol=2e-6)


def test_quantised_leaves_and_stride(scenes, fitted):
    d, lab, _ = scenes[11]
    mask = lab > 0
    exact = export_sklearn_forest(fitted, TABLE, leaf_dtype="float32")
    ws1 = ForestWorkspace(INTR.height, INTR.width, stride=1)
    ref = classify_pixels(exact, d, mask, ws1).probs.copy()
    for dtype, tol in (("uint16", 5e-5), ("uint8", 1e-2)):
        q = export_sklearn_forest(fitted, TABLE, leaf_dtype=dtype)
        np.testing.assert_allclose(classify_pixels(q, d, mask, ws1).probs, ref, atol=tol)
    ws2 = ForestWorkspace(INTR.height, INTR.width, stride=2, parallel=False)
    out2 = classify_pixels(exact, d, mask, ws2)
    assert np.all(out2.rows % 2 == 0) and np.all(out2.cols % 2 == 0)
    assert out2.n == mask[::2, ::2].sum()
    full = classify_pixels(exact, d, mask, ws1)
    index = {(r, c): i for i, (r, c) in enumerate(zip(full.rows, full.cols))}
    sub = [index[(r, c)] for r, c in zip(out2.rows, out2.cols)]
    np.testing.assert_allclose(out2.probs, full.probs[sub], atol=1e-7)
    # the workspace is reused across frames: an earlier, larger mask must not leak probes
    other = classify_pixels(exact, *scenes[12][:1], scenes[12][1] > 0, ws1).probs.copy()
    fresh = classify_pixels(exact, *scenes[12][:1], scenes[12][1] > 0,
                            ForestWorkspace(INTR.height, INTR.width, 1)).probs
    np.testing.assert_array_equal(other, fresh)


def test_save_load_round_trip(tmp_path, fitted, scenes):
    forest = export_sklearn_forest(fitted, TABLE, meta={"note": "test"})
    path = tmp_path / "forest.npz"
    save_forest(forest, path)
    back = load_forest(path)
    np.testing.assert_array_equal(back.nodes, forest.nodes)
    np.testing.assert_array_equal(back.leaves, forest.leaves)
    np.testing.assert_array_equal(back.feature_index, forest.feature_index)
    np.testing.assert_array_equal(back.feature_table.u, TABLE.u)
    assert back.meta == {"note": "test"} and back.leaves.dtype == np.uint16
    d, lab, _ = scenes[13]
    ws = ForestWorkspace(INTR.height, INTR.width, 2)
    np.testing.assert_array_equal(classify_pixels(back, d, lab > 0, ws).probs,
                                  classify_pixels(forest, d, lab > 0, ws).probs)


def test_node_offsets_are_rebuilt_from_the_feature_table(tmp_path, fitted):
    """Version 4 leaves out each node's (u, v), which repeat its feature-table row; version-3
    files, which have them, read the same; a file without them and without the table is
    refused."""
    forest = export_sklearn_forest(fitted, TABLE)
    save_forest(forest, tmp_path / "f.npz")
    data = dict(np.load(tmp_path / "f.npz", allow_pickle=False))
    assert int(data["version"]) == 4 and data["u"].shape == data["v"].shape == (0, 2)
    np.testing.assert_array_equal(load_forest(tmp_path / "f.npz").nodes_i, forest.nodes_i)
    v3 = dict(data, version=np.array(3, np.int32), u=forest.u.copy(), v=forest.v.copy())
    np.savez(tmp_path / "v3.npz", **v3)
    np.testing.assert_array_equal(load_forest(tmp_path / "v3.npz").nodes_i, forest.nodes_i)
    np.savez(tmp_path / "no_table.npz", **dict(data, feature_index=np.zeros(0, np.int32)))
    with pytest.raises(BadFileError, match="no feature table"):
        load_forest(tmp_path / "no_table.npz")
    # a forest whose nodes do not follow a table keeps its offsets in the file
    odd = replace(forest, feature_index=None)
    save_forest(odd, tmp_path / "odd.npz")
    assert np.load(tmp_path / "odd.npz")["u"].shape == (forest.n_nodes, 2)
    np.testing.assert_array_equal(load_forest(tmp_path / "odd.npz").nodes_i, forest.nodes_i)


def test_bad_forest_files(tmp_path, fitted):
    forest = export_sklearn_forest(fitted, TABLE)
    good = tmp_path / "good.npz"
    save_forest(forest, good)
    data = dict(np.load(good, allow_pickle=False))

    def write(name, **changes):
        p = tmp_path / name
        d = {**data, **changes}
        np.savez(p, **{k: v for k, v in d.items() if v is not None})
        return p

    with pytest.raises(BadFileError, match="not found"):
        load_forest(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(BadFileError, match="junk.npz"):
        load_forest(tmp_path / "junk.npz")
    with pytest.raises(BadFileError, match="format"):
        load_forest(write("fmt.npz", format=np.array("something-else")))
    with pytest.raises(BadFileError, match="version 9"):
        load_forest(write("ver.npz", version=np.array(9, np.int32)))
    with pytest.raises(BadFileError, match="missing leaves"):
        load_forest(write("miss.npz", leaves=None))
    bad_left = data["left"].copy()
    bad_left[0] = 10**6
    with pytest.raises(BadFileError, match="out of range"):
        load_forest(write("idx.npz", left=bad_left))
    with pytest.raises(BadFileError):  # object arrays would need pickle: refused
        load_forest(write("obj.npz", meta=np.array([{"a": 1}], dtype=object)))
    assert FORMAT == str(data["format"])


def test_train_forest_on_geometric_scenes(scenes):
    calls = []
    forest, _clf = train_forest(scenes[:10], TABLE, n_trees=3, max_depth=20, pixels_per_image=800,
                               progress=lambda *a: calls.append(a), return_classifier=True)
    assert forest.n_trees == 3 and forest.depth() <= 20
    assert [c for c in calls if c[0] == "features"][-1] == ("features", 10, None)
    assert ("fit", 1, 1) in calls
    assert forest.meta["n_images"] == 10 and forest.meta["algorithm"] == "extra"
    assert forest.focal_px == (INTR.fx, INTR.fy)  # the views' camera, for `camera_offsets`
    ws = ForestWorkspace(INTR.height, INTR.width, 1)
    acc = []
    for d, lab, _ in scenes[10:]:
        out = classify_pixels(forest, d, lab > 0, ws)
        acc.append(np.mean(out.probs.argmax(1) + 1 == lab[out.rows, out.cols]))
    assert np.mean(acc) > 0.75, acc
    # bounded memory: stops reading once max_pixels are collected
    small = train_forest(scenes[:10], TABLE, n_trees=1, max_depth=5, pixels_per_image=800,
                         max_pixels=1000, algorithm="random")
    assert 990 <= small.meta["n_pixels"] <= 1000 and small.meta["n_images"] <= 3
    wider = replace(INTR, fx=100.0, fy=100.0)
    with pytest.raises(ValueError, match="one focal length"):
        train_forest([scenes[0], (*scenes[1][:2], wider)], TABLE, n_trees=1, max_depth=3)


def test_edge_views_put_the_performer_at_the_image_side_and_leave_the_others_as_they_were():
    from edgemocap.forest.views import ViewRanges, training_views
    from edgemocap.posedb import load_pose_database
    from edgemocap.skeleton.standard import standard_skeleton

    db, skeleton = load_pose_database(), standard_skeleton()
    small = CameraIntrinsics(160, 120, 525.0 / 4, 525.0 / 4, 79.5, 59.5)  # the Kinect's view

    def views(edge_fraction):
        return list(training_views(db, skeleton, 30, seed=3, intrinsics=small,
                                   ranges=ViewRanges(edge_fraction=edge_fraction)))

    centred, edged = views(0.0), views(0.3)
    moved = [i for i in range(30) if not np.array_equal(centred[i][0], edged[i][0])]
    assert 3 <= len(moved) <= 18, moved

    def at_side(labels):  # within 3 columns of either side (the sensor model frays edges)
        return bool((labels[:, :3] > 0).any() or (labels[:, -3:] > 0).any())

    for i in moved:
        labels = edged[i][1]
        # partly outside: fewer of the performer's pixels than the same view centred
        assert (labels > 0).sum() < 1.3 * (centred[i][1] > 0).sum()
    assert sum(at_side(edged[i][1]) for i in moved) >= 0.7 * len(moved)
    assert sum(at_side(v[1]) for v in centred) <= 3  # seldom: a wide pose close to the camera


def _breadth_first_copy(forest):
    """The same trees with nodes renumbered breadth-first (children no longer next to their
    parent) and no feature table: the compact layout must re-lay and re-index it."""
    from edgemocap.forest import Forest
    from edgemocap.forest.model import LEAF, _pack

    left, right = forest.left, forest.right
    order = []
    for root in forest.roots:
        queue = [int(root)]
        while queue:
            n = queue.pop(0)
            order.append(n)
            if left[n] != LEAF:
                queue += [int(left[n]), int(right[n])]
    order = np.array(order)
    new = np.empty_like(order)
    new[order] = np.arange(order.size)
    internal = left[order] != LEAF
    new_left = np.where(internal, new[np.maximum(left[order], 0)], LEAF)
    new_right = np.where(internal, new[np.where(internal, right[order], 0)], right[order])
    nodes = _pack(new_left, new_right, forest.u[order], forest.v[order], forest.threshold[order])
    return Forest(nodes, new[forest.roots].astype(np.int32), forest.leaves, forest.leaf_scale,
                  forest.background_depth, forest.feature_clip)


def test_compact_layout_walks_like_the_node_table(scenes, fitted):
    from reference_forest import compact_leaf_rows

    forest = export_sklearn_forest(fitted, TABLE, leaf_dtype="float32")
    cf = forest.compact
    assert cf is forest.compact  # built once per forest
    assert cf.nodes.shape == (forest.n_nodes, 2) and cf.nodes.dtype == np.float32
    assert cf.nodes.strides == (8, 4)  # 8-byte nodes
    assert cf.offsets.shape == (len(TABLE), 4) and 1 << cf.feature_bits >= len(TABLE)
    info = cf.info[:, 1]
    assert np.all(info[forest.left == -1] < 0) and np.all(info[forest.left != -1] >= 0)
    d, lab, _ = scenes[12]
    mask = lab > 0
    rows, cols = np.nonzero(mask)
    sel = np.random.default_rng(5).choice(rows.size, 150, replace=False)
    rows, cols = rows[sel], cols[sel]
    got = compact_leaf_rows(cf, d, mask, rows, cols, BACKGROUND_DEPTH_M, FEATURE_CLIP_M)
    x = feature_matrix(probe_image(d, mask), rows, cols, TABLE)
    for t, est in enumerate(fitted.estimators_):  # same leaves as scikit-learn's own walk
        leaf_node = est.apply(x)
        np.testing.assert_array_equal(got[:, t], forest.right[leaf_node + forest.roots[t]])
    # any node order and no feature table: re-laid into preorder, offsets found from the nodes
    shuffled = _breadth_first_copy(forest)
    assert not np.all(shuffled.left[shuffled.left >= 0] == np.flatnonzero(shuffled.left >= 0) + 1)
    ws = ForestWorkspace(INTR.height, INTR.width, 2)
    want = classify_pixels(forest, d, mask, ws).probs.copy()
    np.testing.assert_array_equal(classify_pixels(shuffled, d, mask, ws).probs, want)
    assert shuffled.compact.offsets.shape[0] == np.unique(fitted_features(fitted)).size
    # the serial kernel and chunks of pixels give the same bits as the parallel one
    ws_serial = ForestWorkspace(INTR.height, INTR.width, 2, parallel=False)
    np.testing.assert_array_equal(classify_pixels(forest, d, mask, ws_serial).probs, want)


def fitted_features(clf):
    return np.concatenate([e.tree_.feature[e.tree_.feature >= 0] for e in clf.estimators_])


def test_merged_forest_is_the_mean_of_its_parts(scenes):
    """Trees fitted on different renders, merged: probabilities are the mean of each part's."""
    from edgemocap.forest.model import merge_forests

    parts, classifiers = [], []
    for k, (lo, hi) in enumerate(((0, 5), (5, 10))):
        rng = np.random.default_rng(10 + k)
        xs, ys = [], []
        for d, lab, _ in scenes[lo:hi]:
            rows, cols = sample_pixels(lab, 500, rng, d)
            xs.append(feature_matrix(probe_image(d, lab > 0), rows, cols, TABLE))
            ys.append(lab[rows, cols])
        clf = ExtraTreesClassifier(n_estimators=1 + k, max_depth=14, random_state=k).fit(
            np.concatenate(xs), np.concatenate(ys))
        classifiers.append(clf)
        parts.append(export_sklearn_forest(clf, TABLE, leaf_dtype="float32"))
    merged = merge_forests(parts, {"note": "merged"})
    assert merged.n_trees == 3 and merged.meta == {"note": "merged"}
    ws = ForestWorkspace(INTR.height, INTR.width, stride=1)
    d, lab, _ = scenes[12]
    out = classify_pixels(merged, d, lab > 0, ws)
    x = feature_matrix(probe_image(d, lab > 0), out.rows, out.cols, TABLE)
    want = np.zeros((out.n, 15))
    for clf in classifiers:  # tree-weighted mean: predict_proba averages each forest's trees
        p = np.zeros((out.n, 15))
        p[:, clf.classes_.astype(int) - 1] = clf.predict_proba(x)
        want += p * clf.n_estimators / 3
    np.testing.assert_allclose(out.probs, want, atol=2e-6)
    with pytest.raises(ValueError, match="feature table"):
        merge_forests([parts[0], export_sklearn_forest(classifiers[1], make_feature_table(120, 70.0, seed=4),
                                                       leaf_dtype="float32")])
    with pytest.raises(ValueError, match="focal length"):
        merge_forests([parts[0], replace(parts[1], meta={"focal_px": [INTR.fx, INTR.fy]})])


# a tilted floor below the geometric scenes' camera (camera frame, n . p + d = 0, n up)
FLOOR = np.array([0.0, -np.cos(0.2), np.sin(0.2), 1.1])
TABLE_H = make_feature_table(120, 70.0, seed=3, height=True)


def test_height_feature_forest_matches_sklearn(scenes, tmp_path):
    """The height-above-floor column: feature matrix = the plane's formula, the kernel walks
    height nodes exactly as scikit-learn does, the flag survives the file, and without a floor
    plane the person's lowest point is the floor."""
    rng = np.random.default_rng(5)
    xs, ys = [], []
    for d, lab, intr in scenes[:8]:
        rows, cols = sample_pixels(lab, 600, rng, d)
        x = feature_matrix(probe_image(d, lab > 0), rows, cols, TABLE_H, intrinsics=intr,
                           floor_plane=FLOOR)
        pts = intr.back_project(rows, cols, d[rows, cols])
        np.testing.assert_allclose(x[:, -1], pts @ FLOOR[:3] + FLOOR[3], atol=1e-5)
        xs.append(x)
        ys.append(lab[rows, cols])
    clf = ExtraTreesClassifier(n_estimators=2, max_depth=14, max_features=30, random_state=0)
    clf.fit(np.concatenate(xs), np.concatenate(ys))
    forest = export_sklearn_forest(clf, TABLE_H, leaf_dtype="float32",
                                   meta={"focal_px": [INTR.fx, INTR.fy]})
    assert forest.uses_height and forest.compact.height_row == TABLE_H.n_offsets
    path = tmp_path / "height.npz"
    save_forest(forest, path)
    back = load_forest(path)
    assert back.feature_table.height and back.uses_height
    ws = ForestWorkspace(INTR.height, INTR.width, stride=1)
    for d, lab, intr in scenes[10:12]:
        mask = lab > 0
        out = classify_pixels(back, d, mask, ws, None, intr, FLOOR)
        x = feature_matrix(probe_image(d, mask), out.rows, out.cols, TABLE_H, intrinsics=intr,
                           floor_plane=FLOOR)
        want = np.zeros((out.n, 15))
        want[:, clf.classes_.astype(int) - 1] = clf.predict_proba(x)
        np.testing.assert_allclose(out.probs, want, atol=2e-6)
        # no floor: heights from camera up (-y) above the lowest classified point
        y = (out.rows - intr.cy) * d[out.rows, out.cols] / intr.fy
        lowest = np.array([0.0, -1.0, 0.0, float(y.max())])
        guessed = classify_pixels(back, d, mask, ws, None, intr, None).probs.copy()
        np.testing.assert_allclose(guessed, classify_pixels(back, d, mask, ws, None, intr,
                                                            lowest).probs, atol=1e-6)
    with pytest.raises(ValueError, match="intrinsics"):
        classify_pixels(back, d, mask, ws)


def test_feature_offsets_follow_the_cameras_focal_length(fitted):
    """A camera with another focal length than the training views' gets the offsets scaled
    by the ratio (columns by fx, rows by fy), so the trees probe the same points of the body.
    Forests without a recorded focal length were trained on the Kinect default (525 px).
    Measured: a lens 0.8x the training focal length, 6 scenes: 80.7% of pixels right scaled,
    66.7% unscaled, 81.4% on the training camera (0.7x: 80.2 / 56.1%; 1.25x: 78.0 / 65.3%)."""
    legacy = export_sklearn_forest(fitted, TABLE)
    assert legacy.focal_px == (525.0, 525.0)
    for bad in ("525", [525.0], [525.0, -1.0], [None, 525.0]):
        with pytest.raises(BadFileError, match="focal_px"):
            _ = replace(legacy, meta={"focal_px": bad}).focal_px
    oak = CameraIntrinsics.preset("oak-d")
    assert (oak.width, oak.height, oak.fx, oak.cy) == (640, 400, 441.0, 199.5)
    with pytest.raises(ValueError, match="unknown camera 'kinect2'; known: kinect, xtion"):
        CameraIntrinsics.preset("kinect2")
    assert camera_offsets(legacy, CameraIntrinsics.kinect_default()) is legacy.compact.offsets
    assert camera_offsets(legacy, None) is legacy.compact.offsets
    np.testing.assert_allclose(camera_offsets(legacy, oak),
                               legacy.compact.offsets * (oak.fx / 525.0), rtol=1e-6)
    forest = export_sklearn_forest(fitted, TABLE, meta={"focal_px": [INTR.fx, INTR.fy]})
    stretched = replace(INTR, fx=2 * INTR.fx)  # columns only
    scaled = camera_offsets(forest, stretched)
    np.testing.assert_allclose(scaled[:, [0, 2]], 2 * forest.compact.offsets[:, [0, 2]])
    np.testing.assert_array_equal(scaled[:, [1, 3]], forest.compact.offsets[:, [1, 3]])
    ws = ForestWorkspace(INTR.height, INTR.width, 1)
    kept = camera_offsets(forest, stretched, ws)
    assert camera_offsets(forest, stretched, ws) is kept  # one table per stream's camera
    assert camera_offsets(forest, replace(INTR, fy=2 * INTR.fy), ws) is not kept

    wide = replace(INTR, fx=0.8 * INTR.fx, fy=0.8 * INTR.fy)

    def accuracy(scenes, intrinsics):
        right = []
        for d, lab in scenes:
            out = classify_pixels(forest, d, lab > 0, ws, None, intrinsics)
            right.append(np.mean(out.probs.argmax(1) + 1 == lab[out.rows, out.cols]))
        return float(np.mean(right))

    trained_camera = accuracy(_scenes_at(INTR, 6, 7), INTR)
    wide_scenes = _scenes_at(wide, 6, 7)
    scaled, unscaled = accuracy(wide_scenes, wide), accuracy(wide_scenes, None)
    print(f"pixels right: training camera {trained_camera:.3f}, 0.8x focal length scaled "
          f"{scaled:.3f}, unscaled {unscaled:.3f}")
    assert scaled > 0.95 * trained_camera
    assert scaled > unscaled + 0.08


def test_version_1_forest_files_still_load(tmp_path, fitted):
    """Forests written before the height feature (format version 1) load unchanged; a version-1
    file with an all-zero offset node (a height node it cannot have) is refused."""
    forest = export_sklearn_forest(fitted, TABLE)
    save_forest(forest, tmp_path / "f.npz")
    data = dict(np.load(tmp_path / "f.npz", allow_pickle=False))
    data["version"] = np.array(1, np.int32)
    data["u"], data["v"] = forest.u.copy(), forest.v.copy()  # versions 1-3 wrote them out
    del data["feature_height"]
    np.savez(tmp_path / "v1.npz", **data)
    old = load_forest(tmp_path / "v1.npz")
    assert not old.uses_height and not old.feature_table.height
    np.testing.assert_array_equal(old.nodes, forest.nodes)
    internal = np.flatnonzero(data["left"] != -1)
    data["u"] = data["u"].copy()
    data["v"] = data["v"].copy()
    data["u"][internal[0]] = data["v"][internal[0]] = 0.0
    np.savez(tmp_path / "v1bad.npz", **data)
    with pytest.raises(BadFileError, match="corrupt"):
        load_forest(tmp_path / "v1bad.npz")


def test_smoothing_removes_stray_labels_but_not_across_depth_edges():
    from edgemocap.forest.kernel import PartProbabilities, smooth_probabilities

    h, w, stride = 24, 24, 2
    ws = ForestWorkspace(h, w, stride)
    ws.probe[:] = 2.5  # torso plane ...
    ws.probe[:, 12:] = 1.5  # ... and an arm 1 m in front of it, right half
    rr, cc = np.mgrid[0:h:stride, 0:w:stride]
    rows, cols = rr.ravel().astype(np.int32), cc.ravel().astype(np.int32)
    probs = np.zeros((rows.size, 15), np.float32)
    arm = cols >= 12
    probs[~arm, 8] = 1.0  # torso
    probs[arm, 6] = 1.0  # l_lower_arm
    stray = np.flatnonzero((rows == 10) & (cols == 4))[0]
    probs[stray] = 0.0
    probs[stray, 0] = 1.0  # one wrong pixel inside the torso
    out = smooth_probabilities(PartProbabilities(rows, cols, probs, stride), ws)
    labels = out.probs.argmax(1)
    assert labels[stray] == 8
    np.testing.assert_array_equal(labels[arm], 6)  # the edge column keeps the arm label
    np.testing.assert_allclose(out.probs[arm, 6], 1.0)  # torso neighbours are 1 m behind
    np.testing.assert_allclose(out.probs.sum(1), 1.0, atol=1e-6)
    assert np.all(ws.grid == -1)  # left clear for the next frame


def test_smoothing_raises_pixel_accuracy_on_held_out_scenes(scenes, fitted):
    from edgemocap.forest.kernel import smooth_probabilities

    forest = export_sklearn_forest(fitted, TABLE)
    ws = ForestWorkspace(INTR.height, INTR.width, 2)
    raw, smoothed = [], []
    for d, lab, _ in scenes[10:]:
        out = classify_pixels(forest, d, lab > 0, ws)
        truth = lab[out.rows, out.cols]
        raw.append(np.mean(out.probs.argmax(1) + 1 == truth))
        smoothed.append(np.mean(smooth_probabilities(out, ws).probs.argmax(1) + 1 == truth))
    assert np.mean(smoothed) > np.mean(raw) + 0.01, (raw, smoothed)


def _sklearn_leaf_rows(forest, clf, x):
    """(n, n_trees) exported leaf rows of each pixel, from scikit-learn's own `apply`."""
    nodes = clf.apply(x)  # node id within each tree
    right = forest.nodes_i[:, 1]
    return np.stack([right[forest.roots[t] + nodes[:, t]] for t in range(forest.n_trees)], 1)


def _stride_pixels(lab, d, stride=2):
    rows, cols = np.nonzero(((lab > 0) & (d > 0))[::stride, ::stride])
    return (rows * stride).astype(np.int32), (cols * stride).astype(np.int32)


def _centroids(d, lab):
    """Each part's centroid of its labelled 3D points: a stand-in for the body's part centres."""
    rr, cc = np.nonzero((lab > 0) & (d > 0))
    pts = INTR.back_project(rr, cc, d[rr, cc])
    out = np.full((15, 3), np.nan)
    for k in range(15):
        sel = lab[rr, cc] == k + 1
        if sel.any():
            out[k] = pts[sel].mean(axis=0) + [0.0, 0.0, 0.05]
    return out


def test_leaf_offsets_are_the_mean_offset_to_the_part_centre(scenes, fitted):
    """learn_leaf_offsets against a plain computation with scikit-learn's leaf ids: per leaf,
    the mean of (centre of the pixel's part - pixel point) over the pixels of the leaf's most
    probable part, NaN for leaves with fewer than MIN_PIXELS of them or whose offsets spread
    more than MAX_SPREAD_M (RMS about their mean)."""
    from edgemocap.forest.votes import MAX_SPREAD_M, MIN_PIXELS, STRIDE, learn_leaf_offsets

    forest = export_sklearn_forest(fitted, TABLE)
    views = [(d, lab, INTR, None, _centroids(d, lab)) for d, lab, _ in scenes[10:13]]
    got, meta = learn_leaf_offsets(forest, iter(views))
    top = np.argmax(forest.leaves[:, 1:], axis=1)
    offsets_of = [[] for _ in range(forest.leaves.shape[0])]
    for d, lab, _, _, centres in views:
        rows, cols = _stride_pixels(lab, d, STRIDE)
        x = feature_matrix(probe_image(d, lab > 0), rows, cols, TABLE)
        pts = INTR.back_project(rows, cols, d[rows, cols])
        part = lab[rows, cols].astype(int) - 1
        for t_leaves in _sklearn_leaf_rows(forest, fitted, x).T:
            for i in np.flatnonzero(top[t_leaves] == part):
                offsets_of[t_leaves[i]].append(centres[part[i]] - pts[i])
    want = np.full((forest.leaves.shape[0], 3), np.nan)
    spread_out = 0
    for leaf, offs in enumerate(offsets_of):
        if len(offs) >= MIN_PIXELS:
            offs = np.array(offs)
            if np.sqrt(np.mean(np.sum((offs - offs.mean(axis=0)) ** 2, axis=1))) <= MAX_SPREAD_M:
                want[leaf] = offs.mean(axis=0)
            else:
                spread_out += 1
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert spread_out > 0  # the spread rule is exercised
    assert 0.05 < meta["leaves_with_offset"] < 1 and meta["offset_views"] == 3
    assert np.nanmax(np.abs(got)) < 1.0  # offsets within a part, not across the room


@pytest.mark.parametrize("parallel", [True, False])
def test_kernel_votes_are_the_mean_of_the_leaves_voting_for_a_part_or_its_twin(
        scenes, fitted, parallel):
    from edgemocap.forest.kernel import TWIN, smooth_probabilities

    forest = export_sklearn_forest(fitted, TABLE)
    rng = np.random.default_rng(5)
    offsets = rng.uniform(-0.2, 0.2, (forest.leaves.shape[0], 3)).astype(np.float32)
    offsets[rng.random(offsets.shape[0]) < 0.3] = np.nan  # leaves without an offset
    voting = replace(forest, leaf_offsets=offsets)
    d, lab, _ = scenes[13]
    ws = ForestWorkspace(INTR.height, INTR.width, 2, parallel)
    plain = classify_pixels(forest, d, lab > 0, ws).probs.copy()
    assert classify_pixels(forest, d, lab > 0, ws).votes is None
    parts = classify_pixels(voting, d, lab > 0, ws)
    np.testing.assert_array_equal(parts.probs, plain)  # votes leave the probabilities alone
    x = feature_matrix(probe_image(d, lab > 0), parts.rows, parts.cols, TABLE)
    leaf_rows = _sklearn_leaf_rows(forest, fitted, x)
    top = np.argmax(forest.leaves[:, 1:], axis=1)
    want = np.full((parts.n, 15, 3), np.nan)
    for i in range(parts.n):
        for k in range(15):
            mine = [offsets[lf] for lf in leaf_rows[i]
                    if np.isfinite(offsets[lf, 0]) and top[lf] in (k, TWIN[k])]
            if mine:
                want[i, k] = np.mean(mine, axis=0)
    np.testing.assert_allclose(parts.votes, want, atol=1e-6)
    assert np.isfinite(want).any() and np.isnan(want).any()
    # smoothing averages the probabilities, the votes stay each pixel's own
    smoothed = smooth_probabilities(parts, ws)
    assert smoothed.votes is parts.votes


def test_leaf_offsets_round_trip_and_bad_offsets(tmp_path, fitted):
    forest = export_sklearn_forest(fitted, TABLE)
    offsets = np.random.default_rng(2).uniform(-0.3, 0.3, (forest.leaves.shape[0], 3))
    offsets[::7] = np.nan
    voting = replace(forest, leaf_offsets=offsets.astype(np.float32))
    save_forest(voting, tmp_path / "v.npz")
    back = load_forest(tmp_path / "v.npz")
    assert back.has_votes and back.leaf_offsets.dtype == np.float32
    np.testing.assert_allclose(back.leaf_offsets, offsets, atol=1.25e-3)  # 2.5 mm steps in the file
    assert np.array_equal(np.isnan(back.leaf_offsets), np.isnan(offsets))
    save_forest(forest, tmp_path / "none.forest")  # written to exactly the name given
    assert not load_forest(tmp_path / "none.forest").has_votes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["none.forest", "v.npz"]
    # offsets beyond the file's range are clipped to it, not wrapped round
    far = replace(forest, leaf_offsets=np.full((forest.leaves.shape[0], 3), 0.5, np.float32))
    save_forest(far, tmp_path / "far.npz")
    np.testing.assert_allclose(load_forest(tmp_path / "far.npz").leaf_offsets, 0.3175, atol=1e-6)
    data = dict(np.load(tmp_path / "v.npz", allow_pickle=False))
    np.savez(tmp_path / "short.npz", **{**data, "leaf_offsets": data["leaf_offsets"][1:]})
    with pytest.raises(BadFileError, match="one row per leaf"):
        load_forest(tmp_path / "short.npz")
    np.savez(tmp_path / "float.npz", **{**data, "leaf_offsets": offsets})
    with pytest.raises(BadFileError, match="int8"):
        load_forest(tmp_path / "float.npz")
    np.savez(tmp_path / "step.npz", **{**data, "leaf_offset_step": np.array(0.5)})
    with pytest.raises(BadFileError, match="leaf_offset_step"):
        load_forest(tmp_path / "step.npz")
    # a version-2 file (before leaf offsets) still loads, without votes
    v2 = {k: v for k, v in data.items() if k != "leaf_offsets"}
    v2["version"] = np.array(2, np.int32)
    v2["u"], v2["v"] = forest.u.copy(), forest.v.copy()  # versions 1-3 wrote them out
    np.savez(tmp_path / "v2.npz", **v2)
    assert not load_forest(tmp_path / "v2.npz").has_votes


def test_the_shipped_models_fit_the_40_mb_budget():
    """Issue 4: all shipped model files together under 40 MB (the forests, the pose
    database and the JSON tables beside them); the main forest in the current format."""
    from importlib import resources

    data = resources.files("edgemocap") / "data"
    models = [p for p in data.iterdir() if p.name.endswith((".npz", ".json"))]
    assert {"forest.npz", "forest_tpose.npz", "posedb.npz"} <= {p.name for p in models}
    assert sum(p.stat().st_size for p in models) < 40e6
    with np.load(data / "forest.npz", allow_pickle=False) as z:
        assert int(z["version"]) == VERSION
