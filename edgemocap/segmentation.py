"""Person segmentation from a raw depth frame (no SDK user mask).

Steps, all in the camera frame (OpenCV: x right, y down, z forward, metres):

1. Floor: RANSAC plane through 3 back-projected points from a sparse grid over the lower part
   of the image, kept only if its normal is within `floor_max_tilt_deg` of camera up (-y) and
   the camera is above it; refit by least squares on its inliers. The previous frame's plane is
   re-used (refit only) while it still has most of its inliers, which is the common case and
   costs one pass over the grid.
2. Candidates, on a 2x downsampled grid: valid depth, nearer than `max_depth_m`, and more than
   `floor_margin_m` above the floor.
3. Connected components with depth-aware 8-connectivity (neighbours join only if
   |dz| < `connect_dz_m` + `connect_dz_per_m` * z), so a second person further back or a wall
   behind the performer stays separate. Each component's extent is measured in the world frame
   (height, width across, depth along); person-sized components near the image's centre line
   are scored by pixel count, with a bonus for overlap with the previous frame's mask.
4. Components split off the winner by self-occlusion (a raised leg in front of the hips) are
   merged back: touching it in the image (within 2 cells, across holes at the depth edge)
   with a step under `merge_dz_m`, not behind its depth span by more than
   `merge_depth_margin_m`, and the union still person-sized. A second person 0.5 m or more
   behind fails the step or the span.
5. The kept components are brought back to full resolution (each pixel checked against its
   grid cell's depth).

World frame (`world_from_camera`): Y = floor normal (up), X = camera x projected onto the floor,
Z = X x Y (horizontal, towards the camera), origin = the camera centre's foot on the floor.
Without a floor: Y = camera up (-y), X = camera x, Z = -z, origin at the camera.

All kernels here are serial: each pass is well under a millisecond, and on a 2-core box shared
with the camera thread a parallel region waits for a descheduled worker (measured: 1.3 ms serial
vs 16 ms with 2 OpenMP threads while another process kept one core busy).
Per 640x480 frame (demo walk, performer 2-4 m, floor re-used, shared 2-core box at load ~5):
~1.2 ms, of which floor 0.15, grid candidates 0.15, labelling 0.27, component stats 0.19, full
mask ~0.4; the camera -> world transform is a kernel (the NumPy version cost 0.1 ms).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from edgemocap._numba import jit
from edgemocap.errors import ConfigError
from edgemocap.frames import CameraIntrinsics

# a full-resolution pixel may join through its own grid cell or one of its 4 neighbours
_NEIGHBOUR_DI = np.array([0, 0, 1, 0, -1], dtype=np.int64)
_NEIGHBOUR_DJ = np.array([0, 1, 0, -1, 0], dtype=np.int64)


@dataclass(frozen=True)
class SegmentationParams:
    """Tunable values of `segment_person`. Distances in metres, angles in degrees."""

    max_depth_m: float = 5.0  # background cut: farther pixels are never the person
    floor_search_from: float = 0.35  # fraction of the image height where the floor search starts
    floor_grid_step_px: int = 8  # spacing of the floor-search sample grid
    floor_max_tilt_deg: float = 35.0  # plane normal vs camera up
    floor_inlier_m: float = 0.03
    floor_min_points: int = 120  # inliers needed to accept a floor
    floor_ransac_iterations: int = 80
    floor_reuse_fraction: float = 0.7  # reuse previous plane if it keeps this share of inliers
    # points closer to the floor than this are floor. Probed at 0.03 (tuning motions, three
    # seeds, the tracker with its look-ahead; deg / MPJPE mm / mAP %, 0.05 -> 0.03): treadmill
    # 1.32 / 6.8 / 99.8 both (the feet's four DoFs 0.1-0.3 deg better, the humerus twists
    # worse), crossing the room 2.50 / 15.3 / 90.6 -> 2.49 / 16.1 / 90.5, turning 1.94 / 10.5 /
    # 98.7 -> 1.91 / 10.6 / 98.6, back start 2.20 / 12.6 -> 2.10 / 12.2, random builds 2.22 /
    # 14.2 -> 2.14 / 13.6: mixed, and a real Kinect's depth steps at 3-4 m (about 2.5-4.5 cm, which
    # the Kinect-like renders do not model) would lift floor pixels over 3 cm: kept at 0.05
    floor_margin_m: float = 0.05
    # depth step that still connects neighbouring grid cells: loose enough that sensor noise at
    # 3-4 m (2 cm) and self-occlusion steps (an arm before the torso) do not split the person,
    # tight enough to keep a second person 0.5 m or more behind apart
    connect_dz_m: float = 0.12
    connect_dz_per_m: float = 0.03  # ... plus this much per metre of depth (slanted surfaces)
    eight_connected: bool = False  # 4-connectivity is ~1.5x cheaper; limbs are cells wide
    min_height_m: float = 0.8  # person-like vertical extent
    # ... or this much for a part at least half on the previous frame's mask (see _segment):
    # the performer came close and the legs left the view (held-out frames cut at mid-thigh,
    # no floor in view, 10 fps: the person was lost or another component taken in 42 of 128
    # frames before, 17 with this; whole frames unchanged)
    min_height_tracked_m: float = 0.45
    max_height_m: float = 2.3
    max_width_m: float = 2.4  # across the view: the T-pose arm span of a 1.95 m performer
    max_depth_extent_m: float = 1.5  # along the view (rejects side walls)
    min_cells: int = 60  # components smaller than this (on the 2x grid) are ignored
    # |column centroid - cx| / (width / 2): beyond it a component is not the performer. A
    # performer walking into view from the side has its centroid near the edge while most of the
    # body is in view (the bundled walk 83% in view at 0.91); 0.85 lost such frames. Tuning
    # motions crossing the room (`eval --travel`, 14 x 120 frames): 0.85 / 0.90 / 0.95 / 1.0 gave
    # 77.8 / 79.0 / 79.7 / 79.5% within 10 cm (67.7 / 66.4 / 67.7 / 74.6 mm on tracked frames);
    # treadmill runs unchanged. Central components still win by the score's offset factor.
    max_center_offset: float = 0.95
    max_fill: float = 0.8  # components covering more of their image bounding box are boxes
    previous_bonus: float = 4.0  # score multiplier for full overlap with the previous mask
    # self-occlusion can split the person (a kick: the raised leg in front of the hips cuts the
    # upper body off); a component touching the chosen one across a step under merge_dz_m, not
    # behind its depth span by more than merge_depth_margin_m, the union person-sized, joins it
    merge_dz_m: float = 0.45
    merge_depth_margin_m: float = 0.3
    merge_min_cells: int = 12
    # when no component is person-like, one retry with the connection step scaled by this: an
    # outstretched hand near a wall joins the performer to it at the normal step (a T-pose
    # 3.2 m away, 1.4 m off the camera's axis: the person was lost in 8 of 12 frames)
    retry_connect_scale: float = 0.4

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not np.isfinite(value) or value < 0:
                raise ConfigError(f"segmentation.{f.name} must be a finite number >= 0, got {value!r}")
        if not 0.0 <= self.floor_search_from < 1.0:
            raise ConfigError("segmentation.floor_search_from must be in [0, 1)")
        if self.floor_grid_step_px < 1 or self.floor_ransac_iterations < 1:
            raise ConfigError("segmentation.floor_grid_step_px and floor_ransac_iterations must be >= 1")
        if not 0.0 < self.floor_max_tilt_deg < 90.0:
            raise ConfigError("segmentation.floor_max_tilt_deg must be in (0, 90)")
        if self.min_height_m >= self.max_height_m:
            raise ConfigError("segmentation.min_height_m must be below max_height_m")
        if self.max_depth_m <= 0:
            raise ConfigError("segmentation.max_depth_m must be > 0")
        if self.retry_connect_scale > 1.0:
            raise ConfigError("segmentation.retry_connect_scale must be in [0, 1] (0 or 1: no retry)")


@dataclass(frozen=True)
class Segmentation:
    """The person mask of one frame and the floor found on the way.

    mask: (H, W) bool, True = the tracked person.
    floor_plane: (4,) float64 (nx, ny, nz, d), n . p + d = 0 for camera-frame points p (metres),
        n unit, pointing up (towards the camera's side, d > 0 = camera height); None if no floor.
    world_from_camera: (4, 4) float64 rigid transform camera frame -> world frame (module doc).
    n_pixels: number of True pixels in mask.
    bbox: (top, left, bottom, right) int, full-resolution pixels, bottom/right exclusive;
        (0, 0, 0, 0) when the mask is empty.
    floor_inliers: number of floor-grid samples on the plane (0 when no floor); lets the next
        frame decide whether the plane still fits.
    """

    mask: np.ndarray
    floor_plane: np.ndarray | None
    world_from_camera: np.ndarray
    n_pixels: int
    bbox: tuple
    floor_inliers: int = 0

    @property
    def camera_height_m(self) -> float | None:
        return None if self.floor_plane is None else float(self.floor_plane[3])


# --------------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------------


@jit
def _floor_samples(depth, fx, fy, cx, cy, row0, step, max_depth):
    """Back-project a sparse grid of the image's lower part: (n, 3) float64."""
    h, w = depth.shape
    nr = (h - row0 + step - 1) // step
    nc = (w + step - 1) // step
    out = np.empty((nr * nc, 3))
    n = 0
    off = step // 2
    for r in range(row0 + off, h, step):
        for c in range(off, w, step):
            z = depth[r, c]
            if z > 0.0 and z < max_depth:
                out[n, 0] = (c - cx) * z / fx
                out[n, 1] = (r - cy) * z / fy
                out[n, 2] = z
                n += 1
    return out[:n]


@jit
def _count_inliers(pts, plane, tol):
    n = 0
    for i in range(pts.shape[0]):
        dist = plane[0] * pts[i, 0] + plane[1] * pts[i, 1] + plane[2] * pts[i, 2] + plane[3]
        if abs(dist) < tol:
            n += 1
    return n


@jit
def _ransac_plane(pts, iterations, tol, cos_tilt, seed):
    """Best plane (4,) by inlier count among 3-point hypotheses whose normal is within the tilt
    of camera up (0, -1, 0) and which pass below the camera (d > 0). count 0 = none found."""
    n = pts.shape[0]
    best = np.zeros(4)
    best_count = 0
    if n < 3:
        return best, 0
    state = np.uint64(seed * 2654435761 + 88172645463325252)
    for _ in range(iterations):
        idx = np.empty(3, np.int64)
        for k in range(3):
            # xorshift64
            state ^= state << np.uint64(13)
            state ^= state >> np.uint64(7)
            state ^= state << np.uint64(17)
            idx[k] = np.int64(state % np.uint64(n))
        if idx[0] == idx[1] or idx[1] == idx[2] or idx[0] == idx[2]:
            continue
        a = pts[idx[0]]
        b = pts[idx[1]]
        c = pts[idx[2]]
        e1 = b - a
        e2 = c - a
        nx = e1[1] * e2[2] - e1[2] * e2[1]
        ny = e1[2] * e2[0] - e1[0] * e2[2]
        nz = e1[0] * e2[1] - e1[1] * e2[0]
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        if norm < 1e-9:
            continue
        if ny > 0.0:  # point up = towards -y
            norm = -norm
        nx /= norm
        ny /= norm
        nz /= norm
        if -ny < cos_tilt:
            continue
        d = -(nx * a[0] + ny * a[1] + nz * a[2])
        if d <= 0.05:
            continue
        count = 0
        for i in range(n):
            if abs(nx * pts[i, 0] + ny * pts[i, 1] + nz * pts[i, 2] + d) < tol:
                count += 1
        if count > best_count:
            best_count = count
            best[0] = nx
            best[1] = ny
            best[2] = nz
            best[3] = d
    return best, best_count


@jit
def _grid_candidates(depth, fx, fy, cx, cy, plane, has_floor, margin, max_depth, zgrid):
    """zgrid[i, j] = depth of pixel (2i, 2j) if it is a candidate, else 0."""
    h2, w2 = zgrid.shape
    for i in range(h2):
        r = 2 * i
        by = (r - cy) / fy
        for j in range(w2):
            c = 2 * j
            z = depth[r, c]
            ok = z > 0.0 and z < max_depth
            if ok and has_floor:
                bx = (c - cx) / fx
                height = z * (plane[0] * bx + plane[1] * by + plane[2]) + plane[3]
                ok = height > margin
            zgrid[i, j] = z if ok else 0.0


@jit
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@jit
def _union(parent, a, b):
    """Join the sets of provisional labels a and b; the smaller label becomes the root."""
    ra = _find(parent, a)
    rb = _find(parent, b)
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb
    return min(ra, rb)


@jit
def _connected(a, b, dz0, dz1):
    if b <= 0.0:
        return False
    return abs(a - b) < dz0 + dz1 * a


@jit
def _components(zgrid, dz0, dz1, eight, parent, comp):
    """Label depth-connected components of zgrid > 0 (one raster scan with provisional labels
    and union-find over the labels, then a relabelling pass). comp[i, j] = component id, or -1.
    Returns the number of components; ids are in raster order of their first cell."""
    h2, w2 = zgrid.shape
    n_prov = 0
    for i in range(h2):
        for j in range(w2):
            z = zgrid[i, j]
            if z <= 0.0:
                comp[i, j] = -1
                continue
            lab = -1
            if j > 0 and _connected(z, zgrid[i, j - 1], dz0, dz1):
                lab = comp[i, j - 1]
            if i > 0:
                for dj in range(-1 if eight else 0, 2 if eight else 1):
                    jj = j + dj
                    if jj < 0 or jj >= w2:
                        continue
                    if _connected(z, zgrid[i - 1, jj], dz0, dz1):
                        other = comp[i - 1, jj]
                        if lab < 0:
                            lab = other
                        elif other != lab:
                            lab = _union(parent, lab, other)
            if lab < 0:
                lab = n_prov
                parent[lab] = lab
                n_prov += 1
            comp[i, j] = lab
    # parents always point to smaller labels: one increasing pass resolves every root
    n = 0
    for k in range(n_prov):
        if parent[k] == k:
            parent[k] = -(n + 1)  # final id n, encoded negative to mark roots
            n += 1
        else:
            root = parent[k]
            while root >= 0:
                root = parent[root]
            parent[k] = root
    for i in range(h2):
        for j in range(w2):
            lab = comp[i, j]
            if lab >= 0:
                comp[i, j] = -parent[lab] - 1
    return n


@jit
def _component_stats(zgrid, comp, n_comp, fx, fy, cx, cy, rot, trans, prev_mask, has_prev):
    """Per component: 0 count, 1 column sum, 2 rmin, 3 rmax, 4 cmin, 5 cmax, 6/7 world x min/max,
    8/9 world y min/max, 10/11 world z min/max, 12 cells inside the previous mask.
    Only every second grid row is visited (extents are within one cell, 2 image rows; counts
    and sums are of the visited cells): this pass is the costliest after the labelling."""
    stats = np.empty((n_comp, 13))
    for k in range(n_comp):
        for q in range(1, 13, 2):
            stats[k, q - 1] = -1e9
            stats[k, q] = -1e9
        stats[k, 0] = 0.0
        stats[k, 1] = 0.0
        stats[k, 12] = 0.0
    # minima are stored negated so every update is a max
    h2, w2 = zgrid.shape
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    for i in range(0, h2, 2):
        by = (2 * i - cy) / fy
        for j in range(w2):
            k = comp[i, j]
            if k < 0:
                continue
            z = np.float64(zgrid[i, j])
            px = (2 * j - cx) / fx * z
            py = by * z
            wx = r00 * px + r01 * py + r02 * z + trans[0]
            wy = r10 * px + r11 * py + r12 * z + trans[1]
            wz = r20 * px + r21 * py + r22 * z + trans[2]
            stats[k, 0] += 1.0
            stats[k, 1] += j
            stats[k, 2] = max(stats[k, 2], -i)
            stats[k, 3] = max(stats[k, 3], i)
            stats[k, 4] = max(stats[k, 4], -j)
            stats[k, 5] = max(stats[k, 5], j)
            stats[k, 6] = max(stats[k, 6], -wx)
            stats[k, 7] = max(stats[k, 7], wx)
            stats[k, 8] = max(stats[k, 8], -wy)
            stats[k, 9] = max(stats[k, 9], wy)
            stats[k, 10] = max(stats[k, 10], -wz)
            stats[k, 11] = max(stats[k, 11], wz)
            if has_prev and prev_mask[2 * i, 2 * j]:
                stats[k, 12] += 1.0
    for k in range(n_comp):
        for q in range(2, 12, 2):
            stats[k, q] = -stats[k, q]
    return stats


@jit
def _kept(comp, keep, i, j):
    k = comp[i, j]
    return k >= 0 and keep[k]


@jit
def _pixel_joins(z, i, j, keep, zgrid, comp, dz0, dz1):
    h2, w2 = zgrid.shape
    for q in range(5):
        ii = i + _NEIGHBOUR_DI[q]
        jj = j + _NEIGHBOUR_DJ[q]
        if ii < 0 or jj < 0 or ii >= h2 or jj >= w2:
            continue
        if _kept(comp, keep, ii, jj) and _connected(z, zgrid[ii, jj], dz0, dz1):
            return True
    return False


@jit
def _full_mask(depth, fx, fy, cx, cy, plane, has_floor, margin, max_depth, zgrid, comp, keep,
               dz0, dz1, i0, i1, j0, j1, mask):
    """Full-resolution mask for grid cells i0:i1, j0:j1: a pixel joins when its own grid cell
    or a 4-neighbour cell belongs to a kept component (`keep[id]`) at a connected depth (and
    it is off the floor). Cells with no kept component among themselves and their neighbours
    are skipped whole.
    Returns (n_pixels, top, left, bottom, right) with bottom/right exclusive."""
    h, w = depth.shape
    h2, w2 = zgrid.shape
    n = 0
    top, left, bottom, right = h, w, 0, 0
    for i in range(i0, i1):
        for j in range(j0, j1):
            near = _kept(comp, keep, i, j)
            if not near:
                near = ((i > 0 and _kept(comp, keep, i - 1, j)) or (i + 1 < h2 and _kept(comp, keep, i + 1, j))
                        or (j > 0 and _kept(comp, keep, i, j - 1))
                        or (j + 1 < w2 and _kept(comp, keep, i, j + 1)))
            if not near:
                continue
            for r in range(2 * i, min(2 * i + 2, h)):
                by = (r - cy) / fy
                for c in range(2 * j, min(2 * j + 2, w)):
                    z = depth[r, c]
                    if not (z > 0.0 and z < max_depth):
                        continue
                    if not _pixel_joins(z, i, j, keep, zgrid, comp, dz0, dz1):
                        continue
                    if has_floor:
                        bx = (c - cx) / fx
                        if z * (plane[0] * bx + plane[1] * by + plane[2]) + plane[3] <= margin:
                            continue
                    mask[r, c] = True
                    n += 1
                    top = min(top, r)
                    bottom = max(bottom, r + 1)
                    left = min(left, c)
                    right = max(right, c + 1)
    if n == 0:
        return 0, 0, 0, 0, 0
    return n, top, left, bottom, right


@jit
def _choose_component(stats, width, cx, limits, min_height, excluded, min_overlap=0.0):
    """Index of the best person-like component at least `min_height` tall, not `excluded` and
    with at least `min_overlap` of its cells on the previous mask, or -1. limits: min_cells,
    min/max height, max width, max depth extent, max centre offset, max fill, previous bonus,
    tracked min height."""
    best = -1
    best_score = -1.0
    for k in range(stats.shape[0]):
        if excluded[k]:
            continue
        s = stats[k]
        count = 2.0 * s[0]  # stats visit every second grid row
        if count < limits[0] or s[12] < min_overlap * s[0]:
            continue
        height = s[9] - s[8]
        if height < min_height or height > limits[2]:
            continue
        if s[7] - s[6] > limits[3] or s[11] - s[10] > limits[4]:
            continue
        offset = abs(2.0 * s[1] / s[0] - cx) / (0.5 * width)
        if offset > limits[5]:
            continue
        # share of the image-space bounding box covered: a person (head narrower than the
        # shoulders, a gap between the legs) covers well under a box or cabinet front
        fill = count / ((s[3] - s[2] + 1.0) * (s[5] - s[4] + 1.0))
        if fill > limits[6]:
            continue
        score = count * (1.0 - 0.5 * offset) * (1.0 + limits[7] * s[12] / s[0])
        if score > best_score:
            best_score = score
            best = k
    return best


@jit
def _merge_split_parts(zgrid, comp, stats, label, limits, merge):
    """keep[id]: the chosen component and those self-occlusion split off it (module doc, step
    4). merge: merge_dz, depth margin, min cells. Returns (keep, union grid box r0, r1, c0, c1)."""
    n_comp = stats.shape[0]
    h2, w2 = zgrid.shape
    keep = np.zeros(n_comp, np.bool_)
    keep[label] = True
    # smallest depth step from the chosen component to each other one, over image neighbours
    # up to 2 cells away (the sensor leaves holes along depth edges)
    step = np.full(n_comp, np.inf)
    s = stats[label]
    for i in range(max(0, int(s[2]) - 2), min(h2, int(s[3]) + 3)):
        for j in range(max(0, int(s[4]) - 2), min(w2, int(s[5]) + 3)):
            if comp[i, j] != label:
                continue
            z = zgrid[i, j]
            for q in range(1, 5):
                for dist in range(1, 3):
                    ii = i + dist * _NEIGHBOUR_DI[q]
                    jj = j + dist * _NEIGHBOUR_DJ[q]
                    if ii < 0 or jj < 0 or ii >= h2 or jj >= w2:
                        break
                    k = comp[ii, jj]
                    if k == label:
                        break
                    if k >= 0:
                        d = abs(zgrid[ii, jj] - z)
                        if d < step[k]:
                            step[k] = d
                        break
    box = s.copy()
    for k in range(n_comp):
        if k == label or step[k] >= merge[0] or 2.0 * stats[k, 0] < merge[2]:
            continue
        t = stats[k]
        if t[11] < box[10] - merge[1]:
            continue  # behind the person's depth span (world z points towards the camera);
            # in front is allowed: a leg kicked towards the camera, the union's extent decides
        height = max(box[9], t[9]) - min(box[8], t[8])
        across = max(box[7], t[7]) - min(box[6], t[6])
        along = max(box[11], t[11]) - min(box[10], t[10])
        if height > limits[2] or across > limits[3] or along > limits[4]:
            continue
        keep[k] = True
        for q in range(2, 12, 2):
            box[q] = min(box[q], t[q])
            box[q + 1] = max(box[q + 1], t[q + 1])
    return keep, box[2], box[3], box[4], box[5], box[9] - box[8]


@jit
def _segment(depth, fx, fy, cx, cy, plane, has_floor, rot, trans, prev_mask, has_prev,
             prev_pixels, margin, max_depth, dz0, dz1, eight, limits, merge, zgrid, comp, parent,
             mask):
    """Grid candidates -> components -> choice -> merge of split parts -> full-resolution
    mask, in one call. Returns (n_pixels, top, left, bottom, right)."""
    _h, w = depth.shape
    _grid_candidates(depth, fx, fy, cx, cy, plane, has_floor, margin, max_depth, zgrid)
    n_comp = _components(zgrid, dz0, dz1, eight, parent, comp)
    stats = _component_stats(zgrid, comp, n_comp, fx, fy, cx, cy, rot, trans, prev_mask, has_prev)
    # a person split by self-occlusion may have no part of full height: parts of half the
    # height are tried too, best first, and the first whose merged union is tall enough wins
    excluded = np.zeros(n_comp, np.bool_)
    label = _choose_component(stats, w, cx, limits, limits[1], excluded)
    # the person tracked last frame may now be shorter than a person (close to the camera,
    # the legs out of view or cut by the image edge): a part at least limits[8] tall, mostly
    # on the last mask and at least 30% of the last person's size (a scrap left where the
    # person was is not them) is taken when no full-height part is found, or instead of a
    # smaller full-height part off the last mask (a box or a wall strip)
    if has_prev and (label < 0 or stats[label, 12] < 0.2 * stats[label, 0]):
        tracked = _choose_component(stats, w, cx, limits, limits[8], excluded, 0.5)
        # 2x2-pixel cells, every second grid row visited: 8 pixels per counted cell
        if tracked >= 0 and 8.0 * stats[tracked, 0] >= 0.3 * prev_pixels and (
                label < 0 or stats[tracked, 0] > stats[label, 0]):
            label = tracked
    if label >= 0:
        keep, r0, r1, c0, c1, _height = _merge_split_parts(zgrid, comp, stats, label, limits, merge)
    else:
        for _attempt in range(4):
            label = _choose_component(stats, w, cx, limits, 0.5 * limits[1], excluded)
            if label < 0:
                return 0, 0, 0, 0, 0
            keep, r0, r1, c0, c1, height = _merge_split_parts(zgrid, comp, stats, label, limits,
                                                              merge)
            if height >= limits[1]:
                break
            excluded[label] = True
        else:
            return 0, 0, 0, 0, 0
    h2, w2 = zgrid.shape
    # stats visited every second grid row: widen the row range by 2 cells
    i0 = max(0, int(r0) - 2)
    i1 = min(h2, int(r1) + 3)
    j0 = max(0, int(c0) - 1)
    j1 = min(w2, int(c1) + 2)
    return _full_mask(depth, fx, fy, cx, cy, plane, has_floor, margin, max_depth, zgrid, comp,
                      keep, dz0, dz1, i0, i1, j0, j1, mask)


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------


@jit
def _fit_plane_lsq(pts, plane, tol):
    """Total least-squares refit of `plane` on its inliers among pts (float64 3x3 eigen solve);
    keeps the normal pointing up (-y). Returns (plane, inlier count of the new plane)."""
    n = pts.shape[0]
    sel = np.empty(n, np.bool_)
    m = 0
    cen = np.zeros(3)
    for i in range(n):
        dist = plane[0] * pts[i, 0] + plane[1] * pts[i, 1] + plane[2] * pts[i, 2] + plane[3]
        sel[i] = abs(dist) < tol
        if sel[i]:
            m += 1
            cen += pts[i]
    if m < 3:
        return plane.copy(), m
    cen /= m
    cov = np.zeros((3, 3))
    for i in range(n):
        if sel[i]:
            e = pts[i] - cen
            for a in range(3):
                for b in range(3):
                    cov[a, b] += e[a] * e[b]
    _, vecs = np.linalg.eigh(cov)
    nrm = vecs[:, 0].copy()
    if nrm[1] > 0:
        nrm = -nrm
    nrm /= np.sqrt(nrm[0] ** 2 + nrm[1] ** 2 + nrm[2] ** 2)
    out = np.empty(4)
    out[:3] = nrm
    out[3] = -(nrm[0] * cen[0] + nrm[1] * cen[1] + nrm[2] * cen[2])
    return out, _count_inliers(pts, out, tol)


def world_from_camera_transform(floor_plane: np.ndarray | None) -> np.ndarray:
    """The (4, 4) camera -> world transform of the module convention for a floor plane (or None)."""
    t = np.eye(4)
    if floor_plane is None:
        t[1, 1] = -1.0
        t[2, 2] = -1.0
        return t
    _world_from_plane(np.asarray(floor_plane, dtype=np.float64), t)
    return t


@jit
def _world_from_plane(plane, t):
    """Rows of t[:3, :3]: X = camera x minus its normal part, Y = n, Z = X x Y; t[:3, 3] moves
    the camera centre's foot on the floor (-d n) to the origin. (A kernel: the NumPy version
    of these 3-vectors cost ~0.1 ms a frame.)"""
    n0, n1, n2, d = plane[0], plane[1], plane[2], plane[3]
    x0, x1, x2 = 1.0 - n0 * n0, -n0 * n1, -n0 * n2
    norm = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 / norm, x1 / norm, x2 / norm
    rot = ((x0, x1, x2), (n0, n1, n2),
           (x1 * n2 - x2 * n1, x2 * n0 - x0 * n2, x0 * n1 - x1 * n0))
    for a in range(3):
        t[a, 0] = rot[a][0]
        t[a, 1] = rot[a][1]
        t[a, 2] = rot[a][2]
        # foot = -d n; t[:3, 3] = -rot @ foot
        t[a, 3] = d * (rot[a][0] * n0 + rot[a][1] * n1 + rot[a][2] * n2)


def find_floor(depth: np.ndarray, intrinsics: CameraIntrinsics, previous: Segmentation | None = None,
               params: SegmentationParams = SegmentationParams()):
    """The floor plane (4,) or None, and its inlier count on the search grid."""
    depth = _check_depth(depth, intrinsics)
    return _find_floor(depth, intrinsics, previous, params)


def _find_floor(depth, intr, previous, p):
    row0 = int(p.floor_search_from * intr.height)
    pts = _floor_samples(depth, intr.fx, intr.fy, intr.cx, intr.cy, row0, int(p.floor_grid_step_px),
                         float(p.max_depth_m + 1.5))
    tol = p.floor_inlier_m
    if previous is not None and previous.floor_plane is not None:
        count = _count_inliers(pts, previous.floor_plane, tol)
        if count >= max(p.floor_min_points, p.floor_reuse_fraction * previous.floor_inliers):
            plane, count = _fit_plane_lsq(pts, np.asarray(previous.floor_plane, np.float64), tol)
            if _plausible_floor(plane, p) and count >= p.floor_min_points:
                return plane, count
    cos_tilt = float(np.cos(np.radians(p.floor_max_tilt_deg)))
    plane, count = _ransac_plane(pts, int(p.floor_ransac_iterations), tol, cos_tilt, 12345)
    if count < p.floor_min_points:
        return None, 0
    for _ in range(2):
        plane, count = _fit_plane_lsq(pts, plane, tol)
    if not _plausible_floor(plane, p) or count < p.floor_min_points:
        return None, 0
    return plane, count


def _plausible_floor(plane, p):
    return plane[3] > 0.05 and -plane[1] >= np.cos(np.radians(p.floor_max_tilt_deg))


def _check_depth(depth, intrinsics: CameraIntrinsics) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth must be ({intrinsics.height}, {intrinsics.width}) like the intrinsics, "
            f"got shape {depth.shape}")
    if depth.dtype != np.float32 or not depth.flags.c_contiguous:
        depth = np.ascontiguousarray(depth, dtype=np.float32)
    return depth


class _Buffers:
    """Scratch arrays of one image size, reused between frames (the caller keeps none)."""

    def __init__(self, h2, w2):
        self.zgrid = np.zeros((h2, w2), np.float32)
        self.comp = np.zeros((h2, w2), np.int32)
        self.parent = np.zeros(h2 * w2, np.int64)


_buffers: dict = {}


def _get_buffers(h2, w2):
    buf = _buffers.get((h2, w2))
    if buf is None:
        buf = _buffers[(h2, w2)] = _Buffers(h2, w2)
    return buf


def segment_person(depth: np.ndarray, intrinsics: CameraIntrinsics,
                   previous: Segmentation | None = None,
                   params: SegmentationParams = SegmentationParams()) -> Segmentation:
    """Segment the tracked person in a depth frame.

    depth: (H, W) float32 metres along the optical axis, 0 = missing (other dtypes converted).
    previous: the last frame's result; its floor is re-used when it still fits and its mask
        breaks ties between person-like components (keeps tracking the same person).
    Returns a Segmentation; its mask is empty (n_pixels 0) when nothing person-like is seen.
    Not thread-safe (module-level scratch buffers); call from one worker thread.
    """
    depth = _check_depth(depth, intrinsics)
    p = params
    intr = intrinsics
    h, w = depth.shape
    plane, floor_count = _find_floor(depth, intr, previous, p)
    has_floor = plane is not None
    plane_arr = plane if has_floor else np.zeros(4)
    world = world_from_camera_transform(plane)

    buf = _get_buffers((h + 1) // 2, (w + 1) // 2)
    has_prev = previous is not None and previous.n_pixels > 0 and previous.mask.shape == depth.shape
    prev_mask = previous.mask if has_prev else _NO_MASK
    limits = np.array([p.min_cells, p.min_height_m, p.max_height_m, p.max_width_m,
                       p.max_depth_extent_m, p.max_center_offset, p.max_fill, p.previous_bonus,
                       p.min_height_tracked_m])
    mask = np.zeros((h, w), np.bool_)
    merge = np.array([p.merge_dz_m, p.merge_depth_margin_m, p.merge_min_cells], np.float64)
    rot, trans = world[:3, :3].copy(), world[:3, 3].copy()
    for scale in (1.0, p.retry_connect_scale):  # the retry: see retry_connect_scale
        n_pixels, top, left, bottom, right = _segment(
            depth, intr.fx, intr.fy, intr.cx, intr.cy, plane_arr, has_floor, rot, trans,
            prev_mask, has_prev,
            float(previous.n_pixels) if has_prev else 0.0, p.floor_margin_m, p.max_depth_m,
            scale * p.connect_dz_m, scale * p.connect_dz_per_m, p.eight_connected, limits,
            merge, buf.zgrid, buf.comp, buf.parent, mask)
        if n_pixels > 0 or not 0.0 < p.retry_connect_scale < 1.0:
            break
    return Segmentation(mask, plane, world, int(n_pixels), (int(top), int(left), int(bottom),
                        int(right)), floor_count)


_NO_MASK = np.zeros((1, 1), np.bool_)


def warmup() -> None:
    """Compile every kernel of this module on a tiny synthetic frame."""
    intr = CameraIntrinsics(32, 24, 26.0, 26.0, 15.5, 11.5)
    rows = np.arange(24, dtype=np.float32)[:, None]
    depth = np.where(rows > 12, 1.2 * 26.0 / np.maximum(rows - 11.5, 0.5), 2.0)
    depth = np.ascontiguousarray(np.broadcast_to(depth, (24, 32)), dtype=np.float32)
    # a 2-pixel floor grid: on the default 8 the tiny frame's floor samples fall on one row,
    # no plane is found and the floor kernels would compile on a camera's first frame (2 s)
    params = SegmentationParams(floor_min_points=3, floor_grid_step_px=2, min_cells=1,
                                min_height_m=1e-3)
    seg = segment_person(depth, intr, params=params)
    segment_person(depth, intr, previous=seg, params=params)
