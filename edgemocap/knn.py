"""Step 5: online K-nearest-neighbour search in the pose database.

    d(a, q_n) = alpha * rho(a - R(a, a_n) a_n) + beta * || q_n - 2 q_{-1} + q_{-2} ||^2

a (15, 3): observed markers (world, Y up, metres); a_n: markers of database pose q_n (forward
kinematics of the canonical pose on the actor's skeleton); R(a, a_n): the rotation about the
world Y axis plus translation that aligns a_n onto a in the least-squares sense over the
present markers (closed form: 2D Procrustes in XZ, mean offset in Y); rho(e) =
sum_i log(1 + |e_i|^2 / (2 sigma^2)) over present markers. The smoothness term uses the body
angles only (`BODY_ANGLES`, radians), since database poses have no heading. Missing markers are
dropped from both the alignment and rho.

Speed (exact, no approximation): the squared distance after the least-squares alignment,
D = sum_i |e_i|^2, is a cheap function of a few dot products, computed for a chunk of poses at
once on a structure-of-arrays copy of the database (vectorised over poses). Since log(1 + x) is
subadditive, rho(e) >= log(1 + D / (2 sigma^2)); a pose whose bound (plus its exact smoothness
term) is not below the current K-th best distance cannot enter the top K and is skipped. Only
the survivors get the exact Lorentzian, in float64, while their chunk is still in cache. The
threshold starts from the exact distances of optional `seed` poses (e.g. the previous frame's
neighbours), so most of the database is rejected by the bound alone.

Parallel: the database is split into contiguous blocks, one bounded max-heap per block
(`prange` over blocks), heaps merged at the end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from edgemocap._numba import jit, jit_fast, pjit, prange
from edgemocap.frames import N_PARTS
from edgemocap.skeleton.pose import BODY_ANGLES, N_DOF

ALPHA = 0.75
BETA = 0.25
SIGMA_M = 0.05
N_BODY = BODY_ANGLES.stop - BODY_ANGLES.start  # 30
CHUNK = 256  # poses per vectorised chunk: 15 * 3 * 256 float32 = 46 KB, stays in L2
_BOUND_SLACK = 1e-6  # m^2, absorbs float32 rounding of the bound (keeps the search exact)


@dataclass(frozen=True)
class KnnDatabase:
    """The database in the layout the kernel reads (built once per actor by `prepare_database`).

    markers_soa: (15, 3, N) float32 metres, each pose's markers minus `centroids[n]`.
    centroids: (N, 3) float64 metres, the mean of all 15 markers of pose n (canonical frame).
    angles_soa: (30, N) float32 radians, body angles q_n[6:36].
    """

    markers_soa: np.ndarray
    centroids: np.ndarray
    angles_soa: np.ndarray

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
    markers = np.asarray(db_markers, dtype=np.float64)
    if markers.ndim != 3 or markers.shape[1:] != (N_PARTS, 3):
        raise ValueError(f"db_markers must be (N, {N_PARTS}, 3), got {markers.shape}")
    angles = np.asarray(db_angles)
    if angles.ndim == 2 and angles.shape[1] == N_DOF:
        angles = angles[:, BODY_ANGLES]
    if angles.shape != (markers.shape[0], N_BODY):
        raise ValueError(f"db_angles must be (N, {N_BODY}) or (N, {N_DOF}), got {angles.shape}")
    if not np.isfinite(markers).all():
        raise ValueError("db_markers must be finite")
    centroids = markers.mean(axis=1)
    centred = markers - centroids[:, None, :]
    soa = np.ascontiguousarray(centred.transpose(1, 2, 0), dtype=np.float32)
    return KnnDatabase(soa, np.ascontiguousarray(centroids),
                       np.ascontiguousarray(angles.T, dtype=np.float32))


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
def _exact_one(soa, n, obs_c, present, two_sigma2, out_rt):
    """Exact Lorentzian of pose n (float64) against centred observed markers obs_c.

    Writes yaw, then the centred-frame translation (3,) into out_rt[0:4]; returns rho."""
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
        bx = np.float64(soa[i, 0, n])
        by = np.float64(soa[i, 1, n])
        bz = np.float64(soa[i, 2, n])
        cbx += bx
        cby += by
        cbz += bz
        s += obs_c[i, 0] * bz - obs_c[i, 2] * bx
        c += obs_c[i, 0] * bx + obs_c[i, 2] * bz
    cbx /= n_present
    cby /= n_present
    cbz /= n_present
    theta = np.arctan2(s, c)
    ct = np.cos(theta)
    st = np.sin(theta)
    rho = 0.0
    for i in range(obs_c.shape[0]):
        if not present[i]:
            continue
        bx = np.float64(soa[i, 0, n]) - cbx
        by = np.float64(soa[i, 1, n]) - cby
        bz = np.float64(soa[i, 2, n]) - cbz
        ex = obs_c[i, 0] - (ct * bx + st * bz)
        ey = obs_c[i, 1] - by
        ez = obs_c[i, 2] - (-st * bx + ct * bz)
        rho += np.log(1.0 + (ex * ex + ey * ey + ez * ez) / two_sigma2)
    out_rt[0] = theta
    # observed centroid is 0 here: t = -R cb (the caller adds the observed centroid back)
    out_rt[1] = -(ct * cbx + st * cbz)
    out_rt[2] = -cby
    out_rt[3] = -(-st * cbx + ct * cbz)
    return rho


@jit_fast
def _accumulate(ax, ay, az, bxs, bys, bzs, acc_s, acc_c, acc_y, acc_x1, acc_y1, acc_z1, acc_ss):
    """One marker's contribution to the per-pose dot products of a chunk (vectorised)."""
    for j in range(bxs.shape[0]):
        x = bxs[j]
        y = bys[j]
        z = bzs[j]
        acc_s[j] += ax * z - az * x
        acc_c[j] += ax * x + az * z
        acc_y[j] += ay * y
        acc_x1[j] += x
        acc_y1[j] += y
        acc_z1[j] += z
        acc_ss[j] += x * x + y * y + z * z


@jit
def _smooth_one(angles_soa, n, pred):
    acc = 0.0
    for j in range(angles_soa.shape[0]):
        e = np.float64(angles_soa[j, n]) - pred[j]
        acc += e * e
    return acc


@pjit
def _knn_blocks(soa, angles_soa, obs_c, present, pred, use_smooth, alpha, beta, two_sigma2,
                threshold0, block_start, heap_d, heap_i, heap_size, work, n_exact):
    """prange over blocks; block b scans poses block_start[b]:block_start[b+1] chunk by chunk."""
    n_blocks = block_start.shape[0] - 1
    n_markers = obs_c.shape[0]
    n_present = 0
    a2 = 0.0
    for i in range(n_markers):
        if present[i]:
            n_present += 1
            a2 += obs_c[i, 0] ** 2 + obs_c[i, 1] ** 2 + obs_c[i, 2] ** 2
    inv_np = np.float32(1.0 / n_present)
    a2f = np.float32(a2)
    obs32 = obs_c.astype(np.float32)
    pred32 = pred.astype(np.float32)
    for b in prange(n_blocks):
        hd = heap_d[b]
        hi = heap_i[b]
        size = 0
        exact_count = 0
        acc = work[b]  # (7, CHUNK) float32: S, C, Y, sum x, sum y, sum z, sum |b|^2
        sm = np.zeros(acc.shape[1], dtype=np.float32)
        rt = np.empty(4)
        n0 = block_start[b]
        end = block_start[b + 1]
        while n0 < end:
            n1 = min(n0 + acc.shape[1], end)
            m = n1 - n0
            acc_s = acc[0]
            acc_c = acc[1]
            acc_y = acc[2]
            acc_x1 = acc[3]
            acc_y1 = acc[4]
            acc_z1 = acc[5]
            acc_ss = acc[6]
            acc_s[:] = 0.0
            acc_c[:] = 0.0
            acc_y[:] = 0.0
            acc_x1[:] = 0.0
            acc_y1[:] = 0.0
            acc_z1[:] = 0.0
            acc_ss[:] = 0.0
            for i in range(n_markers):
                if not present[i]:
                    continue
                _accumulate(obs32[i, 0], obs32[i, 1], obs32[i, 2], soa[i, 0, n0:n1],
                            soa[i, 1, n0:n1], soa[i, 2, n0:n1], acc_s, acc_c, acc_y, acc_x1,
                            acc_y1, acc_z1, acc_ss)
            if use_smooth:
                for j in range(m):
                    sm[j] = 0.0
                for d in range(angles_soa.shape[0]):
                    p = pred32[d]
                    row = angles_soa[d, n0:n1]
                    for j in range(m):
                        e = row[j] - p
                        sm[j] += e * e
            thr = threshold0
            if size == hd.shape[0] and hd[0] < thr:
                thr = hd[0]
            for j in range(m):
                cx = acc[3, j] * inv_np
                cy = acc[4, j] * inv_np
                cz = acc[5, j] * inv_np
                rot = np.sqrt(acc[0, j] * acc[0, j] + acc[1, j] * acc[1, j])
                dsq = (a2f + acc[6, j] - n_present * (cx * cx + cy * cy + cz * cz)
                       - 2.0 * rot - 2.0 * acc[2, j])
                smooth = 0.0
                if use_smooth:
                    smooth = beta * np.float64(sm[j])
                bound = smooth
                dlb = np.float64(dsq) - _BOUND_SLACK
                if dlb > 0.0:
                    bound += alpha * np.log(1.0 + dlb / two_sigma2)
                if bound >= thr:
                    continue
                n = n0 + j
                exact_count += 1
                d = alpha * _exact_one(soa, n, obs_c, present, two_sigma2, rt)
                if use_smooth:
                    d += beta * _smooth_one(angles_soa, n, pred)
                if d > threshold0:
                    continue
                size = _heap_push(hd, hi, size, d, n)
                if size == hd.shape[0] and hd[0] < thr:
                    thr = hd[0]
            n0 = n1
        heap_size[b] = size
        n_exact[b] = exact_count


@jit
def _exact_many(soa, angles_soa, indices, obs_c, present, pred, use_smooth, alpha, beta,
                two_sigma2, out_d, out_rt):
    for r in range(indices.shape[0]):
        n = indices[r]
        d = alpha * _exact_one(soa, n, obs_c, present, two_sigma2, out_rt[r])
        if use_smooth:
            d += beta * _smooth_one(angles_soa, n, pred)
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


def knn_search(db_markers, db_angles, observed, present, prev1=None, prev2=None, k: int = 50,
               *, seed=None, alpha: float = ALPHA, beta: float = BETA, sigma: float = SIGMA_M,
               n_blocks: int | None = None, stats: dict | None = None) -> KnnResult:
    """The k database poses nearest to the observed markers, nearest first.

    db_markers: a `KnnDatabase` (then db_angles is ignored) or (N, 15, 3) canonical-pose markers
    with db_angles (N, 30 or 36); preparing costs a copy, so prepare once for repeated queries.
    observed (15, 3) metres, present (15,) bool (at least 2 present, NaN rows ignored).
    prev1, prev2: the last two reconstructed poses (36,) or body angles (30,); the smoothness
    term is used only when both are given. seed: optional database rows (e.g. the previous
    neighbours) whose exact distances initialise the pruning threshold; the result is exact
    either way. stats: optional dict that receives {"n_exact": poses given the exact distance}.
    """
    db = db_markers if isinstance(db_markers, KnnDatabase) else prepare_database(db_markers,
                                                                               db_angles)
    n = db.n_poses
    present = np.asarray(present, dtype=np.bool_).ravel()
    observed = np.asarray(observed, dtype=np.float64)
    if observed.shape != (N_PARTS, 3) or present.shape != (N_PARTS,):
        raise ValueError(f"observed must be ({N_PARTS}, 3) and present ({N_PARTS},)")
    present = present & np.isfinite(observed).all(axis=1)
    if present.sum() < 2:
        raise ValueError("knn_search needs at least 2 present markers")
    k = int(k)
    if not 1 <= k <= n:
        raise ValueError(f"k must be in 1..{n}, got {k}")
    use_smooth = prev1 is not None and prev2 is not None and beta != 0.0
    pred = 2.0 * _body(prev1) - _body(prev2) if use_smooth else np.zeros(N_BODY)
    obs_centroid = observed[present].mean(axis=0)
    obs_c = np.where(present[:, None], observed - obs_centroid, 0.0)
    two_sigma2 = 2.0 * sigma * sigma

    threshold0 = np.inf
    if seed is not None:
        seed = np.unique(np.asarray(seed, dtype=np.int64))
        seed = seed[(seed >= 0) & (seed < n)]
        if seed.shape[0] >= k:
            sd = np.empty(seed.shape[0])
            srt = np.empty((seed.shape[0], 4))
            _exact_many(db.markers_soa, db.angles_soa, seed, obs_c, present, pred, use_smooth,
                        alpha, beta, two_sigma2, sd, srt)
            threshold0 = float(np.partition(sd, k - 1)[k - 1])

    if n_blocks is None:
        n_blocks = 4 * numba.get_num_threads()
    n_blocks = max(1, min(int(n_blocks), (n + k - 1) // k))
    block_start = np.linspace(0, n, n_blocks + 1).astype(np.int64)
    heap_d = np.empty((n_blocks, k))
    heap_i = np.empty((n_blocks, k), dtype=np.int64)
    heap_size = np.zeros(n_blocks, dtype=np.int64)
    n_exact = np.zeros(n_blocks, dtype=np.int64)
    work = np.empty((n_blocks, 7, CHUNK), dtype=np.float32)
    _knn_blocks(db.markers_soa, db.angles_soa, obs_c, present, pred, use_smooth, alpha, beta,
                two_sigma2, threshold0, block_start, heap_d, heap_i, heap_size, work, n_exact)
    cand_d = np.concatenate([heap_d[b, :heap_size[b]] for b in range(n_blocks)])
    cand_i = np.concatenate([heap_i[b, :heap_size[b]] for b in range(n_blocks)])
    order = np.lexsort((cand_i, cand_d))[:k]
    idx = cand_i[order]
    if stats is not None:
        stats["n_exact"] = int(n_exact.sum())
    # yaw and translation of the winners (cheap, serial)
    dist = np.empty(idx.shape[0])
    rt = np.empty((idx.shape[0], 4))
    _exact_many(db.markers_soa, db.angles_soa, idx, obs_c, present, pred, use_smooth, alpha,
                beta, two_sigma2, dist, rt)
    yaw = rt[:, 0].copy()
    c, s = np.cos(yaw), np.sin(yaw)
    cen = db.centroids[idx]
    # a ~= R (b - cen) + t_c + obs_centroid  =>  t = t_c + obs_centroid - R cen
    rot_cen = np.stack([c * cen[:, 0] + s * cen[:, 2], cen[:, 1], -s * cen[:, 0] + c * cen[:, 2]],
                       axis=1)
    translation = rt[:, 1:4] + obs_centroid - rot_cen
    return KnnResult(idx, dist, yaw, translation)


def warmup() -> None:
    """Compile the kernels on a tiny database."""
    rng = np.random.default_rng(0)
    markers = rng.normal(size=(8, N_PARTS, 3))
    angles = rng.normal(size=(8, N_BODY))
    db = prepare_database(markers, angles)
    present = np.ones(N_PARTS, dtype=bool)
    present[0] = False
    knn_search(db, None, markers[0], present, k=2)
    knn_search(db, None, markers[0], present, angles[0], angles[1], k=2, seed=np.arange(4))
