"""A slow, obviously-correct NumPy reference for `edgemocap.body.render`.

No quadratic solving: each primitive is only asked "is this point inside?" (distance of the
point, mapped into the primitive's unit frame, to the unit segment <= 1, the definition in
`edgemocap.body.model`). Along each pixel ray, points are sampled every `step_m` of depth over
the primitive's bounding-sphere interval; the first inside sample is refined by bisection. A ray
grazing a primitive with a chord shorter than the step can be missed, so compare with a
tolerance on silhouette pixels. The room's planes are intersected in the world frame.
"""

from __future__ import annotations

import numpy as np


def inside(points: np.ndarray, p0, p1, radii, axes) -> np.ndarray:
    """(N,) bool: which world points (N, 3) lie in the primitive."""
    ru, rv = radii
    scale = np.array([ru, rv, min(ru, rv)])
    local = ((points - p0) @ axes.T) / scale
    h = np.linalg.norm(p1 - p0) / scale[2]
    z = np.clip(local[:, 2], 0.0, h)
    dist2 = local[:, 0] ** 2 + local[:, 1] ** 2 + (local[:, 2] - z) ** 2
    return dist2 <= 1.0


def pixel_rays(camera):
    """World ray directions (H, W, 3) scaled so that t is the optical-axis depth, and origin."""
    intr = camera.intrinsics
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1)
    r = camera.world_from_camera[:3, :3]
    return d_cam @ r.T, camera.world_from_camera[:3, 3].copy()


def render_reference(camera, primitives, room=None, step_m: float = 5e-4):
    """Depth (H, W) float64 (0 = nothing) and labels (H, W) uint8, like `Renderer.render`."""
    dirs, origin = pixel_rays(camera)
    shape = dirs.shape[:2]
    best = np.full(shape, np.inf)
    labels = np.zeros(shape, np.uint8)
    if room is not None:
        best = _room_depth(camera, room, dirs, origin)
    flat_dirs = dirs.reshape(-1, 3)
    flat_best = best.reshape(-1)
    flat_labels = labels.reshape(-1)
    for i in range(len(primitives)):
        p0, p1 = primitives.p0[i], primitives.p1[i]
        radii, axes = primitives.radii[i], primitives.axes[i]
        centre = 0.5 * (p0 + p1)
        radius = 0.5 * np.linalg.norm(p1 - p0) + max(radii) + 1e-6
        # Bounding-sphere interval of t for each ray: |o + t d - c| <= radius.
        oc = origin - centre
        a = (flat_dirs**2).sum(1)
        b = flat_dirs @ oc
        c = oc @ oc - radius**2
        disc = b * b - a * c
        rays = np.flatnonzero(disc > 0)
        if rays.size == 0:
            continue
        sq = np.sqrt(disc[rays])
        t0 = np.maximum((-b[rays] - sq) / a[rays], 1e-6)
        t1 = (-b[rays] + sq) / a[rays]
        n_steps = int(np.ceil((t1 - t0).max() / step_m)) + 1
        ts = t0[:, None] + step_m * np.arange(n_steps)[None, :]
        pts = origin + ts[..., None] * flat_dirs[rays, None, :]
        hit = inside(pts.reshape(-1, 3), p0, p1, radii, axes).reshape(ts.shape)
        hit &= ts <= t1[:, None]
        any_hit = hit.any(1)
        first = hit.argmax(1)
        for k in np.flatnonzero(any_hit):
            ray = rays[k]
            j = first[k]
            if j == 0:  # starts inside the bounding interval already inside: take t0
                t_hit = t0[k]
            else:
                lo, hi = ts[k, j - 1], ts[k, j]
                for _ in range(40):
                    mid = 0.5 * (lo + hi)
                    if inside((origin + mid * flat_dirs[ray])[None], p0, p1, radii, axes)[0]:
                        hi = mid
                    else:
                        lo = mid
                t_hit = hi
            if t_hit < flat_best[ray]:
                flat_best[ray] = t_hit
                flat_labels[ray] = primitives.labels[i]
    depth = np.where(np.isfinite(best), best, 0.0)
    return depth, labels


def _room_depth(camera, room, dirs, origin):
    """Nearest hit with the room's floor, ceiling and walls (no boxes), world frame."""
    fwd = camera.world_from_camera[:3, 2].copy()
    fwd[1] = 0.0
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    foot = origin * np.array([1.0, 0.0, 1.0])
    planes = []  # (normal, offset): normal . x = offset
    if room.floor:
        planes.append((np.array([0.0, 1.0, 0.0]), 0.0))
    if room.ceiling is not None:
        planes.append((np.array([0.0, 1.0, 0.0]), room.ceiling))
    if room.back_wall is not None:
        planes.append((fwd, fwd @ foot + room.back_wall))
    if room.side_walls is not None:
        planes.append((right, right @ foot + room.side_walls))
        planes.append((right, right @ foot - room.side_walls))
    best = np.full(dirs.shape[:2], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for n, offset in planes:
            t = (offset - n @ origin) / (dirs @ n)
            t = np.where((t > 0) & np.isfinite(t), t, np.inf)
            best = np.minimum(best, t)
    return best
