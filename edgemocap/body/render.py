"""Analytic depth + body-part label renderer (Numba) for any pinhole camera.

Rays: pixel (u, v) looks along d = ((u - cx) / fx, (v - cy) / fy, 1) in the camera frame
(OpenCV: x right, y down, z forward), so the ray parameter t of a hit at t d IS its depth along
the optical axis, the depth convention of `edgemocap.frames`. Nothing is normalised per pixel.

Per frame: each body primitive (`edgemocap.body.model`, a capsule in a scaled frame) is moved
to the camera frame and its screen rectangle is bounded by projecting the two end cubes of side
2 max(r_u, r_v); only pixels in that rectangle are ray-cast against it, into a z-buffer that
starts as a copy of the background. The background (floor, walls, ceiling, clutter boxes, all
analytic, label 0) depends only on the camera and the room, so it is cast once per camera.
Rows are split between threads (`prange`): each thread owns whole rows, so the z-buffer needs
no locks. Outputs: depth (H, W) float32 metres, 0 = nothing hit; labels (H, W) uint8,
0 = background, k = BODY_PARTS[k - 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from edgemocap._numba import jit, pjit, prange
from edgemocap.body.model import Primitives
from edgemocap.frames import CameraIntrinsics

_NEAR_M = 1e-3  # a primitive reaching closer than this to the camera plane gets the whole image


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: intrinsics and its pose, world_from_camera (4, 4) float64 rigid."""

    intrinsics: CameraIntrinsics
    world_from_camera: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.world_from_camera, dtype=np.float64)
        if t.shape != (4, 4) or not np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-6):
            raise ValueError("world_from_camera must be a (4, 4) rigid transform")
        object.__setattr__(self, "world_from_camera", t)

    @staticmethod
    def looking_at(distance: float = 2.8, height: float = 1.0, yaw_deg: float = 0.0,
                   pitch_deg: float = 0.0, target=(0.0, 0.0, 0.0),
                   intrinsics: CameraIntrinsics | None = None) -> Camera:
        """A camera `distance` metres (horizontally) from `target`, `height` m above the floor.

        yaw_deg = 0 puts the camera on the target's +Z side looking along -Z, so world X is the
        camera's right, world Y up and world Z towards the camera; positive yaw moves the
        camera counter-clockwise seen from above (towards +X). pitch_deg > 0 tilts it down.
        Only the target's x and z are used: the view is horizontal before the pitch.
        """
        intrinsics = intrinsics or CameraIntrinsics.kinect_default()
        yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
        back = np.array([math.sin(yaw), 0.0, math.cos(yaw)])  # target -> camera, horizontal
        right = np.array([math.cos(yaw), 0.0, -math.sin(yaw)])
        forward = -back * math.cos(pitch) + np.array([0.0, -math.sin(pitch), 0.0])
        down = np.cross(forward, right)
        centre = np.array([target[0], height, target[2]], dtype=np.float64) + distance * back
        t = np.eye(4)
        t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = right, down, forward, centre
        return Camera(intrinsics, t)

    @property
    def camera_from_world(self) -> np.ndarray:
        r, c = self.world_from_camera[:3, :3], self.world_from_camera[:3, 3]
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ c
        return out

    @property
    def position(self) -> np.ndarray:
        return self.world_from_camera[:3, 3].copy()

    def project(self, points_world) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) (u, v) and depths (N,) of world points (N, 3)."""
        cam = np.asarray(points_world, float) @ self.camera_from_world[:3, :3].T
        cam = cam + self.camera_from_world[:3, 3]
        return self.intrinsics.project(cam), cam[:, 2]


@dataclass(frozen=True)
class Room:
    """The static background, in the camera's room frame: origin on the floor under the camera,
    x = the camera's horizontal right, y up, z = its horizontal viewing direction, metres.

    floor: the plane y = 0. back_wall: plane z = back_wall (None = none). side_walls: planes
    x = +-side_walls. ceiling: plane y = ceiling. boxes: axis-aligned boxes
    (x0, y0, z0, x1, y1, z1) in the room frame (furniture, clutter). Everything is label 0.
    """

    floor: bool = True
    back_wall: float | None = 4.2
    side_walls: float | None = 2.2
    ceiling: float | None = None
    boxes: tuple[tuple[float, float, float, float, float, float], ...] = field(default=())

    @staticmethod
    def empty() -> Room:
        return Room(floor=False, back_wall=None, side_walls=None)

    @staticmethod
    def random(rng: np.random.Generator, clear_distance: float = 2.8,
               clear_radius: float = 0.9, max_boxes: int = 4) -> Room:
        """A random room with 0..max_boxes clutter boxes kept out of a disc of `clear_radius`
        around the point `clear_distance` metres in front of the camera (the performer)."""
        back = float(rng.uniform(3.6, 6.0))
        side = float(rng.uniform(1.6, 3.0))
        boxes = []
        for _ in range(int(rng.integers(0, max_boxes + 1))):
            for _attempt in range(10):
                w, d, h = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.9), rng.uniform(0.3, 1.3)
                x = rng.uniform(-side + w / 2, side - w / 2)
                z = rng.uniform(1.0, back - d / 2)
                dx = max(abs(x) - w / 2, 0.0)
                dz = max(abs(z - clear_distance) - d / 2, 0.0)
                if math.hypot(dx, dz) > clear_radius:
                    boxes.append((x - w / 2, 0.0, z - d / 2, x + w / 2, h, min(z + d / 2, back)))
                    break
        ceiling = float(rng.uniform(2.4, 3.0)) if rng.random() < 0.5 else None
        return Room(True, back, side, ceiling, tuple(tuple(float(v) for v in b) for b in boxes))

    def planes(self) -> np.ndarray:
        """(K, 2) float64 rows (axis, value): the plane room[axis] == value."""
        rows = []
        if self.floor:
            rows.append((1, 0.0))
        if self.ceiling is not None:
            rows.append((1, self.ceiling))
        if self.back_wall is not None:
            rows.append((2, self.back_wall))
        if self.side_walls is not None:
            rows += [(0, self.side_walls), (0, -self.side_walls)]
        return np.asarray(rows, dtype=np.float64).reshape(-1, 2)


def room_from_camera(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(3, 3) rows = the room axes in camera coordinates, and the camera centre in room coords."""
    r = camera.world_from_camera[:3, :3]
    fwd = r[:, 2].copy()
    fwd[1] = 0.0
    if np.linalg.norm(fwd) < 1e-6:  # looking straight down or up: use the camera's up
        fwd = -r[:, 1].copy()
        fwd[1] = 0.0
    fwd /= np.linalg.norm(fwd)
    up = np.array([0.0, 1.0, 0.0])
    right = np.cross(fwd, up)  # x = forward x up is the right-hand side looking along fwd
    axes_world = np.stack([right, up, fwd])
    axes_cam = axes_world @ r  # row k: room axis k in camera coordinates
    origin = np.array([0.0, camera.world_from_camera[1, 3], 0.0])
    return np.ascontiguousarray(axes_cam), origin


@jit
def _capsule_hit(ox, oy, oz, dx, dy, dz, h, c_cyl):
    """First hit t > 0 of o + t d with the unit capsule from (0,0,0) to (0,0,h), or -1.

    The infinite cylinder's entry decides: inside the z range it is the hit; below/above, the
    capsule can only be entered through that end's sphere (Quilez's ray-capsule, with an
    unnormalised d). A ray parallel to the axis tries both spheres.
    """
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    if a > 1e-14:
        disc = b * b - a * c_cyl
        if disc < 0.0:
            return -1.0
        t = (-b - math.sqrt(disc)) / a
        z = oz + t * dz
        if 0.0 <= z <= h:
            return t if t > 0.0 else -1.0
        cz = 0.0 if z < 0.0 else h
        return _sphere_hit(ox, oy, oz - cz, dx, dy, dz, a)
    if c_cyl > 0.0:
        return -1.0
    t0 = _sphere_hit(ox, oy, oz, dx, dy, dz, a)
    t1 = _sphere_hit(ox, oy, oz - h, dx, dy, dz, a)
    if t0 > 0.0 and (t1 <= 0.0 or t0 < t1):
        return t0
    return t1


@jit
def _sphere_hit(ox, oy, oz, dx, dy, dz, a):
    dd = a + dz * dz
    b = ox * dx + oy * dy + oz * dz
    c = ox * ox + oy * oy + oz * oz - 1.0
    disc = b * b - dd * c
    if disc < 0.0:
        return -1.0
    t = (-b - math.sqrt(disc)) / dd
    return t if t > 0.0 else -1.0


@jit
def _prepare(p0, p1, radii, axes, rot, trans, fx, fy, cx, cy, width, height,
             mat, org, hlen, zmin, box):
    """Per primitive: camera-dir -> unit-frame matrix, unit-frame camera centre, scaled length,
    nearest possible depth, and the screen rectangle (u0, u1, v0, v1), empty when u0 > u1."""
    for i in range(p0.shape[0]):
        a = np.empty(3)
        e = np.empty(3)
        for k in range(3):
            a[k] = trans[k] + rot[k, 0] * p0[i, 0] + rot[k, 1] * p0[i, 1] + rot[k, 2] * p0[i, 2]
            e[k] = trans[k] + rot[k, 0] * p1[i, 0] + rot[k, 1] * p1[i, 1] + rot[k, 2] * p1[i, 2]
        ru = radii[i, 0]
        rv = radii[i, 1]
        rc = min(ru, rv)
        inv = (1.0 / ru, 1.0 / rv, 1.0 / rc)
        for r in range(3):
            acc = 0.0
            for k in range(3):
                ak = (rot[k, 0] * axes[i, r, 0] + rot[k, 1] * axes[i, r, 1]
                      + rot[k, 2] * axes[i, r, 2])
                mat[i, r, k] = inv[r] * ak
                acc += ak * a[k]
            org[i, r] = -inv[r] * acc
        length = math.sqrt((e[0] - a[0]) ** 2 + (e[1] - a[1]) ** 2 + (e[2] - a[2]) ** 2)
        hlen[i] = length / rc
        rb = max(ru, rv)
        zlo = min(a[2], e[2]) - rb
        zhi = max(a[2], e[2]) + rb
        zmin[i] = zlo
        if zhi <= _NEAR_M:
            box[i, 0], box[i, 1], box[i, 2], box[i, 3] = 1, 0, 1, 0
            continue
        if zlo <= _NEAR_M:
            box[i, 0], box[i, 1], box[i, 2], box[i, 3] = 0, width - 1, 0, height - 1
            continue
        xmin = 1e30
        xmax = -1e30
        ymin = 1e30
        ymax = -1e30
        for q in (a, e):
            for zz in (q[2] - rb, q[2] + rb):
                xmin = min(xmin, (q[0] - rb) / zz)
                xmax = max(xmax, (q[0] + rb) / zz)
                ymin = min(ymin, (q[1] - rb) / zz)
                ymax = max(ymax, (q[1] + rb) / zz)
        u0 = max(int(np.floor(fx * xmin + cx)), 0)
        u1 = min(int(np.ceil(fx * xmax + cx)), width - 1)
        v0 = max(int(np.floor(fy * ymin + cy)), 0)
        v1 = min(int(np.ceil(fy * ymax + cy)), height - 1)
        box[i, 0], box[i, 1], box[i, 2], box[i, 3] = u0, u1, v0, v1


# Parallel over rows, also for the depth check's 160 x 120 image (`edgemocap.depth_check`): a
# serial twin took a call there 160 -> 87 us (in the frame loop, the bundled walk) but moved
# the tracker's throughput x1.03 on one thread and x0.95 pipelined (8 alternated runs each,
# paired medians, session 31): within this box's noise either way, so one kernel.
@pjit
def _raster(xn, yn, bg_depth, bg_labels, mat, org, hlen, zmin, box, prim_labels, n_prim,
            depth, labels):
    height, width = depth.shape
    for v in prange(height):
        y = yn[v]
        for u in range(width):
            depth[v, u] = bg_depth[v, u]  # +inf where the background has nothing
            labels[v, u] = bg_labels[v, u]
        for i in range(n_prim):
            if v < box[i, 2] or v > box[i, 3]:
                continue
            m = mat[i]
            b0 = m[0, 1] * y + m[0, 2]
            b1 = m[1, 1] * y + m[1, 2]
            b2 = m[2, 1] * y + m[2, 2]
            ox = org[i, 0]
            oy = org[i, 1]
            oz = org[i, 2]
            c_cyl = ox * ox + oy * oy - 1.0
            h = hlen[i]
            z_near = zmin[i]
            lab = prim_labels[i]
            for u in range(box[i, 0], box[i, 1] + 1):
                current = depth[v, u]
                if current <= z_near:
                    continue
                x = xn[u]
                t = _capsule_hit(ox, oy, oz, m[0, 0] * x + b0, m[1, 0] * x + b1,
                                 m[2, 0] * x + b2, h, c_cyl)
                if t > 0.0 and t < current:
                    depth[v, u] = t
                    labels[v, u] = lab
        for u in range(width):
            if depth[v, u] == np.inf:
                depth[v, u] = 0.0


@pjit
def _background(xn, yn, axes, origin, planes, boxes, depth):
    """Cast the room: nearest hit over axis-aligned planes and boxes of the room frame, or inf."""
    height, width = depth.shape
    for v in prange(height):
        for u in range(width):
            d = np.empty(3)
            for k in range(3):
                d[k] = axes[k, 0] * xn[u] + axes[k, 1] * yn[v] + axes[k, 2]
            best = np.inf
            for p in range(planes.shape[0]):
                k = int(planes[p, 0])
                if abs(d[k]) > 1e-12:
                    t = (planes[p, 1] - origin[k]) / d[k]
                    if 0.0 < t < best:
                        best = t
            for b in range(boxes.shape[0]):
                t_in = -np.inf
                t_out = np.inf
                for k in range(3):
                    lo = boxes[b, k]
                    hi = boxes[b, k + 3]
                    if abs(d[k]) < 1e-12:
                        if origin[k] < lo or origin[k] > hi:
                            t_in = np.inf
                        continue
                    t1 = (lo - origin[k]) / d[k]
                    t2 = (hi - origin[k]) / d[k]
                    t_in = max(t_in, min(t1, t2))
                    t_out = min(t_out, max(t1, t2))
                if t_in <= t_out and t_in > 0.0 and t_in < best:
                    best = t_in
            depth[v, u] = best


class Renderer:
    """Owns the output buffers of one camera; `render(primitives)` fills and returns them.

    The returned depth (H, W) float32 and labels (H, W) uint8 are the renderer's own buffers,
    overwritten by the next call: copy them to keep a frame.
    """

    def __init__(self, camera: Camera, room: Room | None = None, max_primitives: int = 64):
        self.room = Room() if room is None else room
        self._capacity = 0
        self._reserve(max_primitives)
        self.set_camera(camera)

    def _reserve(self, n: int) -> None:
        if n <= self._capacity:
            return
        self._capacity = n
        self._mat = np.empty((n, 3, 3))
        self._org = np.empty((n, 3))
        self._hlen = np.empty(n)
        self._zmin = np.empty(n)
        self._box = np.empty((n, 4), dtype=np.int32)
        self._labels_p = np.zeros(n, dtype=np.uint8)

    def set_camera(self, camera: Camera) -> None:
        self.camera = camera
        intr = camera.intrinsics
        shape = (intr.height, intr.width)
        self._xn = (np.arange(intr.width, dtype=np.float64) - intr.cx) / intr.fx
        self._yn = (np.arange(intr.height, dtype=np.float64) - intr.cy) / intr.fy
        self.depth = np.zeros(shape, dtype=np.float32)
        self.labels = np.zeros(shape, dtype=np.uint8)
        self._bg_labels = np.zeros(shape, dtype=np.uint8)
        cw = camera.camera_from_world
        self._rot = np.ascontiguousarray(cw[:3, :3])
        self._trans = np.ascontiguousarray(cw[:3, 3])
        self._cast_background()

    def set_room(self, room: Room) -> None:
        self.room = room
        self._cast_background()

    def _cast_background(self) -> None:
        if not self.room.boxes and not len(self.room.planes()):  # an empty room: nothing to hit
            self._bg_depth = np.full(self.depth.shape, np.inf, dtype=np.float32)
            return
        axes, origin = room_from_camera(self.camera)
        boxes = np.asarray(self.room.boxes, dtype=np.float64).reshape(-1, 6)
        lo = np.minimum(boxes[:, :3], boxes[:, 3:])
        hi = np.maximum(boxes[:, :3], boxes[:, 3:])
        boxes = np.ascontiguousarray(np.concatenate([lo, hi], axis=1))
        self._bg_depth = np.empty(self.depth.shape, dtype=np.float32)
        _background(self._xn, self._yn, axes, origin, self.room.planes(), boxes,
                    self._bg_depth)

    def background(self) -> np.ndarray:
        """The room alone: depth (H, W) float32, 0 = nothing hit."""
        return np.where(np.isfinite(self._bg_depth), self._bg_depth, 0).astype(np.float32)

    def render(self, primitives: Primitives | None) -> tuple[np.ndarray, np.ndarray]:
        """Depth and labels of the room with the primitives (world frame) in it."""
        n = 0 if primitives is None else len(primitives)
        self._reserve(n)
        intr = self.camera.intrinsics
        if n:
            p = primitives
            _prepare(_f64(p.p0, (n, 3)), _f64(p.p1, (n, 3)), _f64(p.radii, (n, 2)),
                     _f64(p.axes, (n, 3, 3)), self._rot, self._trans, float(intr.fx),
                     float(intr.fy), float(intr.cx), float(intr.cy), int(intr.width),
                     int(intr.height), self._mat, self._org, self._hlen, self._zmin, self._box)
            self._labels_p[:n] = p.labels
        _raster(self._xn, self._yn, self._bg_depth, self._bg_labels, self._mat, self._org,
                self._hlen, self._zmin, self._box, self._labels_p, n, self.depth, self.labels)
        return self.depth, self.labels


def _f64(array, shape) -> np.ndarray:
    out = np.ascontiguousarray(array, dtype=np.float64)
    if out.shape != shape:
        raise ValueError(f"primitive array of shape {out.shape}, expected {shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError("primitive arrays must be finite")
    return out


def render_depth(camera: Camera, primitives: Primitives | None, room: Room | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """One-shot render (allocates a Renderer): copies of depth and labels."""
    depth, labels = Renderer(camera, room).render(primitives)
    return depth.copy(), labels.copy()


def warmup() -> None:
    """Compile the renderer's kernels on an 8x6 image with one capsule."""
    intr = CameraIntrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
    camera = Camera.looking_at(2.0, 1.0, intrinsics=intr)
    prims = Primitives(np.array([[0.0, 0.5, 0.0]]), np.array([[0.0, 1.0, 0.0]]),
                       np.array([[0.1, 0.1]]),
                       np.array([[[1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]]]),
                       np.array([1], np.uint8), np.array([0], np.int32))
    Renderer(camera, Room(boxes=((0.5, 0.0, 1.0, 1.0, 0.5, 1.5),))).render(prims)
