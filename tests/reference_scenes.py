"""Geometric test scenes: a plain NumPy ray caster over planes, boxes, spheres and capsules.

Scenes are built in a world frame (Y up, floor y = 0, camera at (0, camera_height, 0) looking
towards -Z, pitched down by `pitch_deg`), rendered to an OpenCV camera frame depth image (float32
metres along the optical axis, 0 = nothing hit within `max_range`) and an 8-bit label image
(0 = not a body part, k = BODY_PARTS[k - 1]). Nothing here knows about edgemocap's algorithms;
it only uses `CameraIntrinsics` and the part order of `edgemocap.frames`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from edgemocap.frames import PART_INDEX, CameraIntrinsics

SECOND_PERSON = 99


def label_of(part: str) -> int:
    return PART_INDEX[part] + 1


@dataclass
class Camera:
    intrinsics: CameraIntrinsics
    height: float = 1.2
    pitch_deg: float = 10.0

    def axes_world(self):
        """Camera x (right), y (down), z (forward) axes and centre, in world coordinates."""
        p = np.radians(self.pitch_deg)
        x = np.array([1.0, 0.0, 0.0])
        z = np.array([0.0, -np.sin(p), -np.cos(p)])
        y = np.cross(z, x)
        return x, y, z, np.array([0.0, self.height, 0.0])

    def world_from_camera(self) -> np.ndarray:
        x, y, z, c = self.axes_world()
        t = np.eye(4)
        t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, c
        return t

    def floor_plane_camera(self) -> np.ndarray:
        """The floor y_w = 0 as (n, d) in camera coordinates, n pointing up."""
        cam_from_world = np.linalg.inv(self.world_from_camera())
        n = cam_from_world[:3, :3] @ np.array([0.0, 1.0, 0.0])
        p = cam_from_world[:3, :3] @ np.zeros(3) + cam_from_world[:3, 3]
        return np.array([*n, -n @ p])


@dataclass
class Scene:
    camera: Camera
    planes: list = field(default_factory=list)  # (point, normal, label)
    boxes: list = field(default_factory=list)  # (lo, hi, label)
    spheres: list = field(default_factory=list)  # (centre, radius, label)
    capsules: list = field(default_factory=list)  # (a, b, radius, label)

    def add_floor(self):
        self.planes.append((np.zeros(3), np.array([0.0, 1.0, 0.0]), 0))
        return self

    def add_back_wall(self, distance: float):
        self.planes.append((np.array([0.0, 0.0, -distance]), np.array([0.0, 0.0, 1.0]), 0))
        return self

    def add_box(self, lo, hi, label: int = 0):
        self.boxes.append((np.asarray(lo, float), np.asarray(hi, float), label))
        return self

    def add_person(self, **kwargs):
        person = cylinder_person(**kwargs)
        self.spheres += person["spheres"]
        self.capsules += person["capsules"]
        return self

    def render(self, max_range: float = 8.0, noise_m: float = 0.0, seed: int = 0):
        intr = self.camera.intrinsics
        cols, rows = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        a = (cols - intr.cx) / intr.fx
        b = (rows - intr.cy) / intr.fy
        x, y, z, centre = self.camera.axes_world()
        dirs = a[..., None] * x + b[..., None] * y + z  # (H, W, 3), camera-z component 1
        norm = np.linalg.norm(dirs, axis=-1)
        rd = dirs / norm[..., None]
        best = np.full(a.shape, np.inf)
        labels = np.zeros(a.shape, np.uint8)

        def take(t, label):
            hit = (t > 1e-6) & (t < best)
            best[hit] = t[hit]
            labels[hit] = label

        with np.errstate(divide="ignore", invalid="ignore"):
            for p0, n, label in self.planes:
                t = ((p0 - centre) @ n) / (rd @ n)
                take(np.where(np.isfinite(t), t, np.inf), label)
            for lo, hi, label in self.boxes:
                take(_ray_box(centre, rd, lo, hi), label)
            for c, r, label in self.spheres:
                take(_ray_sphere(centre, rd, c, r), label)
            for pa, pb, r, label in self.capsules:
                take(_ray_capsule(centre, rd, pa, pb, r), label)
        depth = best / norm  # ray length -> optical-axis depth
        if noise_m > 0:
            rng = np.random.default_rng(seed)
            depth = depth + rng.normal(0.0, noise_m, depth.shape) * (depth / 3.0) ** 2
        missing = ~np.isfinite(best) | (depth > max_range)
        depth = np.where(missing, 0.0, depth).astype(np.float32)
        labels[missing] = 0
        return depth, labels


def _ray_box(o, rd, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / rd
        t1 = (lo - o) * inv
        t2 = (hi - o) * inv
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.where((tmax >= tmin) & (tmax > 0), np.where(tmin > 0, tmin, np.inf), np.inf)


def _ray_sphere(o, rd, c, r):
    oc = o - c
    b = rd @ oc
    cc = oc @ oc - r * r
    h = b * b - cc
    return np.where(h >= 0, -b - np.sqrt(np.maximum(h, 0.0)), np.inf)


def _ray_capsule(o, rd, pa, pb, r):
    """Inigo Quilez's ray-capsule intersection, vectorised over rays (rd unit)."""
    ba = pb - pa
    oa = o - pa
    baba = ba @ ba
    bard = rd @ ba
    baoa = ba @ oa
    rdoa = rd @ oa
    oaoa = oa @ oa
    a = baba - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r * r * baba
    h = b * b - a * c
    out = np.full(rd.shape[:-1], np.inf)
    ok = h >= 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(h, 0.0))) / a
    yy = baoa + t * bard
    body = ok & (yy > 0) & (yy < baba) & (a > 1e-12)
    out[body] = t[body]
    # end caps: spheres at both ends
    for cap in (pa, pb):
        ts = _ray_sphere(o, rd, cap, r)
        out = np.minimum(out, np.where(ts > 0, ts, np.inf))
    return out


def _rot_y(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def cylinder_person(
    x: float = 0.0,
    z: float = -2.7,
    yaw_deg: float = 0.0,
    scale: float = 1.0,
    arm_abduction_deg: tuple = (15.0, 15.0),
    arm_flexion_deg: tuple = (0.0, 0.0),
    elbow_deg: tuple = (10.0, 10.0),
    hip_flexion_deg: tuple = (0.0, 0.0),
    knee_deg: tuple = (0.0, 0.0),
):
    """A person of spheres and capsules standing on the floor at world (x, 0, z), facing +Z
    (the camera) when yaw is 0. Tuples are (left, right), the performer's sides.
    Returns {"spheres": [...], "capsules": [...], "joints": {name: (3,)}} in world metres."""
    s = scale
    rot = _rot_y(np.radians(yaw_deg))
    base = np.array([x, 0.0, z])

    def w(p):  # body frame (x = performer's left, y up, z forward) -> world
        return base + rot @ (np.asarray(p, float) * 1.0)

    spheres, capsules = [], []
    joints = {}
    # performer's left is body +x when facing +Z (right = forward x up = -x)
    side = {"l": 1.0, "r": -1.0}
    hip_y, knee_len, shin_len = 0.93 * s, 0.43 * s, 0.42 * s
    for i, k in enumerate(("l", "r")):
        sx = side[k]
        hip = np.array([sx * 0.095 * s, hip_y, 0.0])
        fl = np.radians(hip_flexion_deg[i])
        knee = hip + knee_len * np.array([0.0, -np.cos(fl), np.sin(fl)])
        kn = fl - np.radians(knee_deg[i])
        ankle = knee + shin_len * np.array([0.0, -np.cos(kn), np.sin(kn)])
        capsules.append((w(hip), w(knee), 0.075 * s, label_of(f"{k}_upper_leg")))
        capsules.append((w(knee), w(ankle), 0.055 * s, label_of(f"{k}_lower_leg")))
        spheres.append((w(hip + [0.0, 0.03 * s, 0.0]), 0.105 * s, label_of(f"{k}_waist")))
        joints[f"{k}_hip"], joints[f"{k}_knee"], joints[f"{k}_ankle"] = w(hip), w(knee), w(ankle)
    chest = np.array([0.0, 1.33 * s, 0.0])
    pelvis = np.array([0.0, 1.02 * s, 0.0])
    capsules.append((w(pelvis), w(chest), 0.16 * s, label_of("torso")))
    neck_a, neck_b = np.array([0.0, 1.45 * s, 0.0]), np.array([0.0, 1.55 * s, 0.0])
    capsules.append((w(neck_a), w(neck_b), 0.055 * s, label_of("neck")))
    head = np.array([0.0, 1.66 * s, 0.0])
    spheres.append((w(head), 0.105 * s, label_of("head")))
    joints["head"] = w(head)
    for i, k in enumerate(("l", "r")):
        sx = side[k]
        shoulder = np.array([sx * 0.19 * s, 1.43 * s, 0.0])
        ab, fl = np.radians(arm_abduction_deg[i]), np.radians(arm_flexion_deg[i])
        # arm hangs down, abducted sideways (about body z) then flexed forward (about body x)
        d = np.array([sx * np.sin(ab), -np.cos(ab), 0.0])
        d = np.array([d[0], d[1] * np.cos(fl), -d[1] * np.sin(fl)])
        elbow = shoulder + 0.29 * s * d
        eb = np.radians(elbow_deg[i])
        fwd = np.array([0.0, 0.0, 1.0]) - d[2] * d  # body forward, orthogonal to the upper arm
        fwd /= np.linalg.norm(fwd)
        d2 = d * np.cos(eb) + fwd * np.sin(eb)  # the elbow bends the forearm forward
        wrist = elbow + 0.30 * s * d2
        spheres.append((w(shoulder), 0.075 * s, label_of(f"{k}_shoulder")))
        capsules.append((w(shoulder), w(elbow), 0.05 * s, label_of(f"{k}_upper_arm")))
        capsules.append((w(elbow), w(wrist), 0.042 * s, label_of(f"{k}_lower_arm")))
        joints[f"{k}_shoulder"], joints[f"{k}_elbow"], joints[f"{k}_wrist"] = (
            w(shoulder), w(elbow), w(wrist))
    return {"spheres": spheres, "capsules": capsules, "joints": joints}


def living_room(intrinsics: CameraIntrinsics | None = None, person_z: float = -2.7,
                person_x: float = 0.0, second_person: bool = True, wall: float = 4.2,
                camera_height: float = 1.2, pitch_deg: float = 10.0, boxes: bool = True,
                **person):
    """Floor, back wall, a low box and a tall cabinet off to the side, the person in front and
    optionally a second person further back, partly behind the first."""
    intr = intrinsics or CameraIntrinsics.kinect_default()
    scene = Scene(Camera(intr, camera_height, pitch_deg)).add_floor()
    if wall:
        scene.add_back_wall(wall)
    if boxes:
        scene.add_box([-1.5, 0.0, -3.2], [-0.9, 0.55, -2.6])  # low box, left
        scene.add_box([1.1, 0.0, -3.6], [1.6, 1.7, -3.2])  # tall cabinet, right
    if second_person:
        second = cylinder_person(x=person_x + 0.45, z=person_z - 1.0, yaw_deg=20.0)
        scene.spheres += [(c, r, SECOND_PERSON) for c, r, _ in second["spheres"]]
        scene.capsules += [(a, b, r, SECOND_PERSON) for a, b, r, _ in second["capsules"]]
    scene.add_person(x=person_x, z=person_z, **person)
    return scene
