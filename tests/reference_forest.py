"""Plain NumPy references for the forest: features and traversal."""

import numpy as np


def features(depth, mask, rows, cols, u, v, background, clip):
    """f = d(x + u/d(x)) - d(x + v/d(x)) for each listed pixel and each (u, v), one by one.
    v == 0 means the pixel's own depth. Probes are rounded half up (floor(x + 0.5))."""
    h, w = depth.shape
    img = np.where(mask & (depth > 0), depth, np.float32(background)).astype(np.float32)
    out = np.empty((len(rows), len(u)), np.float32)

    def probe(r, c, z, off):
        cc = int(np.floor(c + np.float64(np.float32(off[0]) / z) + 0.5))
        rr = int(np.floor(r + np.float64(np.float32(off[1]) / z) + 0.5))
        if 0 <= rr < h and 0 <= cc < w:
            return img[rr, cc]
        return np.float32(background)

    for i, (r, c) in enumerate(zip(rows, cols)):
        z = img[r, c]
        for f in range(len(u)):
            a = probe(r, c, z, u[f])
            b = z if (v[f][0] == 0 and v[f][1] == 0) else probe(r, c, z, v[f])
            out[i, f] = np.clip(np.float32(a - b), -clip, clip)
    return out


def forest_proba(forest, x):
    """Mean over trees of the leaf distributions, walking each pixel's features in NumPy
    (forest.feature_index gives each node's column of x). Returns (n, 15)."""
    left, right, thr, fidx = forest.left, forest.right, forest.threshold, forest.feature_index
    out = np.zeros((x.shape[0], 15))
    for i in range(x.shape[0]):
        for root in forest.roots:
            n = root
            while left[n] >= 0:
                n = left[n] if x[i, fidx[n]] <= thr[n] else right[n]
            out[i] += forest.leaves[right[n], 1:] / forest.leaf_scale
    return out / forest.n_trees


def compact_leaf_rows(compact, depth, mask, rows, cols, background, clip):
    """Leaf row per pixel and tree, walking the compact layout (model.CompactForest) in NumPy:
    preorder nodes (left child = next node), info < 0 -> leaf -info - 1, else the right child
    is (info >> feature_bits) nodes ahead and info's low bits pick the row of `offsets`."""
    off = compact.offsets
    x = features(depth, mask, rows, cols, off[:, :2], off[:, 2:], background, clip)
    thr = compact.nodes[:, 0]
    info = compact.info[:, 1].astype(np.int64)
    low = (1 << compact.feature_bits) - 1
    out = np.empty((len(rows), len(compact.roots)), np.int64)
    for i in range(len(rows)):
        for t, root in enumerate(compact.roots):
            n = int(root)
            while info[n] >= 0:
                n = n + 1 if x[i, info[n] & low] <= thr[n] else n + (info[n] >> compact.feature_bits)
            out[i, t] = -info[n] - 1
    return out
