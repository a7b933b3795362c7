"""Depth-difference features of Shotton et al. (CVPR 2011).

    f(x) = d(x + u / d(x)) - d(x + v / d(x))

x: a foreground pixel; d: depth in metres; u, v: offsets in pixel*metres (column, row), divided by
the depth at x so a feature covers the same body extent at any distance (an offset of u px*m is
u / fx metres sideways; on a camera of another focal length than the training views' the kernel
scales the offsets, `kernel.camera_offsets`). Probes are rounded to the nearest pixel; a probe
outside the image or on background (mask False or depth 0) reads BACKGROUND_DEPTH_M. The
difference is clipped to +-FEATURE_CLIP_M, so "probe on background" is one value whatever the
depth at x.
A unary feature has v = 0: f = d(x + u / d) - d(x).

The height feature (a table with `height=True` has it as its last column) is the pixel's height
above the floor in metres: h(x) = n . X(x) + d for the floor plane (n, d) of the frame
(camera-frame, as `Segmentation.floor_plane`) and X(x) the back-projected pixel. Depth
differences are blind to where a pixel is along the body's vertical once the body is bent or
turned; the floor plane, found anyway to define the world frame, says it directly. In an
exported forest a height node carries the all-zero offset pair u = v = 0 (as a depth
difference that is the constant 0, which no tree ever splits on). Measured on single trees of
1500 views, held-out renders: per-pixel accuracy 61.8 -> 64.0% and 62.3 -> 63.8% (two seeds);
the full forest (4 x 6000 views, `train-forest --height-feature on`) labelled held-out
renders better (77.6 vs 76.4% per pixel, marker p90 13.9 vs 15.0 cm) but tracked the tuning
motions worse (48.1 vs 45.8 mm: a kick's raised leg sits at waist height) and bodies cut off
at mid-thigh much worse (76.3 vs 84.0% per pixel, even with the floor known), so the shipped
forest does not use it.

Probes outside the image reading the nearest edge pixel instead (a performer cut by the
image's edge then seems to go on past it), tried with the shipped forest as it is: tracked
the tuning motions crossing the room no better (one seed: 31.0 mm both, mAP 88.3 -> 88.0%),
so they read the constant.

Kernels read a "probe image": depth where the mask is set, BACKGROUND_DEPTH_M elsewhere
(`probe_image`), so each probe is one load.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemocap._numba import jit, pjit, prange

BACKGROUND_DEPTH_M = 10.0
FEATURE_CLIP_M = 2.0


@dataclass(frozen=True)
class FeatureTable:
    """Candidate features: offsets u, v (n, 2) float32 pixel*metres, (column, row) order;
    with `height`, one more feature (column n): the height above the floor (module doc)."""

    u: np.ndarray
    v: np.ndarray
    height: bool = False

    def __post_init__(self):
        for name in ("u", "v"):
            a = getattr(self, name)
            if a.ndim != 2 or a.shape[1] != 2 or a.dtype != np.float32:
                raise ValueError(f"FeatureTable.{name} must be (n, 2) float32, got {a.shape} {a.dtype}")
        if self.u.shape != self.v.shape:
            raise ValueError("FeatureTable.u and .v must have the same shape")

    def __len__(self) -> int:
        return self.u.shape[0] + int(self.height)

    @property
    def n_offsets(self) -> int:
        return self.u.shape[0]

    def offsets_with_height(self) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) with one row per column of the feature matrix: the height column's row is
        the all-zero pair that marks a height node in an exported forest."""
        if not self.height:
            return self.u, self.v
        zero = np.zeros((1, 2), np.float32)
        return np.concatenate([self.u, zero]), np.concatenate([self.v, zero])


def make_feature_table(n_features: int, max_offset_px_m: float = 250.0, seed: int = 0,
                       unary_fraction: float = 0.25, height: bool = False) -> FeatureTable:
    """Random offsets, uniform in [-max, max]^2 pixel*metres; `unary_fraction` of them with
    v = 0 (depth relative to the pixel itself); with `height`, the height feature besides.
    Same seed, same table."""
    if n_features < 1:
        raise ValueError("n_features must be >= 1")
    if not max_offset_px_m > 0:
        raise ValueError("max_offset_px_m must be > 0")
    rng = np.random.default_rng(seed)
    u = rng.uniform(-max_offset_px_m, max_offset_px_m, (n_features, 2))
    v = rng.uniform(-max_offset_px_m, max_offset_px_m, (n_features, 2))
    n_unary = round(unary_fraction * n_features)
    v[rng.permutation(n_features)[:n_unary]] = 0.0
    return FeatureTable(u.astype(np.float32), v.astype(np.float32), height)


@jit
def _probe_region(depth, mask, background, out, r0, r1, c0, c1):
    """out[r0:r1, c0:c1] = depth where mask and depth > 0, else background."""
    for r in range(r0, r1):
        for c in range(c0, c1):
            z = depth[r, c]
            out[r, c] = z if (mask[r, c] and z > 0.0) else background


@jit
def _probe_image(depth, mask, background, out):
    h, w = depth.shape
    _probe_region(depth, mask, background, out, 0, h, 0, w)


def probe_image(depth: np.ndarray, mask: np.ndarray | None = None, out: np.ndarray | None = None,
                background: float = BACKGROUND_DEPTH_M) -> np.ndarray:
    """(H, W) float32: depth where mask (default: depth > 0) is set, `background` elsewhere."""
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be 2-D, got shape {depth.shape}")
    mask = depth > 0 if mask is None else np.ascontiguousarray(mask, dtype=np.bool_)
    if mask.shape != depth.shape:
        raise ValueError(f"mask shape {mask.shape} differs from depth shape {depth.shape}")
    if out is None:
        out = np.empty(depth.shape, np.float32)
    elif out.shape != depth.shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError("out must be a C-contiguous float32 array of the depth's shape")
    _probe_image(depth, mask, np.float32(background), out)
    return out


@jit
def _probe(img, r, c, z, ox, oy, background):
    """Depth at pixel (r, c) + offset (ox, oy) px*m / z, rounded; background outside."""
    cc = int(np.floor(c + ox / z + np.float32(0.5)))
    rr = int(np.floor(r + oy / z + np.float32(0.5)))
    h, w = img.shape
    if rr < 0 or cc < 0 or rr >= h or cc >= w:
        return background
    return img[rr, cc]


@jit
def _feature(img, r, c, z, ux, uy, vx, vy, background, clip):
    a = _probe(img, r, c, z, ux, uy, background)
    if vx == 0.0 and vy == 0.0:
        b = z
    else:
        b = _probe(img, r, c, z, vx, vy, background)
    f = a - b
    if f > clip:
        f = clip
    elif f < -clip:
        f = -clip
    return f


@pjit
def _feature_matrix(img, rows, cols, u, v, background, clip, out):
    n_feat = u.shape[0]
    for i in prange(rows.shape[0]):
        r = rows[i]
        c = cols[i]
        z = img[r, c]
        for f in range(n_feat):
            out[i, f] = _feature(img, r, c, z, u[f, 0], u[f, 1], v[f, 0], v[f, 1], background, clip)


@jit
def _pixel_heights(probe, rows, cols, n, fx, fy, cx, cy, plane, out):
    """out[i] = n . X + d: height above the floor plane of pixel i's back-projected point."""
    for i in range(n):
        z = probe[rows[i], cols[i]]
        x = (cols[i] - cx) * z / fx
        y = (rows[i] - cy) * z / fy
        out[i] = np.float32(plane[0] * x + plane[1] * y + plane[2] * z + plane[3])


def pixel_heights(probe: np.ndarray, rows: np.ndarray, cols: np.ndarray, intrinsics,
                  floor_plane, out: np.ndarray | None = None) -> np.ndarray:
    """(n,) float32 heights above `floor_plane` ((4,) camera frame, n . p + d = 0, n up) of the
    listed foreground pixels of a probe image (depth in metres)."""
    plane = np.asarray(floor_plane, dtype=np.float64)
    if plane.shape != (4,) or not np.all(np.isfinite(plane)):
        raise ValueError("floor_plane must be 4 finite numbers (nx, ny, nz, d)")
    n = rows.shape[0]
    if out is None:
        out = np.empty(n, np.float32)
    _pixel_heights(probe, rows, cols, n, float(intrinsics.fx), float(intrinsics.fy),
                   float(intrinsics.cx), float(intrinsics.cy), plane, out)
    return out


def lowest_point_floor(probe: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                       intrinsics) -> np.ndarray:
    """The floor plane to use when the frame has none: camera up (-y) as up, through the
    lowest of the listed pixels (so heights start at 0 there)."""
    plane = np.array([0.0, -1.0, 0.0, 0.0])
    if rows.shape[0]:
        plane[3] = -float(pixel_heights(probe, rows, cols, intrinsics, plane).min())
    return plane


def feature_matrix(probe: np.ndarray, rows: np.ndarray, cols: np.ndarray, table: FeatureTable,
                   background: float = BACKGROUND_DEPTH_M, clip: float = FEATURE_CLIP_M,
                   out: np.ndarray | None = None, intrinsics=None,
                   floor_plane=None) -> np.ndarray:
    """Features of pixels (rows[i], cols[i]) of a probe image: (n_pixels, n_features) float32.

    probe: from `probe_image`; every listed pixel must be foreground (depth < background).
    intrinsics, floor_plane: needed by a table with the height feature (its last column).
    """
    probe = np.ascontiguousarray(probe, dtype=np.float32)
    rows = np.ascontiguousarray(rows, dtype=np.int32)
    cols = np.ascontiguousarray(cols, dtype=np.int32)
    if probe.ndim != 2 or rows.ndim != 1 or rows.shape != cols.shape:
        raise ValueError("probe must be 2-D, rows and cols 1-D of equal length")
    h, w = probe.shape
    if rows.size and (rows.min() < 0 or rows.max() >= h or cols.min() < 0 or cols.max() >= w):
        raise ValueError("pixel coordinates outside the image")
    if rows.size and not np.all(probe[rows, cols] < background):
        raise ValueError("feature pixels must be foreground (probe depth < background)")
    if out is None:
        out = np.empty((rows.size, len(table)), np.float32)
    elif out.shape != (rows.size, len(table)) or out.dtype != np.float32:
        raise ValueError("out must be (n_pixels, n_features) float32")
    n_off = table.n_offsets
    if table.height and (intrinsics is None or floor_plane is None):
        raise ValueError("a feature table with the height feature needs intrinsics and floor_plane")
    _feature_matrix(probe, rows, cols, table.u, table.v, np.float32(background), np.float32(clip),
                    out[:, :n_off] if table.height else out)
    if table.height:
        out[:, n_off] = pixel_heights(probe, rows, cols, intrinsics, floor_plane)
    return out


def warmup() -> None:
    depth = np.full((8, 8), 2.0, np.float32)
    img = probe_image(depth)
    rows = np.array([3, 4], np.int32)
    feature_matrix(img, rows, rows, make_feature_table(3, 10.0, 0))
