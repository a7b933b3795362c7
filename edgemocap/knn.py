"""Step 5: online K-nearest-neighbour search in the pose database.

    d(a, q_n) = alpha * rho(a - R(a, a_n) a_n) + beta * || q_n - 2 q_{-1} + q_{-2} ||^2

a (15, 3): observed markers (world, Y up, metres); a_n: markers of database pose q_n (forward
kinematics of the canonical pose on the actor's skeleton); R(a, a_n): the rotation about the
world Y axis plus translation that aligns a_n onto a in the least-squares sense over the
present markers (closed form: 2D Procrustes in XZ, mean offset in Y); rho(e) =
sum_i log(1 + |e_i|^2 / (2 sigma^2)) over present markers. The smoothness term uses the body
angles only (`BODY_ANGLES`, radians), since database poses have no heading; the root heading's
share is taken from the alignment instead: while tracking, beta * 2 (1 - cos(yaw_n - h)) with
h = 2 h_{-1} - h_{-2} the predicted heading (`heading`), so a match turned away from the last
poses costs what the paper's term would charge for it. Measured (tuning motions, 14 x 120
frames): 43.4 -> 43.1 mm, 7.16 -> 7.14 deg, the kick 106 -> 101 mm; a walk crossing the room
seen from behind still flips front/back (the forest mirrors its left/right labels there, and
the flipped pose fits them), so this is not the cure for that. Missing markers are dropped
from both the alignment and rho.

Speed (exact, no approximation). The distance of every pose is first computed in float32,
vectorised over a chunk of poses on a structure-of-arrays copy of the database: the
least-squares yaw from two dot products S, C (cos = C / |(S, C)|, no atan2), the present-marker
centroid from the precomputed 15-marker centroid minus the (usually one or two) missing
markers, and the Lorentzian in product form P = prod_i (1 + x_i), rho = log P, so that no
logarithm is taken per pose: P > exp(thr / alpha + slack) rejects the pose. Only the `N_LEAD`
present markers with the largest residuals over the threshold's sample (below) enter the
vectorised product: every factor is >= 1, so a partial product already rejects; on the bench
walk about 5% of the poses pass six markers, and only these get the other markers' factors
(pose-major, stopping once over the threshold). The candidates left get a smoothness bound
||U^T (q_n - p)||^2 <= ||q_n - p||^2 (U: the 6 leading principal directions of the database's
body angles, projections precomputed), the exact smoothness, and finally the exact float64 d
on a pose-major copy (one pose's markers in three cache lines). Measured in the tracker on the
bench walk, the calls alternated frame by frame with the previous kernel (all 15 markers in
the vectorised product, a 256-pose sample): 2.08 -> 1.47 ms median per search (2.14 -> 1.54 in
a second run), the same neighbours on every call; a chunk-major copy of the markers (one
memory stream instead of 45) was slower there (1.63 / 1.69 ms) and was dropped.
A first version bounded rho by log(1 + D / (2 sigma^2)) with D the squared residual
(subadditivity): exact but weak when the error is spread over many markers; for a dance motion
missing from the database it rejected almost nothing (35k exact evaluations out of 39k).
The threshold starts from the exact distances of `seed` poses (e.g. the previous frame's
neighbours) and of a strided sample of the database (`N_PROBE` poses; their residuals also
order the markers), and follows the K-th best found so far.

Threads: the database is split into contiguous blocks, one bounded max-heap per block, heaps
merged at the end; the blocks run on numba's threads (`prange`) only for databases of at least
`PARALLEL_MIN_POSES` poses (or `parallel=True`). Measured on the 2-core box with other jobs
running (load 5-6), 2 threads against 1 in the same process: 39k poses 2.3-8x slower
(workqueue, OpenMP passive, OpenMP default spin-wait), 100k tiled poses 0.84-1.13x. A scan of
about 1 ms does not pay for waking a second thread that the camera thread, the forest and the
sinks also want.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numba
import numpy as np

from edgemocap._numba import jit, pjit, prange
from edgemocap.frames import N_PARTS
from edgemocap.skeleton.pose import BODY_ANGLES, N_DOF

ALPHA = 0.75
BETA = 0.25
SIGMA_M = 0.05
N_BODY = BODY_ANGLES.stop - BODY_ANGLES.start  # 30
N_ANGLE_PROJ = 6  # principal directions of the body angles used by the smoothness bound
CHUNK = 256  # poses per vectorised chunk: 15 * 3 * 256 float32 = 46 KB, stays in L2
N_PROBE = 64  # strided database sample that seeds the threshold and orders the markers
N_LEAD = 6  # markers whose factors are computed for every pose (the rest only for candidates)
PARALLEL_MIN_POSES = 250_000  # below this the scan runs on the calling thread (docstring)
# Slack (in rho units) of the float32 Lorentzian used as the bound: its rounding (float32 yaw,
# centroid and residuals of ~0.5 m coordinates, 15 factors) stays below 1e-4; 1e-2 keeps the
# search exact with a wide margin and costs a handful of extra exact evaluations.
_LOG_SLACK = 1e-2
_PROD_RESCALE = 1e250  # fold the product of (1 + x_i) into a logarithm above this


@dataclass(frozen=True)
class KnnDatabase:
    """The database in the layouts the kernel reads (built once per actor by `prepare_database`).

    markers_soa: (15, 3, N) float32 metres, each pose's markers minus `centroids[n]`.
    markers_aos: (N, 15, 3) float32, the same values pose-major (exact distances).
    centroids: (N, 3) float64 metres, the mean of all 15 markers of pose n (canonical frame).
    angles: (N, 30) float32 radians, body angles q_n[6:36].
    angle_basis: (30, 6) float64 orthonormal, leading principal directions of `angles`.
    angle_proj: (6, N) float32 radians, angle_basis^T q_n[6:36].
    """

    markers_soa: np.ndarray
    markers_aos: np.ndarray
    centroids: np.ndarray
    angles: np.ndarray
    angle_basis: np.ndarray
    angle_proj: np.ndarray

    @property
    def n_poses(self) -> int:
        return int(self.centroids.shape[0])


@dataclass(frozen=True)
class KnnResult:
    """The K nearest database poses, nearest first.

    indices: (K,) int64 rows of the database. distances: (K,) float64, d above.
    yaw: (K,) float64 radians, rotation about world +Y applied to the database markers.
    translation: (K, 3) float64 metres: observed ~= Ry(yaw) a_n + translation.
    """

    indices: np.ndarray
    distances: np.ndarray
    yaw: np.ndarray
    translation: np.ndarray


def prepare_database(db_markers, db_angles) -> KnnDatabase:
    """db_markers (N, 15, 3) metres of the canonical poses; db_angles (N, 30) body angles or
    (N, 36) full poses (the body angles are taken)."""
    markers = _checked_markers(db_markers)
    angles = np.asarray(db_angles)
    if angles.ndim == 2 and angles.shape[1] == N_DOF:
        angles = angles[:, BODY_ANGLES]
    if angles.shape != (markers.shape[0], N_BODY):
        raise ValueError(f"db_angles must be (N, {N_BODY}) or (N, {N_DOF}), got {angles.shape}")
    if not np.isfinite(angles).all():
        raise ValueError("db_angles must be finite")
    angles32 = np.ascontiguousarray(angles, dtype=np.float32)
    a64 = angles32.astype(np.float64)
    centred = a64 - a64.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    basis = np.ascontiguousarray(vecs[:, ::-1][:, :N_ANGLE_PROJ])
    proj = np.ascontiguousarray((a64 @ basis).T, dtype=np.float32)
    return KnnDatabase(*_marker_layouts(markers), angles32, basis, proj)


def with_markers(db: KnnDatabase, db_markers) -> KnnDatabase:
    """`db` with the same poses' markers placed anew (another build's marker offsets): the
    angle layouts are kept (`prepare_database` again would redo them, ~10 ms)."""
    markers = _checked_markers(db_markers)
    if markers.shape[0] != db.n_poses:
        raise ValueError(f"db_markers must have the database's {db.n_poses} poses, "
                         f"got {markers.shape[0]}")
    soa, aos, centroids = _marker_layouts(markers)
    return replace(db, markers_soa=soa, markers_aos=aos, centroids=centroids)


def _checked_markers(db_markers) -> np.ndarray:
    markers = np.asarray(db_markers, dtype=np.float64)
    if markers.ndim != 3 or markers.shape[1:] != (N_PARTS, 3):
        raise ValueError(f"db_markers must be (N, {N_PARTS}, 3), got {markers.shape}")
    if not np.isfinite(markers).all():
        raise ValueError("db_markers must be finite")
    return markers


def _marker_layouts(markers: np.ndarray):
    """markers_soa, markers_aos, centroids of (N, 15, 3) float64 markers."""
    centroids = markers.mean(axis=1)
    aos = np.ascontiguousarray(markers - centroids[:, None, :], dtype=np.float32)
    soa = np.ascontiguousarray(aos.transpose(1, 2, 0))
    return soa, aos, np.ascontiguousarray(centroids)


# ---------------------------------------------------------------------------------------------
# kernels


@jit
def _heap_push(heap_d, heap_i, size, d, idx):
    """Bounded max-heap of (distance, index); returns the new size."""
    k = heap_d.shape[0]
    if size < k:
        pos = size
        size += 1
        while pos > 0:
            parent = (pos - 1) >> 1
            if heap_d[parent] >= d:
                break
            heap_d[pos] = heap_d[parent]
            heap_i[pos] = heap_i[parent]
            pos = parent
        heap_d[pos] = d
        heap_i[pos] = idx
        return size
    if d >= heap_d[0]:
        return size
    pos = 0
    while True:
        left = 2 * pos + 1
        if left >= k:
            break
        child = left
        if left + 1 < k and heap_d[left + 1] > heap_d[left]:
            child = left + 1
        if heap_d[child] <= d:
            break
        heap_d[pos] = heap_d[child]
        heap_i[pos] = heap_i[child]
        pos = child
    heap_d[pos] = d
    heap_i[pos] = idx
    return size


@jit
def _exact_one(aos, n, obs_c, present, two_sigma2, out_rt, want_rt, marker_x):
    """Exact Lorentzian rho of pose n (float64) against centred observed markers obs_c.

    Writes cos and sin of the aligning yaw into out_rt[4:6]; if want_rt, also the yaw, then the
    centred-frame translation (3,) into out_rt[0:4]. marker_x: (15,) to which each present
    marker's |e_i|^2 / (2 sigma^2) is added, or empty."""
    b = aos[n]
    n_present = 0
    cbx = 0.0
    cby = 0.0
    cbz = 0.0
    s = 0.0
    c = 0.0
    for i in range(obs_c.shape[0]):
        if not present[i]:
            continue
        n_present += 1
        bx = np.float64(b[i, 0])
        by = np.float64(b[i, 1])
        bz = np.float64(b[i, 2])
        cbx += bx
        cby += by
        cbz += bz
        s += obs_c[i, 0] * bz - obs_c[i, 2] * bx
        c += obs_c[i, 0] * bx + obs_c[i, 2] * bz
    cbx /= n_present
    cby /= n_present
    cbz /= n_present
    r = np.sqrt(s * s + c * c)
    ct = 1.0
    st = 0.0
    if r > 0.0:  # cos and sin of atan2(s, c)
        ct = c / r
        st = s / r
    prod = 1.0
    rho = 0.0
    for i in range(obs_c.shape[0]):
        if not present[i]:
            continue
        bx = np.float64(b[i, 0]) - cbx
        by = np.float64(b[i, 1]) - cby
        bz = np.float64(b[i, 2]) - cbz
        ex = obs_c[i, 0] - (ct * bx + st * bz)
        ey = obs_c[i, 1] - by
        ez = obs_c[i, 2] - (-st * bx + ct * bz)
        x = (ex * ex + ey * ey + ez * ez) / two_sigma2
        if marker_x.shape[0]:
            marker_x[i] += x
        prod *= 1.0 + x
        if prod > _PROD_RESCALE:
            rho += np.log(prod)
            prod = 1.0
    rho += np.log(prod)
    out_rt[4] = ct
    out_rt[5] = st
    if want_rt:
        out_rt[0] = np.arctan2(s, c)
        # observed centroid is 0 here: t = -R cb (the caller adds the observed centroid back)
        out_rt[1] = -(ct * cbx + st * cbz)
        out_rt[2] = -cby
        out_rt[3] = -(-st * cbx + ct * cbz)
    return rho


@jit
def _smooth_one(angles, n, pred):
    row = angles[n]
    acc = 0.0
    for j in range(row.shape[0]):
        e = np.float64(row[j]) - pred[j]
        acc += e * e
    return acc


@jit
def _heading_penalty(cos_yaw, sin_yaw, heading_cs):
    """2 (1 - cos(yaw - predicted heading)): the squared heading change for small ones, smooth
    and bounded across +-pi. heading_cs: (cos, sin) of the predicted heading."""
    return 2.0 * (1.0 - (cos_yaw * heading_cs[0] + sin_yaw * heading_cs[1]))


@jit
def _accumulate_rotation(ax, az, bxs, bzs, acc_s, acc_c):
    """One present marker's contribution to S and C of a chunk (vectorised over poses)."""
    for j in range(bxs.shape[0]):
        x = bxs[j]
        z = bzs[j]
        acc_s[j] += ax * z - az * x
        acc_c[j] += ax * x + az * z


@jit
def _accumulate_missing(bxs, bys, bzs, acc_x, acc_y, acc_z):
    """One missing marker: its coordinates, to take out of the (zero) 15-marker sum."""
    for j in range(bxs.shape[0]):
        acc_x[j] += bxs[j]
        acc_y[j] += bys[j]
        acc_z[j] += bzs[j]


@jit
def _accumulate_lorentz(ax, ay, az, bxs, bys, bzs, ct, st, cx, cy, cz, inv_2s2, prod):
    """prod_j *= 1 + |a - R_j (b_j - c_j)|^2 / (2 sigma^2) for one present marker (vectorised)."""
    for j in range(bxs.shape[0]):
        bx = bxs[j] - cx[j]
        by = bys[j] - cy[j]
        bz = bzs[j] - cz[j]
        ex = ax - (ct[j] * bx + st[j] * bz)
        ey = ay - by
        ez = az - (ct[j] * bz - st[j] * bx)
        prod[j] *= 1.0 + (ex * ex + ey * ey + ez * ez) * inv_2s2


@jit
def _rest_lorentz(aos_n, ct, st, cx, cy, cz, obs32, rest, inv_2s2, prod, p_thr):
    """Continue one pose's product over the markers `rest` (pose-major float32 row aos_n),
    stopping once it exceeds p_thr: every factor is >= 1, so the pose is then rejected."""
    for r in range(rest.shape[0]):
        i = rest[r]
        bx = aos_n[i, 0] - cx
        by = aos_n[i, 1] - cy
        bz = aos_n[i, 2] - cz
        ex = obs32[i, 0] - (ct * bx + st * bz)
        ey = obs32[i, 1] - by
        ez = obs32[i, 2] - (ct * bz - st * bx)
        prod *= 1.0 + (ex * ex + ey * ey + ez * ez) * inv_2s2
        if prod > p_thr:
            break
    return prod


@jit
def _scan_block(b, soa, aos, angles, angle_proj, obs_c, present, lead, rest, pred, pred_proj,
                use_smooth, heading_cs, use_heading, alpha, beta, two_sigma2, threshold0,
                block_start, heap_d, heap_i, heap_size, work, n_exact):
    """Block b scans poses block_start[b]:block_start[b+1] chunk by chunk.

    Per chunk, vectorised over poses in float32: the least-squares yaw (S, C) and centroid of
    the present markers, then the Lorentzian in product form P = prod_i (1 + x_i) over the
    leading markers `lead` only (the present markers that reject most, `knn_search`), so that
    rho = log P needs no logarithm per pose. A partial product is a lower bound of P (every
    factor is >= 1): P <= exp(thr / alpha) (1 + slack) keeps the few candidates, whose product
    is then completed over the markers `rest` one pose at a time, then the smoothness bound, the
    exact smoothness and the float64 Lorentzian. The heading term (use_heading) is added to the
    exact distance only: the float32 yaw of a near-degenerate marker set is no safe bound."""
    n_markers = obs_c.shape[0]
    n_present = lead.shape[0] + rest.shape[0]
    n_missing = n_markers - n_present
    inv_np = np.float32(1.0 / n_present)
    obs32 = obs_c.astype(np.float32)
    pp32 = pred_proj.astype(np.float32)
    inv_2s2 = np.float32(1.0 / two_sigma2)
    smooth_w = beta / alpha
    no_marker_x = np.empty(0)
    hd = heap_d[b]
    hi = heap_i[b]
    size = 0
    exact_count = 0
    acc = work[b]  # (6, CHUNK) float32: C / cos, S / sin, centroid x y z, product
    rt = np.empty(6)
    thr = threshold0
    # rho > thr / alpha  <=>  P > exp(thr / alpha); the float32 P gets a relative slack
    p_thr = np.exp(thr / alpha + _LOG_SLACK)
    n0 = block_start[b]
    end = block_start[b + 1]
    while n0 < end:
        n1 = min(n0 + acc.shape[1], end)
        m = n1 - n0
        ct = acc[0, :m]  # C, then cos(yaw)
        st = acc[1, :m]  # S, then sin(yaw)
        cx = acc[2, :m]
        cy = acc[3, :m]
        cz = acc[4, :m]
        prod = acc[5, :m]
        ct[:] = 0.0
        st[:] = 0.0
        cx[:] = 0.0
        cy[:] = 0.0
        cz[:] = 0.0
        for i in range(n_markers):
            if present[i]:
                _accumulate_rotation(obs32[i, 0], obs32[i, 2], soa[i, 0, n0:n1],
                                     soa[i, 2, n0:n1], st, ct)
            elif n_missing:
                _accumulate_missing(soa[i, 0, n0:n1], soa[i, 1, n0:n1], soa[i, 2, n0:n1],
                                    cx, cy, cz)
        for j in range(m):
            s_ = st[j]
            c_ = ct[j]
            r = np.sqrt(s_ * s_ + c_ * c_)
            if r > 0.0:  # cos and sin of atan2(S, C)
                ct[j] = c_ / r
                st[j] = s_ / r
            else:
                ct[j] = 1.0
                st[j] = 0.0
            # centroid of the present markers (the 15-marker centroid is 0)
            cx[j] = -cx[j] * inv_np
            cy[j] = -cy[j] * inv_np
            cz[j] = -cz[j] * inv_np
            prod[j] = 1.0
        for r in range(lead.shape[0]):
            i = lead[r]
            _accumulate_lorentz(obs32[i, 0], obs32[i, 1], obs32[i, 2], soa[i, 0, n0:n1],
                                soa[i, 1, n0:n1], soa[i, 2, n0:n1], ct, st, cx, cy, cz, inv_2s2,
                                prod)
        for j in range(m):
            if prod[j] > p_thr:
                continue
            n = n0 + j
            pj = np.float64(_rest_lorentz(aos[n], ct[j], st[j], cx[j], cy[j], cz[j], obs32, rest,
                                          inv_2s2, prod[j], p_thr))
            if pj > p_thr:
                continue
            smooth = 0.0
            if use_smooth:
                lb = np.log(pj) - _LOG_SLACK
                sm = np.float32(0.0)  # projected smoothness bound ||U^T (q_n - p)||^2
                for r in range(angle_proj.shape[0]):
                    e = angle_proj[r, n] - pp32[r]
                    sm += e * e
                sm_lb = np.float64(sm) * (1.0 - 1e-5) - 1e-5
                if lb + smooth_w * sm_lb > thr / alpha:
                    continue
                smooth = _smooth_one(angles, n, pred)
                if alpha * lb + beta * smooth > thr:
                    continue
            exact_count += 1
            d = alpha * _exact_one(aos, n, obs_c, present, two_sigma2, rt, False, no_marker_x)
            d += beta * smooth
            if use_heading:
                d += beta * _heading_penalty(rt[4], rt[5], heading_cs)
            if d > thr:
                continue
            size = _heap_push(hd, hi, size, d, n)
            if size == hd.shape[0] and hd[0] < thr:
                thr = hd[0]
                p_thr = np.exp(thr / alpha + _LOG_SLACK)
        n0 = n1
    heap_size[b] = size
    n_exact[b] = exact_count


@pjit
def _knn_blocks(soa, aos, angles, angle_proj, obs_c, present, lead, rest, pred, pred_proj,
                use_smooth, heading_cs, use_heading, alpha, beta, two_sigma2, threshold0,
                block_start, heap_d, heap_i, heap_size, work, n_exact):
    """The blocks in parallel (prange), one heap each."""
    for b in prange(block_start.shape[0] - 1):
        _scan_block(b, soa, aos, angles, angle_proj, obs_c, present, lead, rest, pred,
                    pred_proj, use_smooth, heading_cs, use_heading, alpha, beta, two_sigma2,
                    threshold0, block_start, heap_d, heap_i, heap_size, work, n_exact)


@jit
def _knn_blocks_serial(soa, aos, angles, angle_proj, obs_c, present, lead, rest, pred,
                       pred_proj, use_smooth, heading_cs, use_heading, alpha, beta, two_sigma2,
                       threshold0, block_start, heap_d, heap_i, heap_size, work, n_exact):
    """The blocks one after the other on the calling thread."""
    for b in range(block_start.shape[0] - 1):
        _scan_block(b, soa, aos, angles, angle_proj, obs_c, present, lead, rest, pred,
                    pred_proj, use_smooth, heading_cs, use_heading, alpha, beta, two_sigma2,
                    threshold0, block_start, heap_d, heap_i, heap_size, work, n_exact)


@jit
def _probe_rows(seed, n, step):
    """The rows 0, step, 2 step, ... < n and the distinct seeds in 0..n-1 not among them."""
    seed = np.sort(seed)
    out = np.empty(seed.shape[0] + (n + step - 1) // step, dtype=np.int64)
    count = 0
    for r in range(seed.shape[0]):
        v = seed[r]
        if 0 <= v < n and v % step != 0 and (r == 0 or v != seed[r - 1]):
            out[count] = v
            count += 1
    for v in range(0, n, step):
        out[count] = v
        count += 1
    return out[:count]


@jit
def _exact_many(aos, angles, indices, obs_c, present, pred, use_smooth, heading_cs,
                use_heading, alpha, beta, two_sigma2, out_d, out_rt, marker_x):
    for r in range(indices.shape[0]):
        n = indices[r]
        d = alpha * _exact_one(aos, n, obs_c, present, two_sigma2, out_rt[r], True, marker_x)
        if use_smooth:
            d += beta * _smooth_one(angles, n, pred)
        if use_heading:
            d += beta * _heading_penalty(out_rt[r, 4], out_rt[r, 5], heading_cs)
        out_d[r] = d


# ---------------------------------------------------------------------------------------------
# public


def _body(pose) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64).ravel()
    if pose.shape[0] == N_DOF:
        return pose[BODY_ANGLES]
    if pose.shape[0] == N_BODY:
        return pose
    raise ValueError(f"previous poses must have {N_DOF} or {N_BODY} values, got {pose.shape}")


def _centred_observation(observed, present, caller: str):
    """observed (15, 3) and present (15,) checked (NaN rows not present, at least 2 present):
    observed, present, the present markers' centroid and the markers about it (0 where
    missing), as the distance kernels take them."""
    present = np.asarray(present, dtype=np.bool_).ravel()
    observed = np.asarray(observed, dtype=np.float64)
    if observed.shape != (N_PARTS, 3) or present.shape != (N_PARTS,):
        raise ValueError(f"observed must be ({N_PARTS}, 3) and present ({N_PARTS},)")
    present = present & np.isfinite(observed).all(axis=1)
    if present.sum() < 2:
        raise ValueError(f"{caller} needs at least 2 present markers")
    centroid = observed[present].mean(axis=0)
    return observed, present, centroid, np.where(present[:, None], observed - centroid, 0.0)


def knn_search(db_markers, db_angles, observed, present, prev1=None, prev2=None, k: int = 50,
               *, seed=None, heading: float | None = None, alpha: float = ALPHA,
               beta: float = BETA, sigma: float = SIGMA_M,
               n_blocks: int | None = None, parallel: bool | None = None,
               stats: dict | None = None) -> KnnResult:
    """The k database poses nearest to the observed markers, nearest first.

    db_markers: a `KnnDatabase` (then db_angles is ignored) or (N, 15, 3) canonical-pose markers
    with db_angles (N, 30 or 36); preparing costs a copy, so prepare once for repeated queries.
    observed (15, 3) metres, present (15,) bool (at least 2 present, NaN rows ignored).
    prev1, prev2: the last two reconstructed poses (36,) or body angles (30,); the smoothness
    term is used only when both are given. heading: the predicted heading (radians about +Y,
    e.g. 2 h_{-1} - h_{-2} of the last two poses) of the aligned pose: adds
    beta * 2 (1 - cos(yaw_n - heading)), the smoothness term's share for the root heading
    (module docstring); None leaves it out. seed: optional database rows (e.g. the previous
    neighbours) whose exact distances, with those of a strided sample of the database,
    initialise the pruning threshold; the result is exact either way. parallel: scan the
    database on numba's threads (None: when numba has more than one thread and the database has
    at least `PARALLEL_MIN_POSES` poses; module docstring). stats: optional dict that receives
    {"n_exact": poses given the exact distance}.
    """
    db = db_markers if isinstance(db_markers, KnnDatabase) else prepare_database(db_markers,
                                                                               db_angles)
    n = db.n_poses
    observed, present, obs_centroid, obs_c = _centred_observation(observed, present,
                                                                   "knn_search")
    if not alpha > 0.0 or beta < 0.0 or not sigma > 0.0:
        raise ValueError("knn_search needs alpha > 0, beta >= 0 and sigma > 0")
    k = int(k)
    if not 1 <= k <= n:
        raise ValueError(f"k must be in 1..{n}, got {k}")
    use_smooth = prev1 is not None and prev2 is not None and beta != 0.0
    pred = 2.0 * _body(prev1) - _body(prev2) if use_smooth else np.zeros(N_BODY)
    use_heading = heading is not None and beta != 0.0
    if use_heading and not np.isfinite(heading):
        raise ValueError("knn_search: heading must be finite")
    heading_cs = (np.array([np.cos(heading), np.sin(heading)]) if use_heading
                  else np.zeros(2))
    two_sigma2 = 2.0 * sigma * sigma

    threshold0 = np.inf
    # the threshold starts from the k-th best exact distance among the seeds and a strided
    # sample of the database (exact either way; the sample helps the first frame)
    seed = np.zeros(0, np.int64) if seed is None else np.asarray(seed, dtype=np.int64).ravel()
    probe = _probe_rows(seed, n, max(1, n // N_PROBE))
    marker_x = np.zeros(N_PARTS)
    if probe.shape[0] >= k:
        sd = np.empty(probe.shape[0])
        srt = np.empty((probe.shape[0], 6))
        _exact_many(db.markers_aos, db.angles, probe, obs_c, present, pred, use_smooth,
                    heading_cs, use_heading, alpha, beta, two_sigma2, sd, srt, marker_x)
        threshold0 = float(np.partition(sd, k - 1)[k - 1])
    # the leading markers: those with the largest residuals over the sample reject most poses
    # after a few factors of the product (module docstring)
    by_residual = np.flatnonzero(present)[np.argsort(-marker_x[present], kind="stable")]
    lead, rest = by_residual[:N_LEAD], by_residual[N_LEAD:]

    if parallel is None:
        parallel = n >= PARALLEL_MIN_POSES and numba.get_num_threads() > 1
    if n_blocks is None:
        n_blocks = 4 * numba.get_num_threads() if parallel else 1
    n_blocks = max(1, min(int(n_blocks), (n + k - 1) // k))
    block_start = np.arange(n_blocks + 1) * n // n_blocks  # integer linspace(0, n)
    heap_d = np.empty((n_blocks, k))
    heap_i = np.empty((n_blocks, k), dtype=np.int64)
    heap_size = np.zeros(n_blocks, dtype=np.int64)
    n_exact = np.zeros(n_blocks, dtype=np.int64)
    work = np.empty((n_blocks, 6, CHUNK), dtype=np.float32)
    pred_proj = db.angle_basis.T @ pred
    kernel = _knn_blocks if parallel else _knn_blocks_serial
    kernel(db.markers_soa, db.markers_aos, db.angles, db.angle_proj, obs_c, present, lead, rest,
           pred, pred_proj, use_smooth, heading_cs, use_heading, alpha, beta, two_sigma2, threshold0,
           block_start, heap_d, heap_i, heap_size, work, n_exact)
    sizes = heap_size.tolist()
    cand_d = np.concatenate([heap_d[b, :sizes[b]] for b in range(n_blocks)])
    cand_i = np.concatenate([heap_i[b, :sizes[b]] for b in range(n_blocks)])
    order = np.lexsort((cand_i, cand_d))[:k]
    idx = cand_i[order]
    if stats is not None:
        stats["n_exact"] = int(n_exact.sum())
    # yaw and translation of the winners (cheap, serial)
    dist = np.empty(idx.shape[0])
    rt = np.empty((idx.shape[0], 6))
    _exact_many(db.markers_aos, db.angles, idx, obs_c, present, pred, use_smooth, heading_cs,
                use_heading, alpha, beta, two_sigma2, dist, rt, np.empty(0))
    yaw = rt[:, 0].copy()
    c, s = np.cos(yaw), np.sin(yaw)
    cen = db.centroids[idx]
    # a ~= R (b - cen) + t_c + obs_centroid  =>  t = t_c + obs_centroid - R cen
    rot_cen = np.stack([c * cen[:, 0] + s * cen[:, 2], cen[:, 1], -s * cen[:, 0] + c * cen[:, 2]],
                       axis=1)
    translation = rt[:, 1:4] + obs_centroid - rot_cen
    return KnnResult(idx, dist, yaw, translation)


def marker_distances(db: KnnDatabase, observed, present, indices, *, alpha: float = ALPHA,
                     sigma: float = SIGMA_M) -> np.ndarray:
    """The markers' term of the KNN distance (alpha x Lorentzian after the rigid alignment,
    no smoothness) of the given database rows, e.g. a search's neighbours: (len(indices),)."""
    _, present, _, obs_c = _centred_observation(observed, present, "marker_distances")
    indices = np.asarray(indices, dtype=np.int64).ravel()
    out = np.empty(indices.shape[0])
    _exact_many(db.markers_aos, db.angles, indices, obs_c, present, np.zeros(N_BODY), False,
                np.zeros(2), False, alpha, 0.0, 2.0 * sigma * sigma, out,
                np.empty((indices.shape[0], 6)), np.empty(0))
    return out


def warmup(threaded: bool = True) -> None:
    """Compile the kernels on a tiny database; threaded=False leaves out the threaded scan,
    which `knn_search` uses only for databases of `PARALLEL_MIN_POSES` or more (4 s of the
    first run's compiling here)."""
    rng = np.random.default_rng(0)
    markers = rng.normal(size=(8, N_PARTS, 3))
    angles = rng.normal(size=(8, N_BODY))
    db = prepare_database(markers, angles)
    present = np.ones(N_PARTS, dtype=bool)
    present[0] = False
    knn_search(db, None, markers[0], present, k=2)
    marker_distances(db, markers[0], present, np.arange(3))
    for parallel in (False, True) if threaded else (False,):
        knn_search(db, None, markers[0], present, k=2, parallel=parallel)
        knn_search(db, None, markers[0], present, angles[0], angles[1], k=2, seed=np.arange(4),
                   heading=0.5, parallel=parallel)
