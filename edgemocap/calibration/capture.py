"""Calibration from a depth stream: wait for a still T-pose, take 10 frames, fit the actor.

Uses the tracker's image stages (segmentation, forest, markers) with the standard skeleton; the
forest is trained with T-poses among its views, so it serves as the T-pose forest.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import numpy as np

from edgemocap.calibration.cylinders import fit_cylinder
from edgemocap.calibration.fit import FitResult, fit_actor
from edgemocap.calibration.skeleton_prior import bundled_skeleton_prior
from edgemocap.calibration.tpose import is_still, tpose_problem
from edgemocap.errors import EdgemocapError
from edgemocap.frames import BODY_PARTS, DepthFrame

N_FRAMES = 10
# part -> the bone whose length the part's cylinder measures (clean single-bone parts only)
CYLINDER_BONES = {"l_upper_arm": "lhumerus", "r_upper_arm": "rhumerus",
                  "l_upper_leg": "lfemur", "r_upper_leg": "rfemur"}


class CalibrationError(EdgemocapError):
    """The stream did not give a usable T-pose; the message says what the performer should do."""


def _cut_off(obs) -> str | None:
    top, left, bottom, right = obs.segmentation.bbox
    h, w = obs.depth.shape
    if top <= 2:
        return "the head is cut off at the top of the image: step back or tilt the camera up"
    if bottom >= h - 2:
        return "the feet are cut off at the bottom of the image: step back or tilt it down"
    if left <= 2 or right >= w - 2:
        return "an arm is cut off at the side of the image: move to the centre or step back"
    return None


def _part_points(obs, frame: DepthFrame, world_from_camera: np.ndarray) -> dict:
    """World points of each part (argmax label with probability > 0.5)."""
    parts = obs.parts
    intr = frame.intrinsics
    z = obs.depth[parts.rows, parts.cols].astype(np.float64)
    x = (parts.cols - intr.cx) / intr.fx * z
    y = (parts.rows - intr.cy) / intr.fy * z
    cam = np.stack([x, y, z], axis=1)
    world = cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    label = np.argmax(parts.probs, axis=1)
    sure = parts.probs.max(axis=1) > 0.5
    return {name: world[(label == k) & sure & (z > 0)] for k, name in enumerate(BODY_PARTS)}


def label_boundary(near: np.ndarray, far: np.ndarray) -> float | None:
    """The cut c along a line that best separates two labels' coordinates (`near` below c,
    `far` above): fewest points on the wrong side, the middle of the best run of cuts. A
    decision stump, not percentiles: a few mislabelled pixels at the far end of a limb move
    a 3rd percentile by centimetres but the stump's cut by nothing."""
    if len(near) == 0 or len(far) == 0:
        return None
    values = np.concatenate([near, far])
    order = np.argsort(values, kind="stable")
    is_far = np.concatenate([np.zeros(len(near)), np.ones(len(far))])[order]
    v = values[order]
    # wrong(c after k points) = far points among the first k + near points after them
    wrong = np.concatenate([[0.0], np.cumsum(is_far)]) + (len(near) - np.concatenate(
        [[0.0], np.cumsum(1.0 - is_far)]))
    best = np.flatnonzero(wrong == wrong.min())
    k = int(best[len(best) // 2])
    if k == 0:
        return float(v[0])
    if k == len(v):
        return float(v[-1])
    return float(0.5 * (v[k - 1] + v[k]))


def knee_heights(points: dict) -> dict:
    """{femur: knee height}: where the lower-leg labels (below) give way to the upper-leg
    labels (above), per side (`label_boundary` over the points' heights)."""
    out = {}
    for side in ("l", "r"):
        upper, lower = points[f"{side}_upper_leg"], points[f"{side}_lower_leg"]
        if len(upper) >= 50 and len(lower) >= 50:
            out[f"{side}femur"] = label_boundary(lower[:, 1], upper[:, 1])
    return out


def elbow_points(points: dict) -> dict:
    """{humerus: elbow point}: where the upper-arm labels give way to the lower-arm labels
    along the line from one shoulder to the other (`label_boundary`), as a world point on
    that line through the upper-arm points' mean."""
    out = {}
    ls, rs = points["l_shoulder"], points["r_shoulder"]
    if len(ls) < 20 or len(rs) < 20:
        return out
    axis = ls.mean(axis=0) - rs.mean(axis=0)  # towards the performer's left
    axis[1] = 0.0
    if np.linalg.norm(axis) < 0.1:
        return out
    axis /= np.linalg.norm(axis)
    for side, sign in (("l", 1.0), ("r", -1.0)):
        upper, lower = points[f"{side}_upper_arm"], points[f"{side}_lower_arm"]
        if len(upper) < 30 or len(lower) < 30:
            continue
        cut = label_boundary(sign * (upper @ axis), sign * (lower @ axis))
        centre = upper.mean(axis=0)
        out[f"{side}humerus"] = centre + (sign * cut - centre @ axis) * axis
    return out


def calibrate(frames: Iterable[DepthFrame], tracker, timeout_s: float = 60.0,
              log: Callable[[str], None] = print, seed: int = 0) -> FitResult:
    """Run on frames until N_FRAMES still T-pose frames are seen; returns the fit.

    Raises CalibrationError with the last problem seen when the stream ends or times out.
    """
    t0 = time.monotonic()
    window: list = []
    last_problem = "no frames"
    said = None
    for frame in frames:
        if time.monotonic() - t0 > timeout_s:
            break
        obs = tracker.observe(frame)
        problem = None
        if obs.markers_world is None:
            problem = "no person in view: stand 2-3.5 m in front of the camera"
        else:
            problem = _cut_off(obs) or tpose_problem(obs.markers_world)
        if problem is None:
            window.append((frame, obs))
            if len(window) > N_FRAMES:
                window.pop(0)
            if len(window) == N_FRAMES and is_still(
                    [o.markers_world.positions for _, o in window]):
                break
            continue
        window.clear()
        last_problem = problem
        if problem != said:
            log(f"waiting for a T-pose: {problem}")
            said = problem
    else:
        if len(window) < N_FRAMES:
            raise CalibrationError(f"no usable T-pose in the stream ({last_problem})")
    if len(window) < N_FRAMES:
        raise CalibrationError(f"no still T-pose within {timeout_s:.0f} s ({last_problem})")
    # the still T-pose was found with the tracking forest; label it with the T-pose forest
    # (trained on T-poses only: sharper upper/lower limb boundaries for knees and elbows)
    tpose_forest = getattr(tracker, "tpose_forest", None)
    if tpose_forest is not None:
        window = [(f, tracker.relabel(f, o, tpose_forest)) for f, o in window]
    markers = np.stack([o.markers_world.positions for _, o in window])
    present = np.stack([o.markers_world.present for _, o in window])
    first_frame, first = window[0]
    world_from_camera = first.segmentation.world_from_camera
    points = _part_points(first, first_frame, world_from_camera)
    rng = np.random.default_rng(seed)
    radii, initial = {}, {}
    for part, pts in points.items():
        cyl = fit_cylinder(pts, rng)
        if cyl is None:
            continue
        radii[part] = round(cyl.radius, 4)
        if part in CYLINDER_BONES:
            initial[CYLINDER_BONES[part]] = cyl.length
    # the head top: the highest person points of the first frame (95th percentile of the top)
    person = first.depth > 0
    intr = first_frame.intrinsics
    rows, cols = np.nonzero(first.segmentation.mask & person)
    z = first.depth[rows, cols].astype(np.float64)
    cam = np.stack([(cols - intr.cx) / intr.fx * z, (rows - intr.cy) / intr.fy * z, z], axis=1)
    heights = cam @ world_from_camera[1, :3] + world_from_camera[1, 3]
    measured = float(np.percentile(heights, 99.8)) if first.segmentation.floor_plane is not None \
        else None
    from edgemocap.calibration.fit import rest_height
    from edgemocap.markerset import default_marker_offsets
    from edgemocap.skeleton.standard import standard_skeleton

    # the typical offsets were measured on performers around the standard height: scale them
    standard = standard_skeleton()
    scale = 1.0 if measured is None else measured / rest_height(standard)
    fit = fit_actor(standard, bundled_skeleton_prior(), markers, present,
                    measured_height=measured, initial_lengths=initial, limb_radii=radii,
                    default_offsets=scale * default_marker_offsets(tpose=True),
                    joint_heights=knee_heights(points), joint_spans=elbow_points(points))
    return fit
