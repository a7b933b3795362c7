"""Leaf offsets: where a forest's pixels say their part's centre lies (Girshick et al. 2011).

A classification forest says which part a pixel belongs to; mean-shift over the part's pixels
then finds the mode of its *visible surface*, which sits off the part's centre by however much
of the part the camera sees (a lower leg seen from the side, a forearm half behind the body).
Pushing the mode back along its ray by a fixed radius (Shotton et al.) corrects the depth, not
that sideways shift. Here each leaf also keeps the mean offset, camera frame, from the 3D points
of the training pixels that reached it to the centre of their part (the volume centroid of the
part on the rendered body, `Primitives.part_centres`), over the pixels of the leaf's most
probable part; a leaf with fewer than `MIN_PIXELS` of them keeps none. At run time each pixel
votes for its part's centre (`PartProbabilities.votes`) and mean-shift runs over the votes
(`edgemocap.markers`).

The offsets are learned after the trees are fitted, on renders of their own (the trees' leaves
are small: fitted pixels would give an optimistic offset), by walking the trees: no refit.
A leaf whose offsets spread more than MAX_SPREAD_M (RMS about their mean: the leaf holds pixels
of different places on the part) keeps none either, and its pixels are pushed back.

Measured with the shipped forest (offsets from 8,000 views; `tools/eval_forest.py --frames 40`,
markers to the part centres, median / 90th percentile): tuning motions 4.6 / 16.1 cm ->
3.7 / 14.7 cm; held-out 4.1 / 15.9 -> 3.5 / 15.0 cm (as tracked, `--tracked --frames 120`:
3.9 / 13.3 -> 3.4 / 12.6 cm). Without the spread rule (every leaf with MIN_PIXELS voting):
tuning 4.2 / 14.5, held-out 3.8 / 14.1, tracked 3.5 / 10.9 cm, but tracking was worse; the rule
was chosen on the tuning motions tracked (14 x 120 frames, MPJPE mm, on a treadmill / turning
at 90 deg/s / crossing the room / back start): 39.3 / 64.8 / 64.3 / 73.7 without it, 37.8 /
62.9 / 63.3 / 62.9 at 8 cm (51% of leaves vote), at 6 cm (34%) 39.2 / 61.4 on the first two
(spread 6 / 8 / 10 cm, a prototype's offsets, marker metric:
tuning median 3.7 / 3.7 / 3.7, p90 15.1 / 14.6 / 14.7 cm). A looser limit for the long parts
only (by the leaf's top part; the same 8,000 views' sums, so the rest bit-identical) did not
pay either: lower legs at 12 cm (53% of leaves vote) 39.3 / 71.7 / 63.5 / 66.3 mm, lower and
upper legs at 12 cm (61%) 38.0 / 61.4 / 68.8 / 69.8, though the lower-leg markers came nearer
their centres (tuning median 11.6 / 11.2 -> 9.5 / 10.3 cm, all parts p90 14.7 -> 14.2 cm).
What is left is mostly left/right
errors seen side-on and from behind, which offsets cannot correct. Tracking:
`edgemocap.markers.USE_VOTES`.

Cost, interleaved frame by frame in one process on the bundled walk against the same forest
without offsets: forest stage x1.05-1.07, markers x1.04-1.07, whole frame x0.98 (within the
box's noise; measured before the spread rule, which leaves fewer votes); file +1.9 MB.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import numpy as np

from edgemocap._numba import jit
from edgemocap.forest.features import BACKGROUND_DEPTH_M, probe_image
from edgemocap.forest.kernel import _leaf_of
from edgemocap.forest.model import Forest, leaf_top_parts
from edgemocap.markers import _backproject

MIN_PIXELS = 3  # fewer training pixels of its part than this: the leaf keeps no offset
MAX_SPREAD_M = 0.08  # offsets further apart than this (RMS about their mean): none either
STRIDE = 2  # pixel grid of the renders used: denser than the tracker's, more pixels per leaf


@jit
def _accumulate(img, rows, cols, points, labels, centres, nodes, info, offsets, bits, roots,
                background, clip, leaf_top, sums, squares, counts):
    """For each pixel and tree: if the leaf's most probable part is the pixel's own, add the
    pixel's offset to its part centre to the leaf's sum."""
    for i in range(rows.shape[0]):
        r = rows[i]
        c = cols[i]
        k = labels[i]
        for t in range(roots.shape[0]):
            leaf = _leaf_of(img, r, c, img[r, c], 0.0, nodes, info, offsets, -1, roots[t], bits,
                            background, clip)
            if leaf_top[leaf] != k:
                continue
            for a in range(3):
                o = centres[k, a] - points[i, a]
                sums[leaf, a] += o
                squares[leaf, a] += o * o
            counts[leaf] += 1.0


def learn_leaf_offsets(forest: Forest, views: Iterable,
                       progress: Callable[[int], None] | None = None,
                       max_spread_m: float = MAX_SPREAD_M) -> tuple[np.ndarray, dict]:
    """(leaf_offsets (n_leaves, 3) float32, NaN where unknown; meta) from labelled renders.

    views: (depth (H, W) float32 metres, labels (H, W) uint8 0..15, intrinsics, floor plane,
    part centres (15, 3) camera frame) as `training_views(..., part_centres=True)` yields them.
    The forest must not use the height feature (the shipped ones do not).
    """
    if forest.uses_height:
        raise ValueError("leaf offsets are learned for forests without the height feature")
    cf = forest.compact
    n_leaves = forest.leaves.shape[0]
    leaf_top = leaf_top_parts(forest)
    sums = np.zeros((n_leaves, 3))
    squares = np.zeros((n_leaves, 3))
    counts = np.zeros(n_leaves)
    n_views = n_pixels = 0
    t0 = time.perf_counter()
    for depth, labels, intrinsics, _floor, centres in views:
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        mask = (labels > 0) & (depth > 0)
        rows, cols = np.nonzero(mask[::STRIDE, ::STRIDE])
        rows, cols = (rows * STRIDE).astype(np.int32), (cols * STRIDE).astype(np.int32)
        part = labels[rows, cols].astype(np.int32) - 1
        known = np.all(np.isfinite(centres), axis=1)[part]  # a part the body model lacks
        rows, cols, part = rows[known], cols[known], part[known]
        points = np.empty((rows.size, 3))
        _backproject(rows, cols, depth, intrinsics.fx, intrinsics.fy, intrinsics.cx,
                     intrinsics.cy, STRIDE, points, np.empty(rows.size))
        probe = probe_image(depth, mask, background=BACKGROUND_DEPTH_M)
        _accumulate(probe, rows, cols, points, part, np.ascontiguousarray(centres, np.float64),
                    cf.nodes, cf.info, cf.offsets, cf.feature_bits, cf.roots,
                    np.float32(forest.background_depth), np.float32(forest.feature_clip),
                    leaf_top, sums, squares, counts)
        n_views += 1
        n_pixels += rows.size
        if progress is not None:
            progress(n_views)
    mean = sums / np.maximum(counts, 1.0)[:, None]
    # RMS distance of the leaf's offsets from their mean
    spread = np.sqrt(np.maximum(squares / np.maximum(counts, 1.0)[:, None] - mean**2, 0.0)
                     .sum(axis=1))
    learned = (counts >= MIN_PIXELS) & (spread <= max_spread_m)
    leaf_offsets = np.full((n_leaves, 3), np.nan, np.float32)
    leaf_offsets[learned] = mean[learned].astype(np.float32)
    meta = {"offset_views": n_views, "offset_pixels": int(n_pixels),
            "offset_min_pixels": MIN_PIXELS, "offset_max_spread_m": max_spread_m,
            "leaves_with_offset": round(float(learned.mean()), 4),
            "offset_s": round(time.perf_counter() - t0, 1)}
    return leaf_offsets, meta
