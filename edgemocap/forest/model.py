"""The exported body-part forest: flat arrays a Numba kernel walks, and its versioned .npz file.

Node table `nodes` (n_nodes, 8) of 32-bit words, one node per 32 bytes so a node's fields share
a cache line:
    word 0 left child (int32, global node index; LEAF = -1 marks a leaf)
    word 1 right child (int32), or for a leaf its row in `leaves`
    words 2-3 u (float32 px*m, column, row), words 4-5 v, word 6 threshold (float32), 7 unused.
Go left when f(x; u, v) <= threshold. `nodes_i` is the int32 view of the same memory.
Thresholds are sklearn's float64 thresholds rounded *down* to float32: for float32 features
x <= t64 exactly when x <= t32, so traversal matches scikit-learn bit for bit.

Leaves (n_leaves, 16): distribution over background (column 0) and the 15 parts (columns 1..15,
label k = BODY_PARTS[k - 1]), stored quantised (uint8/uint16, value / leaf_scale is the
probability) or float32 (leaf_scale 1). The forest's probability = mean over trees.

Leaf offsets (optional, `leaf_offsets` (n_leaves, 3) float32 metres, camera frame, NaN where
unknown): the mean offset from a training pixel's 3D point to the centre of its part, over the
training pixels of the leaf's most probable part that reached the leaf (`edgemocap.forest.votes`).
Each pixel then votes for where its part's centre lies, not only that it belongs to the part.

A node whose u and v are both zero is a height node: its feature is the pixel's height above
the floor (`edgemocap.forest.features`); `Forest.uses_height` says whether a forest has any.

File (.npz, no pickle): format "edgemocap-forest", version 4 (version 3, the same with every
node's offsets u and v written out, version 2, also without leaf offsets, and version 1, also
without the height feature, are still read), part_names, the node fields as separate arrays,
roots, leaves, leaf_scale, background_depth, feature_clip, the candidate feature table
(feature_u, feature_v, feature_height), feature_index (each node's row of that table), a JSON
`meta` string (training settings; `focal_px`, the training views' camera focal length (fx, fy),
which `kernel.camera_offsets` scales the feature offsets by, is 525 when absent), leaf_offsets
((n_leaves, 3) int8 in steps of leaf_offset_step metres, -128 for none; (0, 3) when the forest
has none) and leaf_offset_step. u and v are (0, 2) when the table and feature_index give them
(every forest `train_forest` makes): they repeat the table row by row, and took 5.7 MB of the
shipped forest's 27.3 in version 3.

What the pixel kernel walks is `Forest.compact` (`CompactForest`, built once per loaded forest,
~0.1 s; the file format is unchanged): 8-byte nodes in depth-first preorder, so a node's left
child is the next node and a whole tree of ~220k nodes (1.7 MB) fits in this machine's 2 MB L2
where the 32-byte table (7 MB a tree) did not:
    word 0 threshold (float32, the same rounded-down value as above: traversal stays exact)
    word 1 info (int32): leaf -> -(leaf row) - 1; internal -> (right - node) << feature_bits
           | offset row, the offsets (ux, uy, vx, vy) living in a small (n_offsets, 4) table.
With an earlier forest (3 trees, 655k nodes) the walk takes 0.5-0.6x the time it took on the
32-byte table (see `edgemocap.forest.kernel`), same probabilities bit for bit. A Forest's arrays
are treated as immutable: `compact` is built once and not refreshed.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from edgemocap.errors import BadFileError
from edgemocap.forest.features import BACKGROUND_DEPTH_M, FEATURE_CLIP_M, FeatureTable
from edgemocap.frames import BODY_PARTS
from edgemocap.npzio import save_npz

FORMAT = "edgemocap-forest"
VERSION = 4
READABLE_VERSIONS = (1, 2, 3, 4)
LEAF = -1
DEFAULT_FOCAL_PX = 525.0  # CameraIntrinsics.kinect_default(), the training views' camera
N_COLUMNS = len(BODY_PARTS) + 1  # background + parts
_LEAF_DTYPES = {"uint8": np.uint8, "uint16": np.uint16, "float32": np.float32}


@dataclass(frozen=True)
class Forest:
    """A forest ready for `edgemocap.forest.kernel`. See the module doc for the layout."""

    nodes: np.ndarray  # (n_nodes, 8) float32, packed
    roots: np.ndarray  # (n_trees,) int32
    leaves: np.ndarray  # (n_leaves, 16) uint8 | uint16 | float32
    leaf_scale: float
    background_depth: float = BACKGROUND_DEPTH_M
    feature_clip: float = FEATURE_CLIP_M
    part_names: tuple = BODY_PARTS
    feature_table: FeatureTable | None = None
    meta: dict = field(default_factory=dict)
    feature_index: np.ndarray | None = None  # (n_nodes,) int32 row of feature_table per node
    leaf_offsets: np.ndarray | None = None  # (n_leaves, 3) float32 metres, NaN = unknown

    @property
    def nodes_i(self) -> np.ndarray:
        return self.nodes.view(np.int32)

    @property
    def n_trees(self) -> int:
        return int(self.roots.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def left(self):
        return self.nodes_i[:, 0]

    @property
    def right(self):
        return self.nodes_i[:, 1]

    @property
    def u(self):
        return self.nodes[:, 2:4]

    @property
    def v(self):
        return self.nodes[:, 4:6]

    @property
    def threshold(self):
        return self.nodes[:, 6]

    @cached_property
    def uses_height(self) -> bool:
        """Whether any node splits on the height above the floor (all-zero offsets)."""
        internal = self.left != LEAF
        return bool(np.any(internal & ~self.nodes[:, 2:6].any(axis=1)))

    @property
    def has_votes(self) -> bool:
        return self.leaf_offsets is not None

    @cached_property
    def focal_px(self) -> tuple[float, float]:
        """(fx, fy) of the camera the training views were rendered with: an offset of u px*m
        covers u / fx metres there. Forests trained before it was recorded in `meta` used the
        Kinect default, 525 px. Read once (the kernel asks for it every frame)."""
        focal = self.meta.get("focal_px", (DEFAULT_FOCAL_PX, DEFAULT_FOCAL_PX))
        try:
            fx, fy = (float(f) for f in focal)
        except (TypeError, ValueError):
            fx = fy = float("nan")
        if not (np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0):
            raise BadFileError(f"forest meta focal_px must be two positive numbers, got {focal!r}")
        return fx, fy

    @cached_property
    def compact(self) -> CompactForest:
        """The 8-byte-node layout the pixel kernel walks (built on first use, then kept)."""
        return compact_forest(self)

    def depth(self) -> int:
        """Largest root-to-leaf depth (edges)."""
        left, right = self.left, self.right
        best = 0
        for root in self.roots:
            stack = [(int(root), 0)]
            while stack:
                n, d = stack.pop()
                if left[n] == LEAF:
                    best = max(best, d)
                else:
                    stack += [(int(left[n]), d + 1), (int(right[n]), d + 1)]
        return best


@dataclass(frozen=True)
class CompactForest:
    """A forest in the kernel's compact layout (see the module doc).

    nodes: (n_nodes, 2) float32 [threshold, info bits]; info: the int32 view of the same memory.
    offsets: (n_offsets, 4) float32 ux, uy, vx, vy (px*m) of the features the nodes use.
    feature_bits: low bits of info holding the offset row. roots: (n_trees,) int32, preorder
    indices. leaves: the Forest's leaves (same rows, dtype and leaf_scale).
    height_row: the offsets row of the height feature (all zero), -1 when no node uses it.
    leaf_part: (n_leaves,) int32, the part (0..14) a leaf's offset points to the centre of, -1
    for a leaf without one; leaf_offsets: (n_leaves, 3) float32 (zeros where leaf_part is -1).
    """

    nodes: np.ndarray
    offsets: np.ndarray
    feature_bits: int
    roots: np.ndarray
    leaves: np.ndarray
    height_row: int = -1
    leaf_part: np.ndarray | None = None
    leaf_offsets: np.ndarray | None = None

    @property
    def info(self) -> np.ndarray:
        return self.nodes.view(np.int32)


def _preorder(left, right, roots):
    """Node indices in depth-first preorder (left subtree first) per tree, trees in root order."""
    order = []
    for root in roots:
        stack = [int(root)]
        while stack:
            n = stack.pop()
            order.append(n)
            if left[n] != LEAF:
                stack += [int(right[n]), int(left[n])]
    return np.array(order, np.int64)


def _offset_rows(forest: Forest, internal: np.ndarray):
    """(offsets (k, 4) float32, row per node) with offsets[row[n]] == (u[n], v[n])."""
    uv = np.ascontiguousarray(np.concatenate([forest.u, forest.v], axis=1), dtype=np.float32)
    table, fidx = forest.feature_table, forest.feature_index
    if table is not None and fidx is not None and fidx.shape == (forest.n_nodes,) \
            and np.all((fidx >= 0) & (fidx < len(table))):
        offsets = np.concatenate(table.offsets_with_height(), axis=1).astype(np.float32)
        if np.array_equal(offsets[fidx[internal]], uv[internal]):
            return offsets, np.where(internal, fidx, 0)
    keys = uv.view(np.dtype((np.void, 16))).ravel()  # one 16-byte key per node: a 1-D sort
    uniq, row = np.unique(keys[internal], return_inverse=True)
    rows = np.zeros(forest.n_nodes, np.int64)
    rows[internal] = row.ravel()
    offsets = np.frombuffer(uniq.tobytes(), np.float32).reshape(-1, 4)
    return (offsets.copy() if offsets.size else np.zeros((1, 4), np.float32)), rows


def compact_forest(forest: Forest) -> CompactForest:
    """Re-lay a forest into 8-byte preorder nodes (see the module doc). Raises ValueError when a
    right-child offset does not fit in 31 - feature_bits bits (trees of > ~4M nodes)."""
    left, right, thr = forest.left, forest.right, forest.threshold
    n = forest.n_nodes
    idx = np.arange(n)
    internal = left != LEAF
    if np.all(left[internal] == idx[internal] + 1):  # sklearn's depth-first builder order
        order = idx
    else:
        order = _preorder(left, right, forest.roots)
    new_index = np.full(n, -1, np.int64)
    new_index[order] = np.arange(order.size)
    offsets, rows = _offset_rows(forest, internal)
    bits = max(1, int(offsets.shape[0] - 1).bit_length())
    internal_o = internal[order]
    pos = np.arange(order.size)
    right_off = np.where(internal_o, new_index[right[order]] - pos, 0)
    if np.any(internal_o & (right_off <= 0)) or right_off.max(initial=0) >= 1 << (31 - bits):
        raise ValueError(f"forest too large for the compact layout ({n} nodes, "
                         f"{offsets.shape[0]} distinct features)")
    info = np.where(internal_o, (right_off << bits) | rows[order], -right[order].astype(np.int64) - 1)
    nodes = np.empty((order.size, 2), np.float32)
    nodes[:, 0] = thr[order]
    nodes.view(np.int32)[:, 1] = info.astype(np.int32)
    zero_rows = np.flatnonzero(~offsets.any(axis=1))
    height_row = int(zero_rows[0]) if forest.uses_height and zero_rows.size else -1
    leaf_part, leaf_offsets = _leaf_votes(forest)
    return CompactForest(nodes, offsets, bits, new_index[forest.roots].astype(np.int32),
                         np.ascontiguousarray(forest.leaves), height_row, leaf_part, leaf_offsets)


def leaf_top_parts(forest: Forest) -> np.ndarray:
    """(n_leaves,) int32: each leaf's most probable part (0..14), the part its offset points
    to the centre of: what `edgemocap.forest.votes` learns offsets for and the kernel votes for."""
    return np.argmax(forest.leaves[:, 1:], axis=1).astype(np.int32)


def _leaf_votes(forest: Forest) -> tuple[np.ndarray, np.ndarray]:
    """(leaf_part (n_leaves,) int32, leaf_offsets (n_leaves, 3) float32) as `CompactForest`
    holds them: the part a leaf votes for is its most probable one, -1 without an offset."""
    n_leaves = forest.leaves.shape[0]
    if forest.leaf_offsets is None:
        return np.full(n_leaves, -1, np.int32), np.zeros((n_leaves, 3), np.float32)
    known = np.all(np.isfinite(forest.leaf_offsets), axis=1)
    part = leaf_top_parts(forest)
    return (np.where(known, part, -1).astype(np.int32),
            np.ascontiguousarray(np.where(known[:, None], forest.leaf_offsets, 0.0), np.float32))


def _pack(left, right, u, v, threshold) -> np.ndarray:
    n = left.shape[0]
    nodes = np.zeros((n, 8), np.float32)
    ints = nodes.view(np.int32)
    ints[:, 0] = left
    ints[:, 1] = right
    nodes[:, 2:4] = u
    nodes[:, 4:6] = v
    nodes[:, 6] = threshold
    return nodes


def _round_down_f32(t: np.ndarray) -> np.ndarray:
    t32 = t.astype(np.float32)
    above = t32.astype(np.float64) > t
    t32[above] = np.nextafter(t32[above], np.float32(-np.inf))
    return t32


def quantise_leaves(values: np.ndarray, leaf_dtype: str = "uint16"):
    """Fractions (n, 16) -> (leaves, leaf_scale) in the chosen dtype."""
    if leaf_dtype not in _LEAF_DTYPES:
        raise ValueError(f"leaf_dtype must be one of {sorted(_LEAF_DTYPES)}, got {leaf_dtype!r}")
    dt = _LEAF_DTYPES[leaf_dtype]
    if dt is np.float32:
        return values.astype(np.float32), 1.0
    scale = float(np.iinfo(dt).max)
    return np.rint(np.clip(values, 0.0, 1.0) * scale).astype(dt), scale


def export_sklearn_forest(clf, feature_table: FeatureTable, leaf_dtype: str = "uint16",
                          background_depth: float = BACKGROUND_DEPTH_M,
                          feature_clip: float = FEATURE_CLIP_M, meta: dict | None = None) -> Forest:
    """Flatten a fitted scikit-learn RandomForestClassifier / ExtraTreesClassifier.

    The classifier must have been fitted on `feature_matrix(..., feature_table)` columns with
    labels in 0..15 (0 = background, k = BODY_PARTS[k - 1]). Since scikit-learn 1.4.1,
    `tree_.value` holds class fractions per node; classes absent from training get 0.
    """
    estimators = getattr(clf, "estimators_", None)
    if not estimators:
        raise ValueError("export_sklearn_forest needs a fitted forest classifier")
    classes = np.asarray(clf.classes_)
    if classes.ndim != 1 or not np.all((classes >= 0) & (classes < N_COLUMNS)) or \
            not np.all(classes == np.round(classes)):
        raise ValueError(f"classifier classes must be labels 0..{N_COLUMNS - 1}, got {classes}")
    if getattr(clf, "n_features_in_", len(feature_table)) != len(feature_table):
        raise ValueError(f"classifier has {clf.n_features_in_} features, table {len(feature_table)}")
    col = classes.astype(np.int64)
    lefts, rights, us, vs, thrs, vals, roots, feats = [], [], [], [], [], [], [], []
    node_off = leaf_off = 0
    for est in estimators:
        tree = est.tree_
        cl, cr = tree.children_left, tree.children_right
        is_leaf = cl == -1
        n = cl.shape[0]
        leaf_rows = np.cumsum(is_leaf) - 1 + leaf_off
        left = np.where(is_leaf, LEAF, cl + node_off)
        right = np.where(is_leaf, leaf_rows, cr + node_off)
        feat = np.where(is_leaf, 0, tree.feature)
        feats.append(feat)
        table_u, table_v = feature_table.offsets_with_height()
        u = np.where(is_leaf[:, None], 0.0, table_u[feat])
        v = np.where(is_leaf[:, None], 0.0, table_v[feat])
        thr = np.where(is_leaf, 0.0, tree.threshold)
        value = tree.value[:, 0, :]
        value = value / np.maximum(value.sum(axis=1, keepdims=True), 1e-300)  # fractions
        full = np.zeros((int(is_leaf.sum()), N_COLUMNS))
        full[:, col] = value[is_leaf]
        lefts.append(left)
        rights.append(right)
        us.append(u)
        vs.append(v)
        thrs.append(thr)
        vals.append(full)
        roots.append(node_off)
        node_off += n
        leaf_off += full.shape[0]
    leaves, scale = quantise_leaves(np.concatenate(vals), leaf_dtype)
    nodes = _pack(np.concatenate(lefts), np.concatenate(rights), np.concatenate(us),
                  np.concatenate(vs), _round_down_f32(np.concatenate(thrs)))
    return Forest(nodes, np.array(roots, np.int32), leaves, scale, float(background_depth),
                  float(feature_clip), BODY_PARTS, feature_table, dict(meta or {}),
                  np.concatenate(feats).astype(np.int32))


def merge_forests(forests: list[Forest], meta: dict | None = None) -> Forest:
    """One forest holding every tree of `forests` (fitted on the same feature table with the
    same leaf quantisation): its probability is the mean over all their trees. Used to train
    each tree on its own renders without holding them all in memory at once."""
    if not forests:
        raise ValueError("merge_forests needs at least one forest")
    first = forests[0]
    for f in forests[1:]:
        if f.leaves.dtype != first.leaves.dtype or f.leaf_scale != first.leaf_scale:
            raise ValueError("forests to merge must share the leaf quantisation")
        if (f.background_depth, f.feature_clip, tuple(f.part_names)) != (
                first.background_depth, first.feature_clip, tuple(first.part_names)):
            raise ValueError("forests to merge must share background depth, clip and parts")
        if (f.feature_table is None) != (first.feature_table is None) or (
                f.feature_table is not None and not (
                    np.array_equal(f.feature_table.u, first.feature_table.u)
                    and np.array_equal(f.feature_table.v, first.feature_table.v)
                    and f.feature_table.height == first.feature_table.height)):
            raise ValueError("forests to merge must share the feature table")
        if f.focal_px != first.focal_px:
            raise ValueError("forests to merge must be trained on the same camera focal length")
    nodes, roots, feats = [], [], []
    node_off = leaf_off = 0
    for f in forests:
        part = f.nodes.copy()
        ints = part.view(np.int32)
        leaf = ints[:, 0] == LEAF
        ints[~leaf, 0] += node_off
        ints[~leaf, 1] += node_off
        ints[leaf, 1] += leaf_off
        nodes.append(part)
        roots.append(f.roots + node_off)
        if f.feature_index is not None:
            feats.append(f.feature_index)
        node_off += f.n_nodes
        leaf_off += f.leaves.shape[0]
    return Forest(np.concatenate(nodes), np.concatenate(roots).astype(np.int32),
                  np.concatenate([f.leaves for f in forests]), first.leaf_scale,
                  first.background_depth, first.feature_clip, first.part_names,
                  first.feature_table, dict(meta if meta is not None else first.meta),
                  np.concatenate(feats).astype(np.int32) if len(feats) == len(forests) else None,
                  np.concatenate([f.leaf_offsets for f in forests])
                  if all(f.has_votes for f in forests) else None)


def save_forest(forest: Forest, path: str | os.PathLike) -> None:
    """Write a forest .npz (see module doc) to exactly `path` (np.savez would add ".npz" to any
    other name), atomically and byte-for-byte reproducibly (`edgemocap.npzio`)."""
    table = forest.feature_table
    u, v = forest.u.copy(), forest.v.copy()
    derived = _offsets_from_table(forest.left, forest.feature_index, table)
    if derived is not None and np.array_equal(derived[0], u) and np.array_equal(derived[1], v):
        u = v = np.zeros((0, 2), np.float32)  # the loader rebuilds them from the table
    save_npz(path, FORMAT, VERSION, dict(
        part_names=np.array(forest.part_names),
        left=forest.left.copy(),
        right=forest.right.copy(),
        u=u,
        v=v,
        threshold=forest.threshold.copy(),
        roots=forest.roots,
        leaves=forest.leaves,
        leaf_scale=np.array(forest.leaf_scale, np.float64),
        background_depth=np.array(forest.background_depth, np.float64),
        feature_clip=np.array(forest.feature_clip, np.float64),
        feature_u=table.u if table is not None else np.zeros((0, 2), np.float32),
        feature_v=table.v if table is not None else np.zeros((0, 2), np.float32),
        feature_height=np.array(table is not None and table.height),
        meta=np.array(json.dumps(forest.meta)),
        feature_index=(forest.feature_index if forest.feature_index is not None
                       else np.zeros(0, np.int32)),
        leaf_offsets=_quantise_offsets(forest.leaf_offsets) if forest.has_votes
        else np.zeros((0, 3), np.int8),
        leaf_offset_step=np.array(OFFSET_STEP_M, np.float64),
    ))


def _offsets_from_table(left, feature_index, table):
    """Each node's (u, v) from its row of the feature table, zeros at leaves; None when the
    forest has no table or no feature index to give them."""
    if table is None or feature_index is None or feature_index.shape != left.shape:
        return None
    table_u, table_v = table.offsets_with_height()
    if feature_index.size and not 0 <= int(feature_index.min()) <= int(feature_index.max()) \
            < table_u.shape[0]:
        return None
    leaf = (left == LEAF)[:, None]
    return (np.where(leaf, 0.0, table_u[feature_index]).astype(np.float32),
            np.where(leaf, 0.0, table_v[feature_index]).astype(np.float32))


# Leaf offsets in the file: int8 steps of 2.5 mm (+-0.3175 m; the shipped forest's largest is
# 0.35 m, its 99.9th percentile 0.26 m), -128 for none: 3.5 MB where float16 took 7 MB.
OFFSET_STEP_M = 0.0025
_NO_OFFSET = -128


def _quantise_offsets(offsets: np.ndarray) -> np.ndarray:
    steps = np.clip(np.rint(np.nan_to_num(offsets, nan=0.0) / OFFSET_STEP_M), -127, 127)
    return np.where(np.isnan(offsets), _NO_OFFSET, steps).astype(np.int8)


_REQUIRED = {
    "format": None, "version": None, "part_names": None, "left": np.int32, "right": np.int32,
    "u": np.float32, "v": np.float32, "threshold": np.float32, "roots": np.int32, "leaves": None,
    "leaf_scale": None, "background_depth": None, "feature_clip": None,
}


def load_forest(path: str | os.PathLike) -> Forest:
    """Read and check a forest .npz. Raises BadFileError naming the file on any problem."""
    path = os.fspath(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise BadFileError(f"{path}: forest file not found") from None
    except (OSError, ValueError) as e:
        raise BadFileError(f"{path}: not a readable .npz forest file ({e})") from None

    def bad(msg):
        return BadFileError(f"{path}: {msg}")

    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise bad(f"not an edgemocap forest (missing {', '.join(missing)})")
    if str(data["format"]) != FORMAT:
        raise bad(f"format is {str(data['format'])!r}, expected {FORMAT!r}")
    if int(data["version"]) not in READABLE_VERSIONS:
        raise bad(f"forest format version {int(data['version'])} is not supported "
                  f"(this edgemocap reads versions {', '.join(map(str, READABLE_VERSIONS))}); "
                  "retrain or update edgemocap")
    if tuple(str(p) for p in data["part_names"]) != BODY_PARTS:
        raise bad("part names differ from this edgemocap's BODY_PARTS; retrain the forest")
    for k, dt in _REQUIRED.items():
        if dt is not None and data[k].dtype != dt:
            raise bad(f"field {k!r} has dtype {data[k].dtype}, expected {np.dtype(dt)}")
    left, right, u, v, thr = data["left"], data["right"], data["u"], data["v"], data["threshold"]
    roots, leaves = data["roots"], data["leaves"]
    n = left.shape[0]
    table = None
    if "feature_u" in data and data["feature_u"].shape[0] > 0:
        table = FeatureTable(data["feature_u"].astype(np.float32), data["feature_v"].astype(np.float32),
                             bool(data["feature_height"]) if "feature_height" in data else False)
    fidx = data.get("feature_index")
    fidx = fidx.astype(np.int32) if fidx is not None and fidx.shape == (n,) else None
    if int(data["version"]) >= 4 and u.shape == v.shape == (0, 2) and n > 0:
        derived = _offsets_from_table(left, fidx, table)
        if derived is None:
            raise bad("node offsets left out but no feature table and index to give them")
        u, v = derived
    if not (left.ndim == right.ndim == thr.ndim == 1 and right.shape[0] == thr.shape[0] == n
            and u.shape == v.shape == (n, 2)):
        raise bad("node arrays have inconsistent shapes")
    if leaves.ndim != 2 or leaves.shape[1] != N_COLUMNS or leaves.dtype.name not in _LEAF_DTYPES:
        raise bad(f"leaves must be (n, {N_COLUMNS}) of {sorted(_LEAF_DTYPES)}")
    is_leaf = left == LEAF
    if roots.ndim != 1 or roots.size == 0 or np.any((roots < 0) | (roots >= n)):
        raise bad("roots out of range")
    if np.any(~is_leaf & ((left < 0) | (left >= n) | (right < 0) | (right >= n))):
        raise bad("child index out of range")
    if np.any(is_leaf & ((right < 0) | (right >= leaves.shape[0]))):
        raise bad("leaf index out of range")
    # children must come after their parent (sklearn order): no cycles, traversal terminates
    idx = np.arange(n)
    if np.any(~is_leaf & ((left <= idx) | (right <= idx))):
        raise bad("a child precedes its parent (corrupt tree)")
    scale = float(data["leaf_scale"])
    if not scale > 0:
        raise bad("leaf_scale must be > 0")
    meta = {}
    if "meta" in data:
        try:
            meta = json.loads(str(data["meta"]))
        except json.JSONDecodeError:
            raise bad("meta is not valid JSON") from None
    if int(data["version"]) == 1 and np.any(~is_leaf & ~np.concatenate([u, v], axis=1).any(axis=1)):
        raise bad("a version-1 forest has a node without offsets (corrupt)")
    offsets = data.get("leaf_offsets")
    if offsets is not None and offsets.shape[0] == 0:
        offsets = None
    if offsets is not None:
        if offsets.shape != (leaves.shape[0], 3) or offsets.dtype != np.int8:
            raise bad(f"leaf_offsets must be ({leaves.shape[0]}, 3) int8, one row per leaf")
        step = float(data.get("leaf_offset_step", np.nan))
        if not 0 < step <= 0.01:
            raise bad("leaf_offset_step must be a step of at most 1 cm")
        none = np.any(offsets == _NO_OFFSET, axis=1)
        offsets = np.where(none[:, None], np.nan, offsets * step).astype(np.float32)
    return Forest(_pack(left, right, u, v, thr), roots.astype(np.int32), leaves, scale,
                  float(data["background_depth"]), float(data["feature_clip"]), BODY_PARTS,
                  table, meta, fidx, offsets)
