"""`edgemocap bench`: per-stage timings of the whole pipeline, beside a stock-library reference.

The sequence: the bundled CMU walk (subject 02, motion 01) rendered once, in memory, with the
Kinect-like sensor model (`prepare_motion` + `frame_camera` + `render_scene`); the walk is left
out of the pose database as in `edgemocap demo`. Kernels are compiled by `Tracker.warmup()` and a
few untimed frames before anything is measured.

Passes (all in one process, so the figures share the machine's state):

1. **Pipeline**: `Tracker.process` on every frame; per stage median / 95th percentile ms, fps.
2. **Recording** (untimed): the same frames again with each stage's inputs captured (the
   stage functions are wrapped for the duration of the pass), so both implementations below
   see exactly the same inputs.
3. **Reference**, frame by frame, each stage run twice on the recorded inputs: ours and a
   stock-library implementation of the same work, in alternating order (ours first on even
   frames, the reference first on odd ones). The ratio ours / reference of the medians is what
   to read: the machine has 2 cores shared with other work, so absolute milliseconds drift but
   both sides of a ratio drift together.

   - segmentation: scikit-learn `RANSACRegressor` floor, NumPy candidates, `scipy.ndimage.label`
     (binary 4-connectivity: scipy has no depth-aware connectivity, so candidates are cut at
     depth steps first), the largest component off
     the image's sides and top.
   - forest: the shipped forest cannot be rebuilt as a scikit-learn object, so a scikit-learn
     `ExtraTreesClassifier` with the shipped forest's hyper-parameters (trees, depth,
     min_samples_leaf, max_features) is fitted at start on a small set of synthetic training
     views and exported with `export_sklearn_forest`; ours = `classify_pixels` on the export,
     reference = `feature_matrix` + `predict_proba` on the same fitted model and pixels (like
     with like). The shipped forest's own time is in pass 1.
   - mean-shift: `sklearn.cluster.MeanShift` per part on the same back-projected points (flat
     kernel of radius 2 h_k instead of our truncated Gaussian of bandwidth h_k; no weights in
     sklearn, so each point is repeated round(4 w / max w) times), seeded like ours (previous
     marker, weighted centroid), the same iteration cap, then the same push-back.
   - KNN: NumPy brute force of the same distance (yaw + translation alignment, Lorentzian,
     smoothness) over the whole database, then `argpartition`; top-K compared with ours.
   - prior: NumPy SVD per (K, B) grid point with explicit leave-one-out refits.
   - solve: `scipy.optimize.least_squares` (trf, the same pose limits as bounds, analytic
     Jacobian from `PointKinematics`) on the same energy written as residuals whose squares
     sum to 2 E(q): sqrt(2 lambda2 log(1 + |e_i|^2 / 2 sigma^2)) per marker,
     sqrt(2 lambda1) (I - P P^T) scale (q - q_mean), sqrt(2 lambda3) scale (q - q_pred), and
     sqrt(2 lambda_d log(1 + (n_j . (s_j - p_j))^2 / 2 sigma_d^2)) per matched depth point (the
     depth term, `edgemocap.depth_term`, the same matches); same start pose and the same
     relative stopping tolerance.

4. **Scaling** (optional): KNN + prior + solve per frame against the database size (the larger
   databases are the real one augmented with perturbed copies of its poses, markers recomputed
   by `PointKinematics`) and the number of Numba threads.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import math
import os
import platform
import resource
import time
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from edgemocap.errors import ConfigError
from edgemocap.frames import N_PARTS, DepthFrame, Markers
from edgemocap.skeleton.pose import BODY_ANGLES, N_DOF

STAGE_NAMES = {"segment": "segmentation", "forest": "forest", "markers": "markers",
               "knn": "KNN", "prior": "prior", "solve": "solve"}
PIPELINE_STAGES = tuple(STAGE_NAMES)
SCALING_SIZES = (10_000, 50_000, 200_000, 1_000_000)
WARMUP_FRAMES = 3
MAX_TURN_DEG_PER_S = 720.0  # two turns a second: beyond any performer
INTERLEAVE_NOTE = ("ratios are ours / reference medians measured in the same run on the same "
                   "recorded inputs, interleaved frame by frame (alternating order); read the "
                   "ratios, absolute ms depend on the load of the shared cores")


@dataclass(frozen=True)
class BenchOptions:
    """frames: frames of the walk to track. threads: Numba threads (None = the pool size).
    reference: run the stock-library reference. reference_views: synthetic views the reference
    forest is fitted on. reference_frames: frames (evenly spaced, the first included) the
    reference stages are timed on (the stock mean-shift and solver take ~1 s a frame).
    scaling: run the database-size / thread scaling table on `scaling_frames` frames for each
    of `scaling_sizes`. turn_deg_per_s: the walk also turns in place at this rate."""

    frames: int = 120
    threads: int | None = None
    reference: bool = True
    reference_views: int = 100
    reference_frames: int = 30
    scaling: bool = False
    scaling_sizes: tuple[int, ...] = SCALING_SIZES
    scaling_frames: int = 30
    noise: str = "kinect"
    seed: int = 1
    turn_deg_per_s: float = 0.0

    def __post_init__(self):
        if self.frames < 1:
            raise ConfigError(f"--frames must be >= 1, got {self.frames}")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"--threads must be >= 1, got {self.threads}")
        if self.reference_views < 2 or self.reference_frames < 1:
            raise ConfigError("--reference-views must be >= 2 and --reference-frames >= 1")
        if self.scaling_frames < 2 or not self.scaling_sizes or min(self.scaling_sizes) < 100:
            raise ConfigError("--scaling-frames must be >= 2 and database sizes >= 100")
        if not math.isfinite(self.turn_deg_per_s) or abs(self.turn_deg_per_s) > MAX_TURN_DEG_PER_S:
            raise ConfigError(f"--turn must be within +-{MAX_TURN_DEG_PER_S:g} deg/s, "
                              f"got {self.turn_deg_per_s}")


# ---------------------------------------------------------------------------------------------
# machine and memory


def machine_info() -> dict:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 1
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    import numba
    import numpy
    import scipy
    import sklearn

    return {"cpu": model, "cores": os.cpu_count() or 1, "usable_cores": usable,
            "load_average": load, "python": platform.python_version(),
            "numpy": numpy.__version__, "numba": numba.__version__, "scipy": scipy.__version__,
            "sklearn": sklearn.__version__, "platform": platform.platform()}


def rss_mb() -> float:
    """Current resident set size (MB), from /proc/self/status (NaN where unavailable)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (getrusage ru_maxrss, KB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def numba_threading() -> dict:
    import numba

    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel kernel has run yet
        layer = "not initialised"
    return {"threads": int(numba.get_num_threads()), "pool_size": int(numba.config.NUMBA_NUM_THREADS),
            "threading_layer": layer}


def set_threads(threads: int | None) -> None:
    import numba

    if threads is None:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        return
    pool = numba.config.NUMBA_NUM_THREADS
    if threads > pool:
        raise ConfigError(f"--threads {threads}: numba's pool has {pool} threads (set "
                          f"NUMBA_NUM_THREADS={threads} before starting to allow more)")
    numba.set_num_threads(int(threads))


# ---------------------------------------------------------------------------------------------
# statistics


def summary_ms(values) -> dict:
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"median_ms": float("nan"), "p95_ms": float("nan"), "mean_ms": float("nan"), "n": 0}
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)),
            "mean_ms": float(a.mean()), "n": int(a.size)}


def _ratio(ours, ref) -> float:
    return float(ours / ref) if ref > 0 and math.isfinite(ref) and math.isfinite(ours) else float("nan")


# ---------------------------------------------------------------------------------------------
# the sequence


def bench_sequence(n_frames: int, noise: str = "kinect", seed: int = 1,
                   turn_deg_per_s: float = 0.0):
    """The bundled walk rendered in memory: (scene, [(depth, truth, t)]); with
    `turn_deg_per_s` the performer also turns in place (side-on and back views cost more:
    the lower-leg exchange's search and the depth check run on turned frames)."""
    from edgemocap.body.scene import prepare_motion, render_scene
    from edgemocap.evaluation import frame_camera, on_treadmill, turning

    data = resources.files("edgemocap") / "data"
    amc, asf = Path(str(data / "demo_walk.amc")), Path(str(data / "demo_subject.asf"))
    scene = on_treadmill(prepare_motion(amc, asf, fps=30.0, max_frames=n_frames))
    scene = replace(scene, camera=frame_camera(scene, min_depth=2.6))
    if turn_deg_per_s:
        scene = turning(scene, turn_deg_per_s)
    frames = [(depth, truth, t) for depth, _labels, truth, t in render_scene(scene, noise, seed=seed)]
    return scene, frames


def renderer_speed(scene, n_frames: int = 60) -> dict:
    """Frames per second of the synthetic depth renderer (body + room, 640x480) and of the
    Kinect-like sensor model, on the bench scene's poses after one warm-up frame."""
    from edgemocap.body.render import Renderer
    from edgemocap.body.scene import scene_body
    from edgemocap.body.sensor import SensorModel

    body = scene_body(scene)
    renderer = Renderer(scene.camera)
    sensor = SensorModel.kinect()
    poses = scene.poses[np.arange(n_frames) % len(scene.poses)]
    depth, _ = renderer.render(body.primitives(poses[0]))
    sensor.apply(depth)
    render_ms, sensor_ms = [], []
    for pose in poses:
        t0 = time.perf_counter()
        depth, _ = renderer.render(body.primitives(pose))
        t1 = time.perf_counter()
        sensor.apply(depth)
        t2 = time.perf_counter()
        render_ms.append((t1 - t0) * 1e3)
        sensor_ms.append((t2 - t1) * 1e3)
    r, s = float(np.median(render_ms)), float(np.median(sensor_ms))
    return {"render_median_ms": r, "sensor_median_ms": s, "render_fps": 1000.0 / r,
            "render_and_sensor_fps": 1000.0 / (r + s)}


# ---------------------------------------------------------------------------------------------
# recording a stage's inputs


class _Calls:
    """Calls of one function during a recording pass: (args, kwargs, result) per frame."""

    def __init__(self, copy_arrays: bool = False):
        self.copy_arrays = copy_arrays
        self.frames: list[list[tuple]] = []

    def new_frame(self):
        self.frames.append([])

    def wrap(self, fn):
        def recorded(*args, **kwargs):
            result = fn(*args, **kwargs)
            if self.copy_arrays:  # inputs that are views into per-stream buffers
                args = tuple(a.copy() if isinstance(a, np.ndarray) and a.base is not None
                             else a for a in args)
            self.frames[-1].append((args, kwargs, result))
            return result

        return recorded


@contextlib.contextmanager
def _patched(obj, name: str, calls: _Calls):
    """Replace obj.name by a recording wrapper for the duration of the block."""
    original = getattr(obj, name)
    own = name in vars(obj)  # a module attribute, or an instance attribute shadowing nothing
    setattr(obj, name, calls.wrap(original))
    try:
        yield original
    finally:
        if own:
            setattr(obj, name, original)
        else:
            delattr(obj, name)


def record_pass(tracker, scene, frames) -> dict:
    """Run the frames through the tracker with every stage's inputs captured (not timed)."""
    from edgemocap import knn, markers, pose_estimator, segmentation
    from edgemocap.forest import kernel

    calls = {"segment": _Calls(), "forest": _Calls(), "markers": _Calls(copy_arrays=True),
             "knn": _Calls(), "prior": _Calls(), "solve": _Calls()}
    results = []
    tracker.reset()
    intr = scene.camera.intrinsics
    with contextlib.ExitStack() as stack:
        stack.enter_context(_patched(segmentation, "segment_person", calls["segment"]))
        stack.enter_context(_patched(kernel, "classify_pixels", calls["forest"]))
        stack.enter_context(_patched(markers, "find_markers", calls["markers"]))
        stack.enter_context(_patched(knn, "knn_search", calls["knn"]))
        stack.enter_context(_patched(pose_estimator, "fit_local_model", calls["prior"]))
        stack.enter_context(_patched(tracker.estimator.solver, "solve", calls["solve"]))
        for index, (depth, _truth, t) in enumerate(frames):
            for c in calls.values():
                c.new_frame()
            r = tracker.process(DepthFrame(depth, intr, index, t))
            results.append(r)
    return {"calls": {k: c.frames for k, c in calls.items()}, "results": results}


# ---------------------------------------------------------------------------------------------
# stock-library references


def _floor_grid_points(depth, intr, row0: int, step: int, max_depth: float) -> np.ndarray:
    rows = np.arange(row0, depth.shape[0], step)
    cols = np.arange(0, depth.shape[1], step)
    z = depth[np.ix_(rows, cols)].astype(np.float64)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    ok = (z > 0) & (z < max_depth)
    z, rr, cc = z[ok], rr[ok], cc[ok]
    return intr.back_project(rr, cc, z)


def reference_segment(depth: np.ndarray, intr, params=None) -> tuple[np.ndarray, bool]:
    """Stock-library person mask: (mask (H, W) bool, floor found).

    Floor: sklearn RANSACRegressor of camera y on (x, z) over the same sparse grid of the lower
    image; candidates on the 2x grid (NumPy); scipy.ndimage.label (binary 4-connectivity, not
    depth-aware, so candidates are first cut at depth steps); the largest component not
    touching the image's sides or top, brought back to full resolution.
    """
    from scipy import ndimage
    from sklearn.linear_model import RANSACRegressor

    from edgemocap.segmentation import SegmentationParams

    p = params or SegmentationParams()
    pts = _floor_grid_points(depth, intr, int(p.floor_search_from * intr.height),
                             int(p.floor_grid_step_px), p.max_depth_m + 1.5)
    plane = None
    if pts.shape[0] >= p.floor_min_points:
        ransac = RANSACRegressor(residual_threshold=p.floor_inlier_m,
                                 max_trials=int(p.floor_ransac_iterations), random_state=0)
        try:
            ransac.fit(pts[:, [0, 2]], pts[:, 1])
            if int(ransac.inlier_mask_.sum()) >= p.floor_min_points:
                a, b = ransac.estimator_.coef_
                c = ransac.estimator_.intercept_
                norm = math.sqrt(a * a + 1.0 + b * b)
                plane = np.array([a, -1.0, b, c]) / norm  # y = a x + b z + c, normal up (-y)
        except ValueError:  # RANSAC found no consensus
            plane = None

    def candidates(rows, cols):
        z = depth[np.ix_(rows, cols)].astype(np.float64)
        ok = (z > 0) & (z < p.max_depth_m)
        if plane is not None:
            bx = ((cols - intr.cx) / intr.fx)[None, :]
            by = ((rows - intr.cy) / intr.fy)[:, None]
            ok &= z * (plane[0] * bx + plane[1] * by + plane[2]) + plane[3] > p.floor_margin_m
        return ok

    h, w = depth.shape
    grid = candidates(np.arange(0, h, 2), np.arange(0, w, 2))
    # binary labels would join the performer to the wall behind: cut the candidates at depth
    # steps (the same threshold as ours' depth-aware connectivity), then label
    zg = depth[::2, ::2].astype(np.float64)
    step = np.zeros_like(zg)
    step[:, :-1] = np.abs(np.diff(zg, axis=1))
    step[:-1, :] = np.maximum(step[:-1, :], np.abs(np.diff(zg, axis=0)))
    grid &= step < p.connect_dz_m + p.connect_dz_per_m * zg
    labels, n = ndimage.label(grid)
    mask = np.zeros((h, w), bool)
    if n == 0:
        return mask, plane is not None
    sizes = np.bincount(labels.ravel())[1:]
    # walls and clutter reach the image's sides or top; the performer does not
    slices = ndimage.find_objects(labels)
    inside = np.array([sl[0].start > 0 and sl[1].start > 0 and sl[1].stop < grid.shape[1]
                       for sl in slices])
    best = int(np.argmax(np.where(inside, sizes, -1) if inside.any() else sizes)) + 1
    up = np.repeat(np.repeat(labels == best, 2, axis=0), 2, axis=1)[:h, :w]
    mask = up & candidates(np.arange(h), np.arange(w))
    return mask, plane is not None


class ReferenceForest:
    """A scikit-learn ExtraTrees fitted with the shipped forest's hyper-parameters, and its
    export for our kernel: both sides of the forest ratio walk the same trees."""

    def __init__(self, shipped, skeleton, n_views: int, seed: int = 0, threads: int = 1):
        from edgemocap.forest.model import export_sklearn_forest
        from edgemocap.forest.train import train_forest
        from edgemocap.forest.views import training_views
        from edgemocap.posedb import load_pose_database

        meta = dict(shipped.meta)
        self.table = shipped.feature_table
        if self.table is None:
            raise ConfigError("the forest file has no feature table; the reference forest "
                              "needs it (retrain with `edgemocap train-forest`)")
        max_features = meta.get("max_features", "sqrt")
        if isinstance(max_features, str) and max_features not in ("sqrt", "log2"):
            try:
                max_features = float(max_features) if "." in max_features else int(max_features)
            except ValueError:
                max_features = "sqrt"
        self.params = {"algorithm": meta.get("algorithm", "extra"),
                       "n_trees": int(meta.get("n_trees", shipped.n_trees)),
                       "max_depth": int(meta.get("max_depth", 20)),
                       "min_samples_leaf": int(meta.get("min_samples_leaf", 5)),
                       "max_features": max_features,
                       "pixels_per_image": int(meta.get("pixels_per_image", 1500))}
        t0 = time.perf_counter()
        db = load_pose_database(None)
        views = training_views(db, skeleton, n_views, seed=seed)
        forest, clf = train_forest(views, self.table, n_trees=self.params["n_trees"],
                                   max_depth=self.params["max_depth"],
                                   pixels_per_image=self.params["pixels_per_image"],
                                   algorithm=self.params["algorithm"],
                                   min_samples_leaf=self.params["min_samples_leaf"],
                                   max_features=self.params["max_features"], seed=seed,
                                   n_jobs=threads, return_classifier=True)
        self.fit_s = time.perf_counter() - t0
        self.clf = clf
        self.clf.set_params(n_jobs=threads)
        # our export of the same fitted model, float32 leaves would be bit-exact; keep the
        # shipped forest's leaf dtype so the kernel does the same work as in the pipeline
        self.forest = export_sklearn_forest(clf, self.table, leaf_dtype=shipped.leaves.dtype.name,
                                            background_depth=shipped.background_depth,
                                            feature_clip=shipped.feature_clip)
        used = np.unique(np.concatenate([e.tree_.feature[e.tree_.feature >= 0]
                                         for e in clf.estimators_]))
        from edgemocap.forest.features import FeatureTable

        n_off = self.table.n_offsets
        offsets_used = used[used < n_off]
        height_used = bool(np.any(used == n_off))  # the height column (if any) comes last
        self.used = np.concatenate([offsets_used, [n_off] if height_used else []]).astype(np.int64)
        self.used_table = FeatureTable(np.ascontiguousarray(self.table.u[offsets_used]),
                                       np.ascontiguousarray(self.table.v[offsets_used]),
                                       height_used)
        classes = np.asarray(clf.classes_).astype(np.int64)
        self.part_columns = [(j, int(c) - 1) for j, c in enumerate(classes) if c >= 1]
        self.n_nodes = self.forest.n_nodes
        self.n_pixels_fit = int(forest.meta.get("n_pixels", 0))

    def predict(self, depth, mask, rows, cols, intrinsics=None, floor_plane=None) -> np.ndarray:
        """(n, 15) P(part | pixel) from feature_matrix + sklearn predict_proba."""
        from edgemocap.forest.features import feature_matrix, lowest_point_floor, probe_image

        probe = probe_image(depth, mask & (depth > 0), background=self.forest.background_depth)
        if self.used_table.height and floor_plane is None:  # as classify_pixels does
            floor_plane = lowest_point_floor(probe, rows, cols, intrinsics)
        x = np.zeros((rows.shape[0], len(self.table)), np.float32)
        x[:, self.used] = feature_matrix(probe, rows, cols, self.used_table,
                                         self.forest.background_depth, self.forest.feature_clip,
                                         intrinsics=intrinsics, floor_plane=floor_plane)
        proba = self.clf.predict_proba(x)
        out = np.zeros((rows.shape[0], N_PARTS), np.float32)
        for j, part in self.part_columns:
            out[:, part] = proba[:, j]
        return out


def reference_markers(rows, cols, probs, depth, intr, stride: int, previous: Markers | None,
                      params=None, votes=None) -> Markers:
    """Markers by sklearn MeanShift per part (see the module doc for the differences); with
    votes, part k's points are each moved by its vote (or pushed back where it has none)."""
    from sklearn.cluster import MeanShift

    from edgemocap.markers import MarkerParams

    p = params or MarkerParams()
    z = depth[rows, cols].astype(np.float64)
    valid = z > 0
    rows, cols, z, probs = rows[valid], cols[valid], z[valid], np.asarray(probs)[valid]
    if votes is not None:
        votes = np.asarray(votes, np.float64)[valid]
    surface = intr.back_project(rows, cols, z)
    ray = surface / np.linalg.norm(surface, axis=1, keepdims=True)
    area = z * z * float(stride * stride) / (intr.fx * intr.fy)
    bandwidth = np.asarray(p.bandwidth_m, np.float64)
    push_back = np.asarray(p.push_back_m, np.float64) if p.push_back else np.zeros(N_PARTS)
    pos = np.full((N_PARTS, 3), np.nan)
    present = np.zeros(N_PARTS, bool)
    conf = np.zeros(N_PARTS)
    for k in range(N_PARTS):
        push = push_back.copy()
        pts = surface
        if votes is not None and p.votes[k]:
            vote = votes[:, k]
            pts = surface + np.where(np.isnan(vote), push_back[k] * ray, vote)
            push[k] = 0.0
        sel = probs[:, k] >= p.prob_threshold
        w = probs[sel, k] * area[sel]
        if sel.sum() < p.min_points or w.sum() < p.min_support_m2:
            continue
        copies = np.rint(4.0 * w / w.max()).astype(np.int64)
        x = np.repeat(pts[sel], copies, axis=0)
        if x.shape[0] < 2:
            continue
        seeds = [np.sum(pts[sel] * w[:, None], axis=0) / w.sum()]
        if previous is not None and previous.present[k] and np.all(np.isfinite(previous.positions[k])):
            prev = np.asarray(previous.positions[k], np.float64)
            seeds.append(prev - push[k] * prev / np.linalg.norm(prev))
        ms = MeanShift(bandwidth=2.0 * bandwidth[k], seeds=np.array(seeds), cluster_all=False,
                       max_iter=int(p.max_iterations))
        try:
            ms.fit(x)
        except ValueError:  # sklearn: no point within the bandwidth of any seed -> missing
            continue
        mode = ms.cluster_centers_[0]
        pos[k] = mode + push[k] * mode / np.linalg.norm(mode)
        present[k] = True
        conf[k] = float(w.sum())
    return Markers(pos, present, conf)


def _alignment_distances(db_markers, db_body, observed, present, pred, heading, alpha, beta,
                         sigma):
    """d(a, q_n) of every pose of a chunk (NumPy, float64)."""
    a = observed[present]
    a0 = a - a.mean(axis=0)
    b = db_markers[:, present, :]
    b0 = b - b.mean(axis=1, keepdims=True)
    s = np.einsum("p,np->n", a0[:, 0], b0[..., 2]) - np.einsum("p,np->n", a0[:, 2], b0[..., 0])
    c = np.einsum("p,np->n", a0[:, 0], b0[..., 0]) + np.einsum("p,np->n", a0[:, 2], b0[..., 2])
    theta = np.arctan2(s, c)
    ct, st = np.cos(theta)[:, None], np.sin(theta)[:, None]
    ex = a0[None, :, 0] - (ct * b0[..., 0] + st * b0[..., 2])
    ey = a0[None, :, 1] - b0[..., 1]
    ez = a0[None, :, 2] - (-st * b0[..., 0] + ct * b0[..., 2])
    d = alpha * np.log1p((ex * ex + ey * ey + ez * ez) / (2.0 * sigma * sigma)).sum(axis=1)
    if pred is not None:
        d += beta * np.sum((db_body - pred) ** 2, axis=1)
    if heading is not None and beta != 0.0:  # the aligned yaw against the predicted heading
        d += beta * 2.0 * (1.0 - np.cos(theta - heading))
    return d


def numpy_knn(db_markers, db_body, observed, present, prev1=None, prev2=None, k: int = 50,
              alpha: float = 0.75, beta: float = 0.25, sigma: float = 0.05,
              chunk: int = 65536, heading: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force KNN: (indices (k,), distances (k,)), nearest first, ties by index.

    db_markers (N, 15, 3) float64 canonical markers; db_body (N, 30) body angles; observed
    (15, 3) world markers; present (15,). The smoothness term is used when both prev poses are
    given and beta != 0, the heading term when `heading` is given and beta != 0 (as
    `edgemocap.knn.knn_search`)."""
    observed = np.asarray(observed, np.float64)
    present = np.asarray(present, bool) & np.isfinite(observed).all(axis=1)
    pred = None
    if prev1 is not None and prev2 is not None and beta != 0.0:
        p1, p2 = (np.asarray(x, np.float64).ravel() for x in (prev1, prev2))
        p1 = p1[BODY_ANGLES] if p1.shape[0] == N_DOF else p1
        p2 = p2[BODY_ANGLES] if p2.shape[0] == N_DOF else p2
        pred = 2.0 * p1 - p2
    n = db_markers.shape[0]
    d = np.empty(n)
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        d[s:e] = _alignment_distances(db_markers[s:e], db_body[s:e], observed, present, pred,
                                      heading, alpha, beta, sigma)
    part = np.argpartition(d, k - 1)[:k]
    order = np.lexsort((part, d[part]))
    idx = part[order]
    return idx, d[idx]


def _same_ranking(ours: np.ndarray, ref_idx: np.ndarray, ref_d: np.ndarray,
                  rel_tol: float = 1e-6) -> bool:
    """Whether our top-K is the reference's: the same poses, in an order the reference's float64
    distances agree with up to rel_tol (two poses 1e-7 apart may come in either order from the
    kernel's different summation order)."""
    if not np.array_equal(np.sort(ours), np.sort(ref_idx)):
        return False
    d = dict(zip(ref_idx.tolist(), ref_d.tolist()))
    ours_d = np.array([d[i] for i in ours.tolist()])
    return bool(np.all(np.diff(ours_d) >= -rel_tol * np.abs(ours_d[1:])))


def reference_prior(neighbours, k_grid, b_max: int, translation_scale_m: float):
    """(k, b, cv (len(grid), b_max)) by explicit leave-one-out refits (NumPy SVD)."""
    from edgemocap.prior import pose_scale

    z = np.asarray(neighbours, np.float64) * pose_scale(translation_scale_m)
    grid = tuple(int(k) for k in k_grid if 3 <= k <= z.shape[0]) or (z.shape[0],)
    cv = np.full((len(grid), b_max), np.inf)
    for gi, kk in enumerate(grid):
        x = z[:kk]
        err = np.zeros(b_max)
        usable = min(b_max, kk - 2)
        for j in range(kk):
            rest = np.delete(x, j, axis=0)
            mean = rest.mean(axis=0)
            _, _, vt = np.linalg.svd(rest - mean, full_matrices=False)
            d = x[j] - mean
            for b in range(1, usable + 1):
                basis = vt[:b]
                r = d - basis.T @ (basis @ d)
                err[b - 1] += r @ r
        cv[gi, :usable] = err[:usable] / kk
    gi, bi = np.unravel_index(int(np.argmin(cv)), cv.shape)
    # the model itself: mean and basis of the chosen K (what fit_local_model returns)
    x = z[:grid[gi]]
    _, _, vt = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)
    return int(grid[gi]), int(bi) + 1, cv, vt[:int(bi) + 1]


class ReferenceSolver:
    """scipy.optimize.least_squares on E(q) of `edgemocap.solver` (see the module doc)."""

    def __init__(self, solver):
        from edgemocap.skeleton.kinematics import PointKinematics

        self.solver = solver
        self.params = solver.params
        # the solver's own points (marker anchors with the actor's offsets, floor-contact soles)
        self.kin = PointKinematics(solver.skeleton, solver.points)
        self.scale = np.sqrt(solver.scale2)

    def solve(self, q0, observed, present, prior=None, prev1=None, prev2=None,
              max_iterations=None, surface=None):
        from scipy.optimize import least_squares

        from edgemocap.prior import LocalPoseModel
        from edgemocap.skeleton.kinematics import PointKinematics, PointSet

        p = self.params
        observed = np.asarray(observed, np.float64).reshape(-1, 3)
        present = np.asarray(present, bool).ravel() & np.isfinite(observed).all(axis=1)
        two_s2 = 2.0 * p.sigma_m ** 2
        blocks_a = []  # constant linear blocks: r = A q - c
        if p.use_prior and prior is not None and p.lambda_prior > 0:
            if isinstance(prior, LocalPoseModel):
                mean, w = prior.mean, prior.prior_matrix(p.prior_subspace_weight)
            else:
                mean, w = prior
            lam, vecs = np.linalg.eigh(np.asarray(w, np.float64))  # A^T A = W
            a = (vecs * np.sqrt(np.maximum(lam, 0.0))).T
            a = math.sqrt(2.0 * p.lambda_prior) * a
            blocks_a.append((a, a @ np.asarray(mean, np.float64)))
        if p.use_smooth and prev1 is not None and prev2 is not None and p.lambda_smooth > 0:
            pred = 2.0 * np.asarray(prev1, np.float64) - np.asarray(prev2, np.float64)
            a = math.sqrt(2.0 * p.lambda_smooth) * np.diag(self.scale)
            blocks_a.append((a, a @ pred))
        lam_m = p.lambda_markers
        idx = np.flatnonzero(present)
        axis_w = self.solver.axis_weight[idx]
        # the depth term (`edgemocap.depth_term`): point-to-plane distances of matched points
        data = None
        if surface is not None and len(surface.bone):
            data = (PointKinematics(self.solver.skeleton, PointSet(surface.bone, surface.offset)),
                    np.asarray(surface.target, np.float64), np.asarray(surface.normal, np.float64),
                    float(surface.weight), 2.0 * float(surface.sigma_m) ** 2)

        def depth_rows(q, want_jac):
            kin_d, target, normal, lam_d, two_sd2 = data
            if not want_jac:
                d = np.sum(normal * (kin_d.positions(q) - target), axis=1)
                return np.sqrt(2.0 * lam_d * np.log1p(d * d / two_sd2))
            pts, jq = kin_d.positions_and_jacobian(q)
            d = np.sum(normal * (pts - target), axis=1)
            r = np.maximum(np.sqrt(2.0 * lam_d * np.log1p(d * d / two_sd2)), 1e-12)
            return (lam_d * 2.0 * d / (two_sd2 + d * d) / r)[:, None] * \
                np.einsum("pk,pkd->pd", normal, jq)

        def fun(q):
            pts = self.kin.positions(q)
            e = pts[idx] - observed[idx]
            s = np.sum(axis_w * e * e, axis=1)
            r = [np.sqrt(2.0 * lam_m * np.log1p(s / two_s2))]
            r += [a @ q - c for a, c in blocks_a]
            if data is not None:
                r.append(depth_rows(q, False))
            return np.concatenate(r)

        def jac(q):
            pts, jq = self.kin.positions_and_jacobian(q)
            e = axis_w * (pts[idx] - observed[idx])  # the weighted residual's gradient
            s = np.sum(e * (pts[idx] - observed[idx]), axis=1)
            r = np.maximum(np.sqrt(2.0 * lam_m * np.log1p(s / two_s2)), 1e-12)
            # d(r^2 / 2) = lam_m * 2 e^T J / (2 sigma^2 + s)  =>  dr = that / r
            rows = (lam_m * 2.0 / (two_s2 + s) / r)[:, None] * np.einsum("pk,pkd->pd", e, jq[idx])
            blocks = [rows] + [a for a, _ in blocks_a]
            if data is not None:
                blocks.append(depth_rows(q, True))
            return np.concatenate(blocks)

        lower, upper = self.solver.lower, self.solver.upper
        held = lower == upper  # a dof the database never moves (`database_limits`)
        lower, upper = lower - held * 1e-9, upper + held * 1e-9  # scipy wants lower < upper
        q = np.clip(np.asarray(q0, np.float64).ravel(), lower, upper)
        inside = np.isfinite(lower) & np.isfinite(upper)
        q = np.where(inside, np.clip(q, lower + 1e-10, upper - 1e-10), q)
        res = least_squares(fun, q, jac=jac, bounds=(lower, upper), method="trf",
                            ftol=p.tolerance, xtol=1e-10, gtol=1e-10,
                            max_nfev=50 * (p.max_iterations if max_iterations is None
                                           else int(max_iterations)))
        return res.x, int(res.nfev)


# ---------------------------------------------------------------------------------------------
# the benchmark


def _timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return (time.perf_counter() - t0) * 1e3, out


def pipeline_pass(tracker, scene, frames) -> dict:
    """Track every frame; {stage: [ms per frame]} (frames without a person count 0 for the
    pose stages, as in `Tracker.process`), and the wall time."""
    intr = scene.camera.intrinsics
    tracker.reset()
    for index, (depth, _truth, t) in enumerate(frames[:WARMUP_FRAMES]):  # untimed warm-up
        tracker.process(DepthFrame(depth, intr, index, t))
    tracker.reset()
    times = {k: [] for k in (*PIPELINE_STAGES, "total")}
    ok = 0
    t0 = time.perf_counter()
    for index, (depth, _truth, t) in enumerate(frames):
        r = tracker.process(DepthFrame(depth, intr, index, t))
        ok += bool(r.ok)
        for k, values in times.items():
            values.append(float(r.timings_ms.get(k, 0.0)))
    wall = time.perf_counter() - t0
    return {"times": times, "wall_s": wall, "tracked": ok}


def throughput_pass(tracker, scene, frames, rounds: int = 3) -> dict:
    """Frames per second of wall time tracking the sequence on one thread (`Tracker.process`)
    and pipelined on two (`edgemocap.pipeline.track_frames`), the two alternated `rounds`
    times in the same run (each after the same untimed warm-up); the medians and their ratio.
    The poses are the same either way (tests/test_tracking_pipeline.py). Both write each pose
    a frame late through the look-ahead, as the daemon does (`edgemocap.lookahead`, ~1% of a
    frame's work)."""
    from edgemocap.lookahead import lookahead_results
    from edgemocap.pipeline import pipelining_supported, track_frames

    intr = scene.camera.intrinsics
    depth_frames = [DepthFrame(depth, intr, index, t) for index, (depth, _truth, t)
                    in enumerate(frames)]
    supported = pipelining_supported()
    fps = {"one_thread": [], "pipelined": []}
    for _ in range(rounds):
        for mode in fps:
            if mode == "pipelined" and not supported:
                continue
            tracker.reset()
            for _result in track_frames(tracker, depth_frames[:WARMUP_FRAMES], False):
                pass
            tracker.reset()
            t0 = time.perf_counter()
            for _result in lookahead_results(tracker, track_frames(tracker, depth_frames,
                                                                   mode == "pipelined")):
                pass
            fps[mode].append(len(depth_frames) / (time.perf_counter() - t0))
    one = float(np.median(fps["one_thread"]))
    two = float(np.median(fps["pipelined"])) if fps["pipelined"] else float("nan")
    return {"one_thread_fps": one, "pipelined_fps": two, "ratio": _ratio(two, one),
            "rounds": rounds, "supported": supported,
            "runs_fps": {k: [round(v, 1) for v in values] for k, values in fps.items()}}


def _angle_diff_deg(a, b) -> np.ndarray:
    d = np.degrees(np.asarray(a)[3:] - np.asarray(b)[3:])
    return np.abs((d + 180.0) % 360.0 - 180.0)


def reference_pass(tracker, scene, recording, ref_forest: ReferenceForest | None,
                   log=None, max_frames: int | None = None) -> dict:
    """Each stage, ours vs the stock reference on the recorded inputs, interleaved per frame."""
    from edgemocap.forest.kernel import ForestWorkspace, classify_pixels
    from edgemocap.knn import knn_search
    from edgemocap.markers import find_markers
    from edgemocap.markerset import anchor_points
    from edgemocap.prior import fit_local_model
    from edgemocap.segmentation import segment_person
    from edgemocap.skeleton.kinematics import PointKinematics

    intr = scene.camera.intrinsics
    est = tracker.estimator
    calls = recording["calls"]
    # the reference database: the estimator's poses through the actor's marker kinematics
    kin = PointKinematics(est.skeleton, anchor_points(est.skeleton, tracker.marker_offsets))
    db_markers = kin.positions(est.db_poses)
    db_body = np.ascontiguousarray(est.db_poses[:, BODY_ANGLES])
    ref_solver = ReferenceSolver(est.solver)
    knn_sig = inspect.signature(knn_search)
    prior_sig = inspect.signature(fit_local_model)
    solve_sig = inspect.signature(est.solver.solve)
    ws = ForestWorkspace(intr.height, intr.width, tracker.options.stride)
    t = {k: ([], []) for k in PIPELINE_STAGES}
    agree = {"seg_iou": [], "forest_max_abs": [], "forest_argmax": [], "marker_dist_m": [],
             "knn_topk_equal": [], "knn_overlap": [], "prior_kb_equal": [], "prior_cv_rel": [],
             "solve_angle_deg": [], "solve_resid_ours_m": [], "solve_resid_ref_m": [],
             "solve_energy_ours": [], "solve_energy_ref": []}

    def pair(stage, frame, ours, ref):
        """Time ours = (fn, args, kwargs) and ref likewise; order alternates with the frame."""
        runs = [(0, ours), (1, ref)] if frame % 2 == 0 else [(1, ref), (0, ours)]
        out = [None, None]
        for side, (fn, a_, k_) in runs:
            ms, out[side] = _timed(fn, *a_, **k_)
            t[stage][side].append(ms)
        return out

    def call_all(fn, calls_):
        return [fn(*a_, **k_) for a_, k_ in calls_]

    def ref_solve_all(calls_):
        return [ref_solver.solve(*a_, **k_)[0] for a_, k_ in calls_]

    n_all = len(calls["segment"])
    chosen = np.arange(n_all)
    if max_frames is not None and max_frames < n_all:
        chosen = np.unique(np.linspace(0, n_all - 1, max_frames).round().astype(int))
    n_frames = len(chosen)
    for done, f in enumerate(chosen):
        for args, kwargs, _res in calls["segment"][f]:
            seg, (ref_mask, _) = pair("segment", f, (segment_person, args, kwargs),
                                      (reference_segment, (args[0], intr), {}))
            inter = np.logical_and(seg.mask, ref_mask).sum()
            union = np.logical_or(seg.mask, ref_mask).sum()
            agree["seg_iou"].append(inter / union if union else 1.0)
        for args, kwargs, _res in calls["forest"][f]:
            if ref_forest is None:
                continue
            depth, mask = args[1], args[2]
            bbox = args[4] if len(args) > 4 else kwargs.get("bbox")
            intr_f = args[5] if len(args) > 5 else kwargs.get("intrinsics")
            floor = args[6] if len(args) > 6 else kwargs.get("floor_plane")
            # the reference needs the pixel list: take it from an untimed call first
            parts = classify_pixels(ref_forest.forest, depth, mask, ws, bbox, intr_f, floor)
            rows, cols = parts.rows.copy(), parts.cols.copy()
            ours_parts, ref_probs = pair(
                "forest", f, (classify_pixels, (ref_forest.forest, depth, mask, ws, bbox, intr_f,
                                                floor), {}),
                (ref_forest.predict, (depth, mask, rows, cols, intr_f, floor), {}))
            ours_probs = ours_parts.probs.copy()
            if ours_probs.shape[0]:
                agree["forest_max_abs"].append(float(np.max(np.abs(ours_probs - ref_probs))))
                agree["forest_argmax"].append(float(np.mean(np.argmax(ours_probs, 1)
                                                            == np.argmax(ref_probs, 1))))
        for args, kwargs, _res in calls["markers"][f]:
            stride = args[5] if len(args) > 5 else kwargs.get("stride", 1)
            prev = args[6] if len(args) > 6 else kwargs.get("previous")
            ours_m, ref_m = pair("markers", f, (find_markers, args, kwargs),
                                 (reference_markers, (*args[:5], stride, prev),
                                  {"votes": kwargs.get("votes")}))
            both = ours_m.present & ref_m.present
            if both.any():
                agree["marker_dist_m"].append(float(np.mean(np.linalg.norm(
                    ours_m.positions[both] - ref_m.positions[both], axis=1))))
        for args, kwargs, _res in calls["knn"][f]:
            b = knn_sig.bind(*args, **kwargs)
            b.apply_defaults()
            a = b.arguments
            k = int(a["k"])
            ref_args = (db_markers, db_body, a["observed"], a["present"], a["prev1"], a["prev2"],
                        k, a["alpha"], a["beta"], a["sigma"])
            ours_k, (ref_idx, ref_d) = pair("knn", f, (knn_search, args, kwargs),
                                            (numpy_knn, ref_args, {"heading": a["heading"]}))
            agree["knn_topk_equal"].append(float(_same_ranking(ours_k.indices, ref_idx, ref_d)))
            agree["knn_overlap"].append(len(np.intersect1d(ours_k.indices, ref_idx)) / k)
        for args, kwargs, _res in calls["prior"][f]:
            b = prior_sig.bind(*args, **kwargs)
            b.apply_defaults()
            a = b.arguments
            ref_args = (a["neighbours"], a["k_grid"], a["b_max"], a["translation_scale_m"])
            model, (rk, rb, rcv, _basis) = pair("prior", f, (fit_local_model, args, kwargs),
                                                (reference_prior, ref_args, {}))
            agree["prior_kb_equal"].append(float((model.k, model.b) == (rk, rb)))
            finite = np.isfinite(rcv) & np.isfinite(model.cv_error)
            if finite.any():
                rel = np.abs(model.cv_error[finite] - rcv[finite]) / np.maximum(rcv[finite], 1e-12)
                agree["prior_cv_rel"].append(float(np.max(rel)))
        solves = [(a_, k_) for a_, k_, _ in calls["solve"][f]]
        if solves:
            ours_s, ref_s = pair("solve", f, (call_all, (est.solver.solve, solves), {}),
                                 (ref_solve_all, (solves,), {}))
            for (a_, k_), ro, rq in zip(solves, ours_s, ref_s, strict=True):
                b = solve_sig.bind(*a_, **k_)
                b.apply_defaults()
                sa = b.arguments
                agree["solve_angle_deg"].append(float(np.mean(_angle_diff_deg(ro.pose, rq))))
                agree["solve_resid_ours_m"].append(float(np.nanmedian(ro.marker_error)))
                agree["solve_resid_ref_m"].append(float(np.nanmedian(
                    est.solver.marker_error(rq, sa["observed"], sa["present"]))))
                e_args = (sa["observed"], sa["present"], sa["prior"], sa["prev1"], sa["prev2"],
                          sa["surface"])
                agree["solve_energy_ours"].append(float(est.solver.energy(ro.pose, *e_args)))
                agree["solve_energy_ref"].append(float(est.solver.energy(rq, *e_args)))
        if log and (done + 1) % 10 == 0:
            log(f"  reference: {done + 1}/{n_frames} frames")
    stages = {}
    for k, (ours, ref) in t.items():
        so, sr = summary_ms(ours), summary_ms(ref)
        per_frame = [o / r for o, r in zip(ours, ref) if r > 0]
        stages[k] = {"ours": so, "reference": sr, "ratio": _ratio(so["median_ms"], sr["median_ms"]),
                     "ratio_per_frame_median": float(np.median(per_frame)) if per_frame
                     else float("nan")}
    stages["segment"]["reference_name"] = ("sklearn RANSACRegressor floor + numpy candidates + "
                                           "scipy.ndimage.label (binary, not depth-aware)")
    stages["forest"]["reference_name"] = ("feature_matrix + sklearn ExtraTrees predict_proba; "
                                          "ours = classify_pixels on the export of the same model")
    stages["markers"]["reference_name"] = ("sklearn MeanShift per part (flat kernel r = 2h, "
                                           "weights as repeated points, same seeds)")
    stages["knn"]["reference_name"] = "numpy brute force of the same distance + argpartition"
    stages["prior"]["reference_name"] = "numpy SVD per (K, B) with explicit leave-one-out refits"
    stages["solve"]["reference_name"] = ("scipy.optimize.least_squares (trf, bounds, analytic "
                                         "Jacobian) on the same energy, same start pose")

    def mean(key):
        v = np.asarray(agree[key], np.float64)
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else float("nan")

    def median(key):
        v = np.asarray(agree[key], np.float64)
        v = v[np.isfinite(v)]
        return float(np.median(v)) if v.size else float("nan")

    agreement = {
        "segment_mask_iou_mean": mean("seg_iou"),
        "forest_prob_max_abs_diff": float(np.max(agree["forest_max_abs"])) if agree["forest_max_abs"]
        else float("nan"),
        "forest_argmax_agreement": mean("forest_argmax"),
        "markers_mean_distance_m": mean("marker_dist_m"),
        "knn_topk_identical_share": mean("knn_topk_equal"),
        "knn_topk_overlap": mean("knn_overlap"),
        "prior_kb_equal_share": mean("prior_kb_equal"),
        "prior_cv_max_rel_diff": float(np.max(agree["prior_cv_rel"])) if agree["prior_cv_rel"]
        else float("nan"),
        "solve_mean_abs_angle_diff_deg": mean("solve_angle_deg"),
        "solve_median_residual_ours_m": median("solve_resid_ours_m"),
        "solve_median_residual_ref_m": median("solve_resid_ref_m"),
        "solve_energy_ours_median": median("solve_energy_ours"),
        "solve_energy_ref_median": median("solve_energy_ref"),
        "solve_calls": len(agree["solve_angle_deg"]),
    }
    out = {"stages": stages, "agreement": agreement, "note": INTERLEAVE_NOTE,
           "frames": [int(x) for x in chosen]}
    if ref_forest is not None:
        out["forest_model"] = {**ref_forest.params, "max_features": str(ref_forest.params["max_features"]),
                               "n_nodes": ref_forest.n_nodes, "fit_pixels": ref_forest.n_pixels_fit,
                               "fit_s": round(ref_forest.fit_s, 2),
                               "features_used": int(ref_forest.used.size)}
    return out


# ---------------------------------------------------------------------------------------------
# scaling


def augmented_poses(poses: np.ndarray, n: int, skeleton, seed: int = 0,
                    sigma_rad: float = 0.03) -> np.ndarray:
    """n database poses: a random subset when n <= len(poses), otherwise all of them plus
    copies with N(0, sigma_rad) added to the body angles (clipped to the joint limits)."""
    from edgemocap.skeleton.pose import pose_limits

    rng = np.random.default_rng(seed)
    if n <= poses.shape[0]:
        return np.ascontiguousarray(poses[np.sort(rng.choice(poses.shape[0], n, replace=False))])
    lower, upper = pose_limits(skeleton)
    out = np.empty((n, poses.shape[1]))
    out[:poses.shape[0]] = poses
    extra = n - poses.shape[0]
    pick = rng.integers(0, poses.shape[0], extra)
    for s in range(0, extra, 100_000):
        e = min(extra, s + 100_000)
        block = poses[pick[s:e]].copy()
        block[:, BODY_ANGLES] += rng.normal(0.0, sigma_rad, (e - s, BODY_ANGLES.stop - BODY_ANGLES.start))
        out[poses.shape[0] + s:poses.shape[0] + e] = np.clip(block, lower, upper)
    return out


def scaling_pass(tracker, recording, sizes, n_frames: int, thread_counts, log=None) -> dict:
    """KNN + prior + solve per frame against database size and thread count.

    Replays the recorded world markers (first n_frames frames with markers) through a fresh
    `PoseEstimator` per database size; thread counts are alternated over two rounds
    (1, 2, 2, 1) so both see the same drift of the machine's load."""
    import gc

    from edgemocap.pose_estimator import PoseEstimator

    est0 = tracker.estimator
    markers = []
    for r in recording["results"]:
        # world markers: camera markers moved by the frame's world_from_camera
        if r.markers is None or r.world_from_camera is None:
            continue
        rot, trans = r.world_from_camera[:3, :3], r.world_from_camera[:3, 3]
        markers.append(Markers(r.markers.positions @ rot.T + trans, r.markers.present,
                               r.markers.confidence))
        if len(markers) >= n_frames:
            break
    rows = []
    base = est0.db_poses
    for n in sizes:
        t0 = time.perf_counter()
        poses = augmented_poses(base, int(n), est0.skeleton)
        est = PoseEstimator(est0.skeleton, poses, tracker.marker_offsets, est0.params)
        build_s = time.perf_counter() - t0
        del poses
        est.warmup()
        per_threads = {}
        order = list(thread_counts) + list(reversed(thread_counts))
        for th in order:
            set_threads(th)
            est.reset()
            acc = per_threads.setdefault(th, {"knn": [], "prior": [], "solve": [], "total": []})
            for m in markers:
                e = est.estimate(m)
                tm = e.timings_ms
                acc["knn"].append(tm["knn"])
                acc["prior"].append(tm["prior"])
                acc["solve"].append(tm["solve"])
                acc["total"].append(tm["knn"] + tm["prior"] + tm["solve"])
        for th, acc in per_threads.items():
            row = {"n_poses": int(n), "threads": int(th), "build_s": round(build_s, 2),
                   "rss_mb": round(rss_mb(), 1)}
            for k, v in acc.items():
                row[k + "_median_ms"] = float(np.median(v))
            row["total_p95_ms"] = float(np.percentile(acc["total"], 95))
            rows.append(row)
        if log:
            log(f"  scaling: {n} poses done ({build_s:.1f} s to build)")
        del est
        gc.collect()
    set_threads(None)
    # linear fit of the KNN time against N (per thread count)
    fits = {}
    for th in thread_counts:
        sel = [r for r in rows if r["threads"] == th]
        if len(sel) >= 2:
            x = np.array([r["n_poses"] for r in sel], float)
            y = np.array([r["knn_median_ms"] for r in sel], float)
            slope, icpt = np.polyfit(x, y, 1)
            fits[str(th)] = {"knn_ms_per_100k_poses": float(slope * 1e5),
                             "knn_ms_intercept": float(icpt),
                             "log_log_slope": float(np.polyfit(np.log(x), np.log(np.maximum(y, 1e-6)), 1)[0])}
    return {"rows": rows, "knn_fit": fits, "frames": len(markers),
            "note": ("the KNN scan is O(N): every pose gets the cheap lower bound and the exact "
                     "Lorentzian runs on the survivors; prior and solve do not depend on N. "
                     "Sublinear options: a KD-tree / ball tree on a low-dimensional embedding of "
                     "the aligned marker vector (e.g. PCA of heading-free, centred markers) "
                     "giving candidates for the exact distance, clustering the database "
                     "(k-means centroids searched first, then only the nearest clusters), or "
                     "removing near-duplicate poses before the search.")}


def run_bench(options: BenchOptions = BenchOptions(), log=None) -> dict:
    """The whole benchmark; returns the result dictionary (`format_report` prints it)."""
    from edgemocap.heldout import HELD_OUT_MOTIONS
    from edgemocap.tracker import Tracker, TrackerOptions

    log = log or (lambda _msg: None)
    set_threads(options.threads)
    t0 = time.perf_counter()
    scene, frames = bench_sequence(options.frames, options.noise, options.seed,
                                   options.turn_deg_per_s)
    render_s = time.perf_counter() - t0
    log(f"rendered {len(frames)} frames of the bundled walk in {render_s:.1f} s")
    renderer = renderer_speed(scene)
    rss_before = rss_mb()
    t1 = time.perf_counter()
    tracker = Tracker.load(options=TrackerOptions(exclude_motions=(HELD_OUT_MOTIONS[0],)),
                           skeleton=scene.skeleton)
    load_s = time.perf_counter() - t1
    rss_load = rss_mb()
    t2 = time.perf_counter()
    tracker.warmup()
    warmup_s = time.perf_counter() - t2
    log(f"loaded models in {load_s:.1f} s ({tracker.n_database_poses} database poses), "
        f"warm-up {warmup_s:.1f} s")
    pipe = pipeline_pass(tracker, scene, frames)
    stages = {k: summary_ms(pipe["times"][k]) for k in (*PIPELINE_STAGES, "total")}
    throughput = throughput_pass(tracker, scene, frames)
    log(f"throughput: {throughput['one_thread_fps']:.0f} fps on one thread, "
        f"{throughput['pipelined_fps']:.0f} pipelined")
    total_med = stages["total"]["median_ms"]
    result = {
        "benchmark": "edgemocap bench",
        "sequence": {"motion": "CMU 02_01 walk (bundled, on a treadmill"
                     + (f", turning in place at {options.turn_deg_per_s:g} deg/s"
                        if options.turn_deg_per_s else "") + "), left out of the database",
                     "turn_deg_per_s": options.turn_deg_per_s,
                     "frames": len(frames), "tracked": pipe["tracked"], "noise": options.noise,
                     "resolution": [scene.camera.intrinsics.width, scene.camera.intrinsics.height],
                     "stride": tracker.options.stride, "warmup_frames": WARMUP_FRAMES},
        "stages": stages,
        "fps": {"from_median_total": 1000.0 / total_med if total_med > 0 else float("nan"),
                "wall": len(frames) / pipe["wall_s"] if pipe["wall_s"] > 0 else float("nan")},
        "throughput": throughput,
        "memory": {"rss_before_load_mb": round(rss_before, 1), "rss_after_load_mb": round(rss_load, 1),
                   "peak_rss_mb": round(peak_rss_mb(), 1)},
        "setup_s": {"render": round(render_s, 2), "load": round(load_s, 2),
                    "warmup": round(warmup_s, 2)},
        "numba": numba_threading(),
        "renderer": renderer,
        "database_poses": tracker.n_database_poses,
        "forest": {"n_trees": tracker.forest.n_trees, "n_nodes": tracker.forest.n_nodes,
                   "leaf_dtype": tracker.forest.leaves.dtype.name},
        "machine": machine_info(),
    }
    log(f"pipeline: median {total_med:.1f} ms/frame over {len(frames)} frames")
    recording = None
    if options.reference or options.scaling:
        recording = record_pass(tracker, scene, frames)
    if options.reference:
        log(f"fitting the reference forest on {options.reference_views} synthetic views ...")
        ref_forest = ReferenceForest(tracker.forest, scene.skeleton, options.reference_views,
                                     threads=result["numba"]["threads"])
        log(f"  fitted in {ref_forest.fit_s:.1f} s ({ref_forest.n_nodes} nodes); timing the "
            "reference stages")
        result["reference"] = reference_pass(tracker, scene, recording, ref_forest, log,
                                             options.reference_frames)
    result["memory"]["peak_rss_mb"] = round(peak_rss_mb(), 1)
    if options.scaling:
        import numba

        counts = [1, 2] if numba.config.NUMBA_NUM_THREADS >= 2 else [1]
        if options.threads is not None:
            counts = sorted({1, options.threads})
        log("scaling: database sizes " + ", ".join(str(s) for s in options.scaling_sizes))
        result["scaling"] = scaling_pass(tracker, recording, options.scaling_sizes,
                                         options.scaling_frames, counts, log)
        result["memory"]["peak_rss_after_scaling_mb"] = round(peak_rss_mb(), 1)
        set_threads(options.threads)
    result["numba"] = numba_threading()
    result["machine"]["load_average_end"] = machine_info()["load_average"]
    return result


# ---------------------------------------------------------------------------------------------
# report


def _f(x, fmt="{:.2f}") -> str:
    return fmt.format(x) if isinstance(x, (int, float)) and math.isfinite(x) else "n/a"


def format_report(result: dict) -> str:
    m = result["machine"]
    nb = result["numba"]
    seq = result["sequence"]
    lines = [
        (f"edgemocap bench: {seq['frames']} frames of {seq['motion']} "
        f"({seq['resolution'][0]}x{seq['resolution'][1]}, {seq['noise']} noise, forest stride "
        f"{seq['stride']}), tracked {seq['tracked']}/{seq['frames']}"),
        (f"machine: {m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable), load average "
        f"{' '.join(str(x) for x in m['load_average'])} at start, "
        f"{' '.join(str(x) for x in m.get('load_average_end', []))} at end"),
        (f"numba {m['numba']}: {nb['threads']} threads (pool {nb['pool_size']}), threading layer "
        f"{nb['threading_layer']}; numpy {m['numpy']}, scipy {m['scipy']}, sklearn {m['sklearn']}"),
        (f"database {result['database_poses']} poses; forest {result['forest']['n_trees']} trees, "
        f"{result['forest']['n_nodes']} nodes, {result['forest']['leaf_dtype']} leaves"),
        f"memory: RSS after load {_f(result['memory']['rss_after_load_mb'], '{:.0f}')} MB, peak "
        f"{_f(result['memory']['peak_rss_mb'], '{:.0f}')} MB"
        + (f" (after scaling {_f(result['memory']['peak_rss_after_scaling_mb'], '{:.0f}')} MB)"
           if "peak_rss_after_scaling_mb" in result["memory"] else ""),
        "",
        "| stage | median ms | p95 ms | mean ms |",
        "|---|---:|---:|---:|",
    ]
    for k in (*PIPELINE_STAGES, "total"):
        s = result["stages"][k]
        lines.append(f"| {STAGE_NAMES.get(k, k)} | {_f(s['median_ms'])} | {_f(s['p95_ms'])} | "
                     f"{_f(s['mean_ms'])} |")
    fps = result["fps"]
    lines.append(f"\nfps: {_f(fps['from_median_total'], '{:.1f}')} (1000 / median total), "
                 f"{_f(fps['wall'], '{:.1f}')} (frames / wall time)")
    tp = result.get("throughput")
    if tp:
        lines.append(
            f"throughput (frames / wall time, median of {tp['rounds']} alternated runs): "
            f"{_f(tp['one_thread_fps'], '{:.1f}')} fps on one thread, "
            f"{_f(tp['pipelined_fps'], '{:.1f}')} pipelined (the next frame labelled on a "
            f"second thread; the same poses), ratio {_f(tp['ratio'])}"
            + ("" if tp["supported"] else " (numba's threading layer is not thread-safe: "
               "no pipeline)"))
    rend = result.get("renderer")
    if rend:
        lines.append(f"synthetic renderer (640x480, body + room): {_f(rend['render_fps'], '{:.0f}')} "
                     f"fps; with the Kinect sensor model {_f(rend['render_and_sensor_fps'], '{:.0f}')} fps")
    ref = result.get("reference")
    if ref:
        lines += ["", f"reference on {len(ref['frames'])} frames ({ref['note']}):", "",
                  ("| stage | ours median ms | reference median ms | ours / reference | "
                  "per-frame ratio median | reference |"),
                  "|---|---:|---:|---:|---:|---|"]
        for k in PIPELINE_STAGES:
            s = ref["stages"][k]
            lines.append(f"| {STAGE_NAMES[k]} | {_f(s['ours']['median_ms'])} | "
                         f"{_f(s['reference']['median_ms'])} | {_f(s['ratio'], '{:.3f}')} | "
                         f"{_f(s['ratio_per_frame_median'], '{:.3f}')} | {s['reference_name']} |")
        fm = ref.get("forest_model")
        if fm:
            lines.append(f"\nforest ratio on a bench-fitted sklearn {fm['algorithm']} forest with "
                         f"the shipped hyper-parameters ({fm['n_trees']} trees, depth "
                         f"{fm['max_depth']}, min_samples_leaf {fm['min_samples_leaf']}, "
                         f"max_features {fm['max_features']}; {fm['fit_pixels']} pixels, "
                         f"{fm['n_nodes']} nodes, {fm['features_used']} features used): both "
                         "sides walk the same fitted trees")
        a = ref["agreement"]
        lines += [
            "",
            "agreement of the outputs:",
            f"  segmentation mask IoU (ours vs scipy stand-in): {_f(a['segment_mask_iou_mean'], '{:.3f}')}",
            (f"  forest: max |P ours - P sklearn| {_f(a['forest_prob_max_abs_diff'], '{:.2e}')} "
            f"(uint16 leaves), argmax agreement {_f(a['forest_argmax_agreement'], '{:.4f}')}"),
            (f"  markers: mean distance ours vs sklearn MeanShift "
            f"{_f(1000 * a['markers_mean_distance_m'], '{:.1f}')} mm"),
            (f"  KNN: top-K identical {_f(100 * a['knn_topk_identical_share'], '{:.0f}')}% of "
            f"queries, overlap {_f(100 * a['knn_topk_overlap'], '{:.1f}')}%"),
            (f"  prior: same (K, B) {_f(100 * a['prior_kb_equal_share'], '{:.0f}')}%, max relative "
            f"LOO error difference {_f(a['prior_cv_max_rel_diff'], '{:.1e}')}"),
            (f"  solve ({a['solve_calls']} solves): mean |angle ours - scipy| "
            f"{_f(a['solve_mean_abs_angle_diff_deg'], '{:.3f}')} deg; median marker residual "
            f"ours {_f(1000 * a['solve_median_residual_ours_m'], '{:.1f}')} mm, scipy "
            f"{_f(1000 * a['solve_median_residual_ref_m'], '{:.1f}')} mm; median E ours "
            f"{_f(a['solve_energy_ours_median'], '{:.3f}')}, scipy "
            f"{_f(a['solve_energy_ref_median'], '{:.3f}')}"),
        ]
    sc = result.get("scaling")
    if sc:
        lines += ["", (f"scaling: KNN + prior + solve per frame ({sc['frames']} frames replayed "
                  "from the recorded markers; thread counts alternated 1, 2, 2, 1 in the same run)"),
                  "", ("| poses | threads | KNN ms | prior ms | solve ms | total ms | total p95 ms "
                  "| RSS MB |"), "|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in sc["rows"]:
            lines.append(f"| {r['n_poses']} | {r['threads']} | {_f(r['knn_median_ms'])} | "
                         f"{_f(r['prior_median_ms'])} | {_f(r['solve_median_ms'])} | "
                         f"{_f(r['total_median_ms'])} | {_f(r['total_p95_ms'])} | "
                         f"{_f(r['rss_mb'], '{:.0f}')} |")
        for th, fit in sc["knn_fit"].items():
            lines.append(f"KNN fit, {th} thread(s): {_f(fit['knn_ms_per_100k_poses'])} ms per "
                         f"100k poses + {_f(fit['knn_ms_intercept'])} ms; log-log slope "
                         f"{_f(fit['log_log_slope'])} (1 = linear)")
        lines.append(sc["note"])
    return "\n".join(lines)


def to_json(result: dict) -> str:
    def clean(x):
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, (np.floating, float)):
            return float(x) if math.isfinite(float(x)) else None
        if isinstance(x, np.integer):
            return int(x)
        if isinstance(x, np.bool_):
            return bool(x)
        return x

    return json.dumps(clean(result), indent=2)
