"""Per-pixel body-part probabilities: a parallel walk of the forest over the person's pixels,
features computed on the fly from the probe image (see `features`).

Pixels are taken in raster order inside the mask's bounding box (neighbours are processed
together and tend to follow the same branches), optionally on a grid of every `stride`-th row
and column (rows and columns that are multiples of `stride`, so the grid does not move with the
bounding box). Buffers live in a `ForestWorkspace` allocated once per stream.

The walk uses the forest's compact layout (`Forest.compact`: 8-byte preorder nodes, see
`edgemocap.forest.model`) and goes one tree at a time over chunks of CHUNK pixels. Where the
time goes (an earlier forest: 3 trees, depth 20, 655k nodes; demo walk, ~4.2k stride-2 pixels):
~19.4 node visits per pixel and tree, i.e. ~58 feature evaluations per pixel, each a dependent
chain of node load, divide, round, probe load and compare. Measured interleaved in one process
against the previous kernel (32-byte nodes, all trees per pixel), shared 2-core box at load
~4.5: 13.1 -> 8.1 ms at stride 2 and 8.0 -> 4.0 ms at stride 3, 1 thread; about 0.6x at
2 threads too. Tried and dropped: uint8 leaves (no gain once nodes are small, accuracy
unchanged), walking 2-16 pixels in lockstep (1.3-2.8x slower in numba), truncation instead of
floor in the probe (slower). Cost is ~proportional to pixels x trees x depth: 3 trees of depth
16 take 0.68x, depth 14 0.54x, 2 trees of depth 20 0.62x (forests trained on 500 views).

Votes: with a forest that has leaf offsets (`Forest.has_votes`), the walk also gives each
pixel, for each part, the mean of the offsets of the leaves that vote for that part or for its
left/right twin (`PartProbabilities.votes`, NaN where none does): where the pixel says that
part's centre lies. The twin's offset counts too because it describes the same limb: a leg pixel
points to the centre of its own leg whichever side the trees call it, and the tracker may give
it the other side's label (`edgemocap.limb_sides`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap._numba import jit, pjit, prange
from edgemocap.forest.features import _feature, _pixel_heights, _probe_region, lowest_point_floor
from edgemocap.forest.model import Forest
from edgemocap.frames import N_PARTS
from edgemocap.markerset import MIRRORED

CHUNK = 256  # pixels per work item: big enough to reuse a tree's top, small enough for L1


TWIN = MIRRORED.astype(np.int32)  # per part, its left/right mirror (itself for head, neck, torso)


class ForestWorkspace:
    """Scratch buffers for one image size and stride (probe image, pixel lists, outputs).

    parallel: walk pixels on all numba threads (default) or on the calling thread only. Two
    threads pay when the second core is free; when another process holds it, a parallel region
    waits a scheduler time slice for its worker (measured ~8 ms here), so a box that runs other
    busy work beside the tracker may prefer parallel=False. With OMP_WAIT_POLICY=PASSIVE (the
    default set in `edgemocap._numba`) two threads cost about what one does at load ~5; without
    it they were up to 2x slower than one.
    """

    def __init__(self, height: int, width: int, stride: int = 2, parallel: bool = True):
        if stride < 1:
            raise ValueError("stride must be >= 1")
        self.parallel = bool(parallel)
        self.height, self.width, self.stride = int(height), int(width), int(stride)
        cap = ((height + stride - 1) // stride) * ((width + stride - 1) // stride)
        self.probe = np.full((height, width), np.inf, np.float32)  # set on first use
        self._probe_background = None
        self._probe_box = (0, 0, 0, 0)  # region of probe holding depth, the rest is background
        self.rows = np.empty(cap, np.int32)
        self.cols = np.empty(cap, np.int32)
        self.probs = np.empty((cap, N_PARTS), np.float32)
        self.heights = np.zeros(cap, np.float32)  # above the floor, for forests that use it
        # smooth_probabilities: pixel index per grid cell (-1 = none) and its output
        self.grid = np.full((height // stride + 2, width // stride + 2), -1, np.int32)
        self.smoothed = np.empty((cap, N_PARTS), np.float32)
        # votes (forests with leaf offsets): per pixel and part, the mean offset and its count;
        # pages are only committed when a forest with offsets writes them
        self.votes = np.empty((cap, N_PARTS, 3), np.float32)
        self.vote_count = np.empty((cap, N_PARTS), np.float32)
        # the forest's feature offsets rescaled to the frame's camera (`camera_offsets`)
        self._offsets_src = self._offsets_key = self._offsets = None


@dataclass(frozen=True)
class PartProbabilities:
    """Forest output of one frame (views into the workspace: valid until its next use).

    rows, cols: (n,) int32 pixel coordinates; probs: (n, 15) float32, P(part | pixel), columns in
    BODY_PARTS order (rows may sum to < 1 when leaves keep background mass).
    stride: the pixel grid spacing used (each pixel stands for stride^2 image pixels).
    votes: (n, 15, 3) float32 metres, camera frame, or None (a forest without leaf offsets): the
    pixel's offset to each part's centre, NaN where no tree votes for it (see module doc).
    """

    rows: np.ndarray
    cols: np.ndarray
    probs: np.ndarray
    stride: int
    votes: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.rows.shape[0])

    def copy(self) -> PartProbabilities:
        """The same, in arrays of its own (not views into a workspace)."""
        return PartProbabilities(self.rows.copy(), self.cols.copy(), self.probs.copy(),
                                 self.stride, None if self.votes is None else self.votes.copy())


@jit
def _pixel_list(mask, r0, r1, c0, c1, stride, rows, cols):
    n = 0
    r_start = ((r0 + stride - 1) // stride) * stride
    c_start = ((c0 + stride - 1) // stride) * stride
    for r in range(r_start, r1, stride):
        for c in range(c_start, c1, stride):
            if mask[r, c]:
                rows[n] = r
                cols[n] = c
                n += 1
    return n


@jit
def _leaf_of(img, r, c, z, height, nodes, info, offsets, height_row, node, bits, background,
             clip):
    """Walk one tree of the compact layout from `node`; returns the leaf row. `height`: the
    pixel's height above the floor, the feature of offsets row `height_row`."""
    low = (1 << bits) - 1
    while True:
        q = info[node, 1]
        if q < 0:
            return -q - 1
        o = q & low
        if o == height_row:
            f = height
        else:
            f = _feature(img, r, c, z, offsets[o, 0], offsets[o, 1], offsets[o, 2], offsets[o, 3],
                         background, clip)
        if f <= nodes[node, 0]:
            node += 1  # preorder: the left child follows its parent
        else:
            node += q >> bits


@jit
def _classify_chunk(img, i0, i1, rows, cols, heights, nodes, info, offsets, height_row, bits,
                    roots, leaves, scale, background, clip, leaf_part, leaf_offsets, twin,
                    with_votes, out, votes, vote_count):
    """Pixels i0:i1, one tree at a time: the chunk's pixels share that tree's hot nodes in cache
    (measured ~14% faster than all trees per pixel), and out[i0:i1] stays in L1. Walking 4, 8
    or 16 pixels in lockstep (their node loads overlapping) was 1.15-1.25x slower, the same
    output (the bundled walk's frames, session 31): the walk is bound by the features'
    arithmetic and branches, not by memory latency (this kernel serial 4.98 ms, on two
    threads 2.51)."""
    n_parts = out.shape[1]
    for i in range(i0, i1):
        for k in range(n_parts):
            out[i, k] = 0.0
    if with_votes:
        for i in range(i0, i1):
            for k in range(n_parts):
                vote_count[i, k] = 0.0
                for a in range(3):
                    votes[i, k, a] = 0.0
    for t in range(roots.shape[0]):
        for i in range(i0, i1):
            r = rows[i]
            c = cols[i]
            leaf = _leaf_of(img, r, c, img[r, c], heights[i], nodes, info, offsets, height_row,
                            roots[t], bits, background, clip)
            for k in range(n_parts):
                out[i, k] += np.float32(leaves[leaf, k + 1])
            if with_votes:
                p = leaf_part[leaf]
                if p >= 0:
                    for a in range(3):
                        votes[i, p, a] += leaf_offsets[leaf, a]
                    vote_count[i, p] += 1.0
                    q = twin[p]
                    if q != p:
                        for a in range(3):
                            votes[i, q, a] += leaf_offsets[leaf, a]
                        vote_count[i, q] += 1.0
    for i in range(i0, i1):
        for k in range(n_parts):
            out[i, k] *= scale
    if with_votes:
        for i in range(i0, i1):
            for k in range(n_parts):
                m = vote_count[i, k]
                for a in range(3):
                    votes[i, k, a] = votes[i, k, a] / m if m > 0 else np.nan


@pjit
def _classify(img, rows, cols, heights, n, nodes, info, offsets, height_row, bits, roots, leaves,
              scale, background, clip, leaf_part, leaf_offsets, twin, with_votes, out, votes,
              vote_count):
    for q in prange((n + CHUNK - 1) // CHUNK):
        _classify_chunk(img, q * CHUNK, min(n, (q + 1) * CHUNK), rows, cols, heights, nodes, info,
                        offsets, height_row, bits, roots, leaves, scale, background, clip,
                        leaf_part, leaf_offsets, twin, with_votes, out, votes, vote_count)


@jit
def _classify_serial(img, rows, cols, heights, n, nodes, info, offsets, height_row, bits, roots,
                     leaves, scale, background, clip, leaf_part, leaf_offsets, twin, with_votes,
                     out, votes, vote_count):
    for q in range((n + CHUNK - 1) // CHUNK):
        _classify_chunk(img, q * CHUNK, min(n, (q + 1) * CHUNK), rows, cols, heights, nodes, info,
                        offsets, height_row, bits, roots, leaves, scale, background, clip,
                        leaf_part, leaf_offsets, twin, with_votes, out, votes, vote_count)


@pjit
def _classify_features(x, nodes_f, nodes_i, feature_index, roots, leaves, scale, out):
    """Walk the forest on precomputed features (test/debug path): x (n, F), feature_index per node."""
    n_parts = out.shape[1]
    for i in prange(x.shape[0]):
        for k in range(n_parts):
            out[i, k] = 0.0
        for t in range(roots.shape[0]):
            node = roots[t]
            while nodes_i[node, 0] >= 0:
                if x[i, feature_index[node]] <= nodes_f[node, 6]:
                    node = nodes_i[node, 0]
                else:
                    node = nodes_i[node, 1]
            leaf = nodes_i[node, 1]
            for k in range(n_parts):
                out[i, k] += np.float32(leaves[leaf, k + 1])
        for k in range(n_parts):
            out[i, k] *= scale


def classify_pixels(forest: Forest, depth: np.ndarray, mask: np.ndarray,
                    workspace: ForestWorkspace, bbox: tuple | None = None, intrinsics=None,
                    floor_plane=None) -> PartProbabilities:
    """Part probabilities of the masked pixels (on the workspace's stride grid).

    depth: (H, W) float32 metres, 0 = missing; mask: (H, W) bool person mask;
    bbox: (top, left, bottom, right) of the mask if known (e.g. Segmentation.bbox), else computed.
    intrinsics, floor_plane: for a forest with the height feature (`Forest.uses_height`); without
    a floor plane the person's lowest point is taken as the floor, camera up (-y) as up.
    """
    ws = workspace
    depth = np.asarray(depth)
    mask = np.asarray(mask)
    if depth.shape != (ws.height, ws.width) or mask.shape != depth.shape:
        raise ValueError(f"depth {depth.shape} and mask {mask.shape} must be ({ws.height}, {ws.width})"
                         " like the workspace")
    if depth.dtype != np.float32 or not depth.flags.c_contiguous:
        depth = np.ascontiguousarray(depth, dtype=np.float32)
    if mask.dtype != np.bool_ or not mask.flags.c_contiguous:
        mask = np.ascontiguousarray(mask, dtype=np.bool_)
    if bbox is None:
        rr = np.flatnonzero(mask.any(axis=1))
        cc = np.flatnonzero(mask.any(axis=0))
        bbox = (0, 0, 0, 0) if rr.size == 0 else (rr[0], cc[0], rr[-1] + 1, cc[-1] + 1)
    top, left, bottom, right = (int(b) for b in bbox)
    scale = np.float32(1.0 / (forest.leaf_scale * forest.n_trees))
    background = np.float32(forest.background_depth)
    if ws._probe_background != background:  # first use, or a forest of another constant
        ws.probe.fill(background)
        ws._probe_background = background
    t0, l0, b0, r0 = ws._probe_box  # clear last frame's region, fill this frame's
    ws.probe[t0:b0, l0:r0] = background
    _probe_region(depth, mask, background, ws.probe, top, bottom, left, right)
    ws._probe_box = (top, left, bottom, right)
    n = _pixel_list(mask, top, bottom, left, right, ws.stride, ws.rows, ws.cols)
    cf = forest.compact
    offsets = camera_offsets(forest, intrinsics, ws)
    if cf.height_row >= 0 and n:
        if intrinsics is None:
            raise ValueError("this forest uses the height feature: classify_pixels needs intrinsics")
        fx, fy, cx, cy = (float(a) for a in (intrinsics.fx, intrinsics.fy, intrinsics.cx,
                                             intrinsics.cy))
        plane = (lowest_point_floor(ws.probe, ws.rows[:n], ws.cols[:n], intrinsics)
                 if floor_plane is None else np.asarray(floor_plane, dtype=np.float64))
        _pixel_heights(ws.probe, ws.rows, ws.cols, n, fx, fy, cx, cy, plane, ws.heights)
    kernel = _classify if ws.parallel else _classify_serial
    kernel(ws.probe, ws.rows, ws.cols, ws.heights, n, cf.nodes, cf.info, offsets, cf.height_row,
           cf.feature_bits, cf.roots, cf.leaves, scale, background, np.float32(forest.feature_clip),
           cf.leaf_part, cf.leaf_offsets, TWIN, forest.has_votes, ws.probs, ws.votes,
           ws.vote_count)
    return PartProbabilities(ws.rows[:n], ws.cols[:n], ws.probs[:n], ws.stride,
                             ws.votes[:n] if forest.has_votes else None)


def camera_offsets(forest: Forest, intrinsics, workspace: ForestWorkspace | None = None
                   ) -> np.ndarray:
    """The forest's feature offsets (n_offsets, 4: ux, uy, vx, vy px*m) for a camera.

    An offset of u px*m reaches u / fx metres from the pixel, so on a camera of another focal
    length than the training views' (`Forest.focal_px`) the same trees would probe other points
    of the body: an OAK-D at 640x400 (fx ~440) sees a performer as 16% smaller than the
    Kinect-like training camera (525). Column offsets are scaled by fx / fx_train and row
    offsets by fy / fy_train, so every probe reaches as far in metres as in training.
    intrinsics None, or the training focal length: the forest's own table. The scaled table is
    kept on the workspace (one camera per stream)."""
    cf = forest.compact
    if intrinsics is None:
        return cf.offsets
    fx0, fy0 = forest.focal_px
    sx, sy = float(intrinsics.fx) / fx0, float(intrinsics.fy) / fy0
    if abs(sx - 1.0) < 1e-6 and abs(sy - 1.0) < 1e-6:
        return cf.offsets
    ws = workspace
    if ws is not None and ws._offsets_src is cf.offsets and ws._offsets_key == (sx, sy):
        return ws._offsets
    scaled = (cf.offsets * np.array([sx, sy, sx, sy], np.float32)).astype(np.float32)
    if ws is not None:
        ws._offsets_src, ws._offsets_key, ws._offsets = cf.offsets, (sx, sy), scaled
    return scaled


def predict_from_features(forest: Forest, x: np.ndarray, feature_index: np.ndarray) -> np.ndarray:
    """(n, 15) probabilities from a precomputed feature matrix; feature_index[node] = column of
    x used by each node (as scikit-learn's tree_.feature, concatenated; 0 for leaves)."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    feature_index = np.ascontiguousarray(feature_index, dtype=np.int32)
    if feature_index.shape != (forest.n_nodes,):
        raise ValueError("feature_index must have one entry per node")
    out = np.empty((x.shape[0], N_PARTS), np.float32)
    scale = np.float32(1.0 / (forest.leaf_scale * forest.n_trees))
    _classify_features(x, forest.nodes, forest.nodes_i, feature_index, forest.roots, forest.leaves,
                       scale, out)
    return out


def warmup(leaf_dtypes=None) -> None:
    """Compile the kernels on a one-node-per-tree forest (a height node: the height path
    compiles too, the same kernels serve offset nodes) for these leaf dtypes (default: uint8,
    uint16 and float32; each costs about 3 s of a first run's compiling here)."""
    from edgemocap.forest.model import _pack
    from edgemocap.frames import CameraIntrinsics

    nodes = _pack(np.array([1, -1, -1]), np.array([2, 0, 1]), np.zeros((3, 2)), np.zeros((3, 2)),
                  np.zeros(3, np.float32))
    depth = np.full((6, 6), 2.0, np.float32)
    mask = np.ones((6, 6), np.bool_)
    intrinsics = CameraIntrinsics(6, 6, 5.0, 5.0, 2.5, 2.5)
    for dt in (np.uint8, np.uint16, np.float32) if leaf_dtypes is None else leaf_dtypes:
        forest = Forest(nodes, np.array([0], np.int32), np.ones((2, N_PARTS + 1), dt), 1.0)
        for parallel in (True, False):
            ws = ForestWorkspace(6, 6, 1, parallel)
            parts = classify_pixels(forest, depth, mask, ws, (0, 0, 6, 6), intrinsics,
                                    np.array([0.0, -1.0, 0.0, 1.0]))
        smooth_probabilities(parts, ws)
        predict_from_features(forest, np.zeros((2, 1), np.float32), np.zeros(3, np.int32))


@jit
def _smooth_grid(probe, rows, cols, n, probs, stride, r0, c0, grid, max_dz, out):
    """out[i] = mean of probs over pixel i and its 8 grid neighbours within max_dz in depth."""
    gh, gw = grid.shape
    n_parts = probs.shape[1]
    for i in range(n):
        grid[(rows[i] - r0) // stride, (cols[i] - c0) // stride] = i
    for i in range(n):
        gr = (rows[i] - r0) // stride
        gc = (cols[i] - c0) // stride
        z = probe[rows[i], cols[i]]
        for k in range(n_parts):
            out[i, k] = probs[i, k]
        m = 1
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                rr, cc = gr + dr, gc + dc
                if (dr == 0 and dc == 0) or rr < 0 or cc < 0 or rr >= gh or cc >= gw:
                    continue
                j = grid[rr, cc]
                if j < 0 or abs(probe[rows[j], cols[j]] - z) > max_dz:
                    continue
                for k in range(n_parts):
                    out[i, k] += probs[j, k]
                m += 1
        inv = np.float32(1.0 / m)
        for k in range(n_parts):
            out[i, k] *= inv
    for i in range(n):  # leave the grid clear for the next frame
        grid[(rows[i] - r0) // stride, (cols[i] - c0) // stride] = -1


SMOOTH_MAX_DZ_M = 0.1


def smooth_probabilities(parts: PartProbabilities, workspace: ForestWorkspace,
                         max_dz: float = SMOOTH_MAX_DZ_M) -> PartProbabilities:
    """Each pixel's part probabilities averaged with its 8 neighbours on the stride grid that
    lie within `max_dz` metres in depth (so an arm in front of the torso keeps its own labels).

    The trees' errors are scattered single pixels; the average removes most of them. Measured
    with the shipped forest on the tuning motions (tools/eval_forest.py --motions tuning,
    30 frames): per-pixel accuracy 79.2 -> 84.7%, markers unchanged (median 3.9 -> 4.0 cm,
    p90 12.4 -> 12.3 cm; mean-shift averages over the part anyway); max_dz 0.05 / 0.3 m gave
    84.7 / 84.4%. A second pass (the average of the averages) labels more pixels right still
    (held out, tools/eval_forest.py --frames 120: 79.5 -> 80.0%) but tracked the tuning
    motions worse (edgemocap eval, one seed, MPJPE: treadmill 17.2 -> 17.7, turning 25.7 ->
    25.9, back start 27.3 -> 29.3 mm; crossing the room 31.0 -> 30.9), so one pass.
    Re-checked with the depth term and the look-ahead (session 31, a scratch copy): single
    frames held out 80.2 -> 80.6% over 40 frames a motion, 79.5 -> 80.0% over 120 (a third
    pass 80.1%); tracked, the tuning motions, three seeds, the marker table re-measured for it
    (deg / mm / %; treadmill, crossing the room, turning, back start, random builds): 1.32 /
    6.8 / 99.8 -> 1.32 / 6.7 / 99.8, 2.50 / 15.3 / 90.6 -> 2.46 / 14.9 / 90.7, 1.94 / 10.5 /
    98.7 -> 2.03 / 10.8 / 98.6, 2.20 / 12.6 / 98.3 -> 2.39 / 12.9 / 98.2, 2.22 / 14.2 / 99.5 ->
    2.30 / 14.7 / 99.4 (with the table as shipped: treadmill 1.35 / 6.9, turning 2.02 /
    11.5): worse in three scenes of five, still one pass.
    parts must come from `classify_pixels` with this workspace (its probe and
    grid); the result is a view into the workspace, valid until its next use.
    """
    ws = workspace
    s = parts.stride
    n = parts.n
    if s != ws.stride:
        raise ValueError("parts and workspace differ in stride")
    if n == 0:
        return parts
    r0 = (int(parts.rows.min()) // s) * s
    c0 = (int(parts.cols.min()) // s) * s
    _smooth_grid(ws.probe, parts.rows, parts.cols, n, parts.probs, s, r0, c0, ws.grid,
                 np.float32(max_dz), ws.smoothed)
    return PartProbabilities(parts.rows, parts.cols, ws.smoothed[:n], s, parts.votes)
